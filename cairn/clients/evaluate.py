"""Trajectory evaluation after seed 003 §IV: APE, AAE, RPE and the Kolmogorov–Smirnov test.

Pure functions over numpy arrays; the only I/O is ``read_trajectory`` (TUM files).
Poses are (x m, y m, θ rad) in the reference's frame; stamps are float seconds.

Steps, in the order ``evaluate_trajectory`` runs them:

1. *Associate*: every reference pose takes the estimate pose nearest in time, if it is
   within ``max_dt_s`` (5 ms); an estimate pose may serve two reference poses.
2. *Align* the estimate onto the reference, one rigid SE(2) transform ``ref2est`` (the pose of
   the estimate's frame in the reference frame, so ``compose(ref2est, est_pose)`` is in ref):
   ``Alignment.SE2`` (default) is the least-squares fit of the paired positions
   (Umeyama / Kabsch in 2D, rotation + translation, no scale), the same as
   ``../shared/bench/score.py``'s ATE; ``Alignment.FIRST_POSE`` anchors the estimate's first
   paired pose on the reference's — the seed's setting, where both start at the same pose.
3. *Absolute errors* per pose (seed 003 eqs. (27)–(28)): APE = ‖p_est − p_ref‖ in m,
   AAE = |wrap(θ_est − θ_ref)| in degrees, in [0°, 180°] (the seed writes the difference in
   [0°, 360°[; the smaller of the two arcs is reported, so −1° counts as 1°, not 359°).
4. *Relative errors* over k poses (Kümmerle et al.'s relations metric): for pairs i, i+k of
   the associated list, the error ``(ref_i⁻¹ ref_{i+k})⁻¹ (est_i⁻¹ est_{i+k})``, its
   translation norm in m and |rotation| in degrees. Independent of the alignment.
5. *KS two-sample test* (two estimates): are their APE samples (and their AAE samples)
   drawn from one distribution? ``scipy.stats.ks_2samp``, two-sided; a small p-value says
   the two estimators' errors differ. (The seed's sentence on rejecting "if p is greater"
   than the level is a slip: H0 is rejected when p < α.)

Summary statistics are mean, standard deviation (population, ddof = 0, so
rmse² = mean² + std²), RMSE, maximum and final (the last associated pose).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from cairn.frontends.errors import CairnError
from cairn.frontends.pose2d import between, compose, invert, wrap_angle

MAX_DT_S = 0.005            # pairing tolerance, s (score.py's)
RPE_STEPS = (1, 10, 100)    # pose separations of the RPE, poses
KS_ALPHA = 0.05             # significance level of the reported KS decision


class EvaluationError(CairnError):
    """Trajectories cannot be evaluated as given (unreadable, or too few poses pair up)."""


class Alignment(Enum):
    """How the estimate is put into the reference frame before absolute errors."""

    SE2 = "se2"                # least-squares rotation + translation over all paired positions
    FIRST_POSE = "first-pose"  # first paired estimate pose placed on the reference's


# -- reading -------------------------------------------------------------------

def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (n,) s and poses (n, 3) of a TUM file ("t x y z qx qy qz qw" or "t x y θ"), by stamp."""
    from cairn.graph.exports import read_tum_trajectory

    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"no such trajectory file: {path}")
    stamps, poses = read_tum_trajectory(path)
    if not len(stamps):
        raise EvaluationError(f"{path}: no poses")
    order = np.argsort(stamps, kind="stable")
    return stamps[order], poses[order]


# -- steps ---------------------------------------------------------------------

@dataclass(frozen=True)
class Association:
    """Poses paired by stamp: ``ref_poses[i]`` and ``est_poses[i]`` belong to ``stamps[i]``."""

    stamps: np.ndarray      # (m,) reference stamps, s
    ref_poses: np.ndarray   # (m, 3) reference frame
    est_poses: np.ndarray   # (m, 3) estimate's own frame
    n_reference: int        # reference poses before pairing

    @property
    def coverage(self) -> float:
        """Share of reference poses that found an estimate pose."""
        return len(self.stamps) / max(1, self.n_reference)


def nearest_in_time(sorted_stamps, query_stamps, max_dt_s: float = MAX_DT_S) -> tuple[np.ndarray, np.ndarray]:
    """Indices (paired queries, their nearest sorted stamp) of the queries with a stamp within ``max_dt_s``.

    ``sorted_stamps`` must be sorted and non-empty. On a tie the later stamp wins (as in score.py).
    """
    sorted_stamps, query_stamps = np.asarray(sorted_stamps, float), np.asarray(query_stamps, float)
    # Nearest neighbour in a sorted array: the candidates either side of the insertion point
    right = np.clip(np.searchsorted(sorted_stamps, query_stamps, side="left"), 0, len(sorted_stamps) - 1)
    left = np.clip(right - 1, 0, len(sorted_stamps) - 1)
    take_right = np.abs(sorted_stamps[right] - query_stamps) <= np.abs(sorted_stamps[left] - query_stamps)
    nearest = np.where(take_right, right, left)
    ok = np.flatnonzero(np.abs(sorted_stamps[nearest] - query_stamps) <= max_dt_s)
    return ok, nearest[ok]


