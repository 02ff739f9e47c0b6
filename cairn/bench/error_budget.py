"""Error budget: which measurements hold a trajectory's error (needs a reference).

An ATE says how far the estimate is from the truth, not which measurements put it
there. This module answers that for a finished run. It re-solves the run's pose graph
(the prior, every relative-pose edge with its information and robust kernel, the
estimate as the starting point) with one class of measurements at a time replaced by
what the reference says they should have measured, covariances unchanged, and scores
each solution against the reference:

- ``loops``: the constraints between passes: loop closures, and map refinement's when it ran;
- ``sequential``: the edges between consecutive keyframes, whole or one component at
  a time -- along-track (x of the earlier keyframe's frame), cross-track (y), heading;
- ``sequential beyond 3σ``: only the edges whose error against the reference is
  beyond the 99 % χ² bound of their own covariance (gross errors).

A class whose perfect measurements would leave the ATE where it is does not limit the
map, however wrong its members look one by one; one whose perfect measurements
take the ATE near zero is where better frontends would pay. Only relative-pose edges
are re-solved: line and spot factors are left out (the row ``re-solved`` shows what
that alone changes).

    rows = error_budget(snapshot, ref_stamps, ref_poses)
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import gtsam
import numpy as np

from cairn.clients.evaluate import MAX_DT_S, aligned_ate_rmse, nearest_in_time
from cairn.frontends.errors import CairnError
from cairn.frontends.pose2d import between, wrap_angle
from cairn.graph.snapshot import Snapshot

GROSS_CHI2 = 11.34     # 99 % of χ² with 3 degrees of freedom
SEQUENTIAL_KINDS = frozenset({"odometry", "scan", "fused"})   # edges between consecutive keyframes


class BudgetError(CairnError):
    """The run and the reference have too little in common for an error budget."""


@dataclass(frozen=True)
class BudgetRow:
    """One re-solve: what was replaced by the reference, how many edges, and the ATE (m) left."""

    name: str
    replaced: int
    ate_rmse_m: float

    def as_dict(self) -> dict:
        return asdict(self)


# Replacement rules: (edge, its reference measurement) -> the measurement to solve with, or None (keep it)
_Rule = Callable[[object, np.ndarray], "np.ndarray | None"]


def _sequential(edge) -> bool:
    return edge.kind in SEQUENTIAL_KINDS


def _component(k: int) -> _Rule:
    def rule(edge, truth):
        if not _sequential(edge):
            return None
        m = np.array(edge.measurement, float)
        m[k] = truth[k]
        return m
    return rule


def _gross(edge, truth):
    if not _sequential(edge):
        return None
    err = np.asarray(edge.measurement, float) - truth
    err[2] = float(wrap_angle(err[2]))
    return truth if float(err @ edge.information @ err) > GROSS_CHI2 else None


RULES: tuple[tuple[str, _Rule | None], ...] = (
    ("re-solved", None),
    ("loops", lambda e, t: None if _sequential(e) else t),
    ("sequential", lambda e, t: t if _sequential(e) else None),
    ("sequential along-track", _component(0)),
    ("sequential cross-track", _component(1)),
    ("sequential heading", _component(2)),
    ("sequential beyond 3σ", _gross),
)


def error_budget(snapshot: Snapshot, ref_stamps, ref_poses, cauchy_scale: float = 1.0,
                 max_dt_s: float = MAX_DT_S) -> list[BudgetRow]:
    """The estimate's keyframe ATE, then one row per rule in ``RULES`` (see the module doc).

    ref_stamps (n,) sorted, ref_poses (n, 3); every keyframe needs a reference pose within
    ``max_dt_s``. ``cauchy_scale``: the session's loop-closure kernel width (sigmas).
    """
    ref_stamps, ref_poses = np.asarray(ref_stamps, float), np.asarray(ref_poses, float)
    kf_index = np.asarray(snapshot.keyframe_index, int)
    if kf_index.size < 2 or not len(ref_stamps):
        raise BudgetError("an error budget needs at least two keyframes and a reference")
    kf_stamps = snapshot.stamps[kf_index]
    paired, nearest = nearest_in_time(ref_stamps, kf_stamps, max_dt_s)
    if paired.size != kf_index.size:
        raise BudgetError(f"{kf_index.size - paired.size} of {kf_index.size} keyframes have no reference "
                          f"pose within {max_dt_s * 1e3:.0f} ms")
    truth = ref_poses[nearest]
    estimate = snapshot.keyframe_poses
    rows = [BudgetRow("estimate", 0, aligned_ate_rmse(truth, estimate))]
    for name, rule in RULES:
        poses, replaced = _resolve(estimate, snapshot.edges, truth, rule, cauchy_scale)
        rows.append(BudgetRow(name, replaced, aligned_ate_rmse(truth, poses)))
    return rows


def _resolve(estimate: np.ndarray, edges: Sequence, truth: np.ndarray, rule: _Rule | None,
             cauchy_scale: float) -> tuple[np.ndarray, int]:
    """Levenberg–Marquardt over the pose graph, first keyframe held where the estimate has it."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*estimate[0]), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    values = gtsam.Values()
    for i, p in enumerate(estimate):
        values.insert(i, gtsam.Pose2(*p))
    replaced = 0
    for e in edges:
        measurement = None if rule is None else rule(e, between(truth[e.i], truth[e.j]))
        if measurement is None:
            measurement = e.measurement
        else:
            replaced += 1
        noise = gtsam.noiseModel.Gaussian.Information(0.5 * (e.information + e.information.T))
        if getattr(e, "robust", False):
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(cauchy_scale), noise)
        graph.add(gtsam.BetweenFactorPose2(e.i, e.j, gtsam.Pose2(*np.asarray(measurement, float)), noise))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    poses = np.array([[result.atPose2(i).x(), result.atPose2(i).y(), result.atPose2(i).theta()]
                      for i in range(len(estimate))])
    return poses, replaced


def format_budget(name: str, rows: Sequence[BudgetRow]) -> str:
    """A table: each re-solve's ATE, and its change against the plain re-solve."""
    base = next((r.ate_rmse_m for r in rows if r.name == "re-solved"), rows[0].ate_rmse_m)
    out = [f"error budget {name}: keyframe ATE with one class of measurements taken from the reference",
           f"{'measurements from the reference':32s} {'edges':>6s} {'ate_rmse':>9s} {'change':>8s}"]
    unchanged = {"estimate": "none (the estimate)", "re-solved": "none (re-solved)"}
    for r in rows:
        change = "" if r.name in unchanged else f"{r.ate_rmse_m - base:+.4f}"
        out.append(f"{unchanged.get(r.name, r.name):32s} {r.replaced:6d} {r.ate_rmse_m:9.4f} {change:>8s}")
    return "\n".join(out)