def associate(ref_stamps, ref_poses, est_stamps, est_poses, max_dt_s: float = MAX_DT_S) -> Association:
    """Pair each reference pose with the nearest-in-time estimate pose within ``max_dt_s``.

    Both stamp arrays must be sorted. On a tie the later estimate pose wins (as in score.py).
    """
    ref_stamps, ref_poses = _check("reference", ref_stamps, ref_poses)
    est_stamps, est_poses = _check("estimate", est_stamps, est_poses)
    if not len(est_stamps):
        return Association(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), len(ref_stamps))
    ok, nearest = nearest_in_time(est_stamps, ref_stamps, max_dt_s)
    return Association(ref_stamps[ok], ref_poses[ok], est_poses[nearest], len(ref_stamps))


def align_se2(ref_xy, est_xy) -> np.ndarray:
    """``ref2est`` (x, y, θ) minimising Σ‖R·est_i + t − ref_i‖² over paired positions (n, ≥2), m.

    Closed form (2D Umeyama without scale): θ = atan2(Σ e×r, Σ e·r) over centred points,
    t = mean(ref) − R·mean(est).
    """
    ref_xy, est_xy = np.asarray(ref_xy, float)[:, :2], np.asarray(est_xy, float)[:, :2]
    ref_mean, est_mean = ref_xy.mean(axis=0), est_xy.mean(axis=0)
    r, e = ref_xy - ref_mean, est_xy - est_mean
    theta = math.atan2(float(np.sum(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0])),
                       float(np.sum(e[:, 0] * r[:, 0] + e[:, 1] * r[:, 1])))
    c, s = math.cos(theta), math.sin(theta)
    t = ref_mean - np.array([c * est_mean[0] - s * est_mean[1], s * est_mean[0] + c * est_mean[1]])
    return np.array([t[0], t[1], theta])


def anchor_first_pose(ref_pose, est_pose) -> np.ndarray:
    """``ref2est`` (x, y, θ) that puts ``est_pose`` exactly on ``ref_pose``: ref2base ∘ base2est."""
    return compose(np.asarray(ref_pose, float), invert(np.asarray(est_pose, float)))


def transform_poses(ref2est, est2base) -> np.ndarray:
    """Poses (n, 3) given in the estimate's frame, expressed in the reference frame (ref2base)."""
    return compose(np.asarray(ref2est, float)[None, :], np.asarray(est2base, float))


def absolute_errors(ref_poses, est_poses) -> tuple[np.ndarray, np.ndarray]:
    """APE (n,) m and AAE (n,) deg between poses (n, 3) in one frame (seed 003 eqs. (27)-(28))."""
    ref_poses, est_poses = np.asarray(ref_poses, float), np.asarray(est_poses, float)
    ape_m = np.hypot(est_poses[:, 0] - ref_poses[:, 0], est_poses[:, 1] - ref_poses[:, 1])
    aae_deg = np.degrees(np.abs(wrap_angle(est_poses[:, 2] - ref_poses[:, 2])))
    return ape_m, aae_deg


def aligned_ate_rmse(ref_poses, est_poses) -> float:
    """RMS position error (m) of paired poses (n, 3) after the best SE(2) alignment of the estimate."""
    ape_m, _ = absolute_errors(ref_poses, transform_poses(align_se2(ref_poses, est_poses), est_poses))
    return float(np.sqrt(np.mean(ape_m ** 2)))


def relative_errors(ref_poses, est_poses, step: int) -> tuple[np.ndarray, np.ndarray]:
    """RPE over ``step`` poses: translation (n − step,) m and |rotation| (n − step,) deg."""
    ref_poses, est_poses = np.asarray(ref_poses, float), np.asarray(est_poses, float)
    if step < 1 or len(ref_poses) <= step:
        return np.zeros(0), np.zeros(0)
    ref_delta = between(ref_poses[:-step], ref_poses[step:])   # ref_i⁻¹ ref_{i+k}
    est_delta = between(est_poses[:-step], est_poses[step:])
    error = between(ref_delta, est_delta)
    return np.hypot(error[:, 0], error[:, 1]), np.degrees(np.abs(error[:, 2]))


# -- summaries -----------------------------------------------------------------

@dataclass(frozen=True)
class ErrorStats:
    """Summary of one error series; all in the series' unit."""

    mean: float
    std: float
    rmse: float
    max: float
    final: float
    n: int

    @classmethod
    def of(cls, samples) -> ErrorStats:
        x = np.asarray(samples, float)
        if not len(x):
            return cls(math.nan, math.nan, math.nan, math.nan, math.nan, 0)
        return cls(float(x.mean()), float(x.std()), float(np.sqrt(np.mean(x * x))),
                   float(x.max()), float(x[-1]), len(x))

    def as_dict(self) -> dict[str, float | int | None]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in (("mean", self.mean), ("std", self.std), ("rmse", self.rmse),
                             ("max", self.max), ("final", self.final), ("n", self.n))}


@dataclass(frozen=True)
class RelativeError:
    """RPE over ``step`` poses: translation statistics in m, rotation statistics in deg."""

    step: int
    translation_m: ErrorStats
    rotation_deg: ErrorStats


@dataclass(frozen=True)
class TrajectoryEvaluation:
    """Everything ``cairn evaluate`` reports about one estimate, with the series for plots."""

    name: str
    alignment: Alignment
    ref2est: np.ndarray          # (3,) the estimate's frame in the reference frame, (m, m, rad)
    association: Association
    aligned_poses: np.ndarray    # (m, 3) estimate poses in the reference frame
    ape_m: np.ndarray            # (m,) per paired pose
    aae_deg: np.ndarray          # (m,)
    ape: ErrorStats
    aae: ErrorStats
    rpe: dict[int, RelativeError] = field(default_factory=dict)

    @property
    def matched(self) -> int:
        return len(self.association.stamps)

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "matched": self.matched,
            "coverage": self.association.coverage,
            "alignment": {"method": self.alignment.value, "x_m": float(self.ref2est[0]),
                          "y_m": float(self.ref2est[1]), "theta_deg": math.degrees(self.ref2est[2])},
            "ape_m": self.ape.as_dict(),
            "aae_deg": self.aae.as_dict(),
            "rpe": {str(k): {"t_m": r.translation_m.as_dict(), "r_deg": r.rotation_deg.as_dict()}
                    for k, r in self.rpe.items()},
        }


@dataclass(frozen=True)
class KSTest:
    """Kolmogorov–Smirnov two-sample test: statistic D, p-value, and whether p < ``alpha``."""

    statistic: float
    p_value: float
    alpha: float = KS_ALPHA

    @property
    def differ(self) -> bool:
        """True when H0 (one distribution) is rejected at ``alpha`` — the seed's h = 1."""
        return self.p_value < self.alpha

    def as_dict(self) -> dict[str, Any]:
        return {"statistic": self.statistic, "p_value": self.p_value, "alpha": self.alpha,
                "differ": self.differ}


@dataclass(frozen=True)
class Comparison:
    """KS tests between two estimates' APE samples and their AAE samples."""

    ape: KSTest
    aae: KSTest

    def as_dict(self) -> dict[str, Any]:
        return {"ape": self.ape.as_dict(), "aae": self.aae.as_dict()}


# -- the command's core -----------------------------------------------------------

def evaluate_trajectory(ref_stamps, ref_poses, est_stamps, est_poses, *,
                        alignment: Alignment = Alignment.SE2, max_dt_s: float = MAX_DT_S,
                        rpe_steps: Sequence[int] = RPE_STEPS, name: str = "estimate") -> TrajectoryEvaluation:
    """Associate, align and score one estimate against the reference (steps 1-4 above)."""
    pairs = associate(ref_stamps, ref_poses, est_stamps, est_poses, max_dt_s=max_dt_s)
    if len(pairs.stamps) < 2:
        raise EvaluationError(f"{name}: only {len(pairs.stamps)} of {pairs.n_reference} reference poses "
                              f"have an estimate pose within {max_dt_s * 1e3:g} ms; need at least 2")
    if alignment is Alignment.SE2:
        ref2est = align_se2(pairs.ref_poses, pairs.est_poses)
    else:
        ref2est = anchor_first_pose(pairs.ref_poses[0], pairs.est_poses[0])
    aligned = transform_poses(ref2est, pairs.est_poses)
    ape_m, aae_deg = absolute_errors(pairs.ref_poses, aligned)
    rpe = {}
    for k in rpe_steps:
        t_m, r_deg = relative_errors(pairs.ref_poses, pairs.est_poses, k)
        if len(t_m):
            rpe[k] = RelativeError(k, ErrorStats.of(t_m), ErrorStats.of(r_deg))
    return TrajectoryEvaluation(name, alignment, ref2est, pairs, aligned, ape_m, aae_deg,
                                ErrorStats.of(ape_m), ErrorStats.of(aae_deg), rpe)


def ks_two_sample(a, b, alpha: float = KS_ALPHA) -> KSTest:
    """Two-sided KS two-sample test of samples ``a`` and ``b`` (scipy.stats.ks_2samp)."""
    from scipy.stats import ks_2samp

    result = ks_2samp(np.asarray(a, float), np.asarray(b, float))
    return KSTest(float(result.statistic), float(result.pvalue), alpha)


def compare(first: TrajectoryEvaluation, second: TrajectoryEvaluation, alpha: float = KS_ALPHA) -> Comparison:
    """KS tests of two estimates' APE distributions and of their AAE distributions."""
    return Comparison(ks_two_sample(first.ape_m, second.ape_m, alpha),
                      ks_two_sample(first.aae_deg, second.aae_deg, alpha))


def report_dict(reference: str, n_reference: int, evaluations: Sequence[TrajectoryEvaluation],
                comparison: Comparison | None, max_dt_s: float = MAX_DT_S) -> dict[str, Any]:
    """The ``--json`` object."""
    return {"reference": {"name": reference, "poses": n_reference}, "max_dt_s": max_dt_s,
            "estimates": [e.as_dict() for e in evaluations],
            "ks": comparison.as_dict() if comparison else None}


def format_report(reference: str, n_reference: int, evaluations: Sequence[TrajectoryEvaluation],
                  comparison: Comparison | None) -> str:
    """A table a person reads: one column per estimate, one row per figure."""
    rows: list[tuple[str, list[str]]] = [
        ("poses matched", [f"{e.matched}/{n_reference}" for e in evaluations]),
        ("coverage", [f"{100 * e.association.coverage:.1f} %" for e in evaluations]),
        ("alignment", [_alignment_text(e) for e in evaluations]),
    ]
    for label, unit, get in (("APE", "m", lambda e: e.ape), ("AAE", "deg", lambda e: e.aae)):
        for stat in ("mean", "std", "rmse", "max", "final"):
            rows.append((f"{label} {stat} ({unit})", [_num(getattr(get(e), stat)) for e in evaluations]))
    for k in sorted({k for e in evaluations for k in e.rpe}):
        rows.append((f"RPE{k} t mean (m)", [_num(e.rpe[k].translation_m.mean) if k in e.rpe else "-"
                                            for e in evaluations]))
        rows.append((f"RPE{k} r mean (deg)", [_num(e.rpe[k].rotation_deg.mean) if k in e.rpe else "-"
                                              for e in evaluations]))
    names = [e.name for e in evaluations]
    label_w = max(len(r[0]) for r in rows)
    col_w = [max(len(n), *(len(r[1][i]) for r in rows)) for i, n in enumerate(names)]
    lines = [f"reference: {reference} ({n_reference} poses)", "",
             "  ".join([" " * label_w] + [n.rjust(w) for n, w in zip(names, col_w)])]
    lines += ["  ".join([label.ljust(label_w)] + [v.rjust(w) for v, w in zip(values, col_w)])
              for label, values in rows]
    if comparison is not None:
        lines += ["", f"Kolmogorov-Smirnov two-sample test, {names[0]} vs {names[1]} (H0: same distribution)"]
        for label, test in (("APE", comparison.ape), ("AAE", comparison.aae)):
            verdict = "differ" if test.differ else "no evidence they differ"
            p_text = f"p = {test.p_value:.4g}" if test.p_value > 0 else "p < 1e-300"  # float underflow
            lines.append(f"  {label}: D = {test.statistic:.4f}  {p_text}  "
                         f"-> {verdict} at alpha = {test.alpha:g}")
    return "\n".join(lines)


def _alignment_text(e: TrajectoryEvaluation) -> str:
    kind = "SE(2) fit" if e.alignment is Alignment.SE2 else "first pose"
    x, y, th = e.ref2est
    return f"{kind} ({x:.3f}, {y:.3f}, {math.degrees(th):.2f} deg)"


def _num(v: float) -> str:
    return "-" if math.isnan(v) else f"{v:.4f}"


def _check(what: str, stamps, poses) -> tuple[np.ndarray, np.ndarray]:
    stamps, poses = np.asarray(stamps, float).reshape(-1), np.asarray(poses, float)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] != stamps.shape[0]:
        raise EvaluationError(f"{what}: stamps (n,) and poses (n, 3) expected, got {stamps.shape} and {poses.shape}")
    if np.any(np.diff(stamps) < 0):
        raise EvaluationError(f"{what}: stamps must be sorted")
    return stamps, poses
