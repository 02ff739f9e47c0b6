"""Loop closures: candidates from the estimate and its uncertainty, verified by scan matching.

A candidate pairs the newest keyframe k with an old keyframe j that is far
back along the path but near in the current estimate. Verification matches
k's scan against j's local map (its neighbouring keyframes, in j's frame):
a correlative search over a window sized by the relative uncertainty, then
point-to-line ICP with seed 003's recovery. A verified match that agrees
with a confident estimate (Mahalanobis gate, small correction, small relative
sigma) is added at once with a Cauchy kernel; any other waits until a second
loop confirms it (the cycle through both closes), so a single wrong match
cannot bend the map -- nor a look-alike one that happens to sit near a vague
estimate.

A match in a corridor pins the corridor's cross-track position and heading but
not where along it the scan sits. Such a loop keeps what it knows: its
along-track information is marginalised out and its along-track offset is the
estimate's, so a slide along the walls can neither pull the map nor fail the
gates (``loop_closure.corridor_loops``; off, corridor matches are refused).

The work is split so that each step can be read and tested alone: ``LoopCloser`` proposes a
candidate and ``prepare``s a self-contained ``VerifyJob``; ``LoopVerifier.run`` (pure, but for
a cache of local maps) turns it into a ``VerifyOutcome``; ``LoopCloser.finish`` books it and
``gate`` decides. ``LoopCloser.verify`` does all three; graph.loop_search applies the result.
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from cairn.frontends.correlative import build_likelihood_grid, coarse_grid, search
from cairn.frontends.errors import DegenerateMatch
from cairn.frontends.icp import IcpParams, IcpResult, match, recover_from_local_minimum
from cairn.frontends.pose2d import between, compose, invert, wrap_angle
from cairn.frontends.submap import OrientedScan, assemble_reference
from cairn.graph.config import LoopClosure
from cairn.graph.local_matching import inverse_psd

log = logging.getLogger(__name__)

CORRIDOR_ALONG_SIGMA_M = 100.0   # a corridor loop's along-track sigma: no information


@dataclass(frozen=True)
class LoopMatch:
    j: int                    # old keyframe
    k: int                    # new keyframe
    measurement: np.ndarray   # (3,) pose of k in j
    covariance: np.ndarray    # (3, 3) in j's frame, (x, y, theta)
    guess: np.ndarray         # (3,) what the estimate said before
    icp: IcpResult
    in_gate: bool = True      # the correction is within the estimate's uncertainty
    corridor: bool = False    # cross-track and heading only: the along-track offset is the guess's


@dataclass
class LoopCounters:
    candidates: int = 0
    verified: int = 0
    accepted: int = 0
    rejected: int = 0
    ill_conditioned: int = 0
    pending: int = 0
    corridor: int = 0         # verified matches kept without their along-track part
    retracted: int = 0        # accepted, then out of the graph: the rest of the graph contradicts them


@dataclass(frozen=True)
class VerifyJob:
    """One candidate's verification, self-contained and picklable (``LoopVerifier.run`` in any process)."""

    j: int                        # old keyframe
    k: int                        # new keyframe
    guess: np.ndarray             # (3,) k in j's frame, by the estimate
    window_m: float               # search half-widths: 3 relative sigmas
    window_rad: float
    key: tuple[int, int, int, int]   # (j, half, lo, hi): names the local map, keyframes [lo, hi), for caching it
    anchor2scans: np.ndarray      # (m, 3) the local map's keyframes in j's frame, by the sequential chain
    scans: tuple[OrientedScan, ...]
    source: np.ndarray            # (n, 2) k's points, base frame
    source_normals: np.ndarray    # (n, 2) their normals, towards the sensor
    last_wide_search: int         # keyframe of the last wide search (they are rate-limited)


@dataclass(frozen=True)
class VerifyOutcome:
    match: LoopMatch | None
    reason: str                   # why there is no match
    counts: dict[str, int]        # LoopCounters increments
    wide_search: bool = False     # a wide (> 1.5 m) search ran
    map_made: bool = True         # False: the local map has too few points yet


class LoopVerifier:
    """The scan matching of loop verification: correlative search, ICP, quality gates.

    Holds nothing but a cache of local maps (each a pure function of its job's keyframes), so
    it gives the same outcome for the same job whenever it runs.
    """

    # Its hits come from consecutive keyframes verified against the same place, so a few maps
    # keep them all.
    MAX_CACHED_MAPS = 4

    def __init__(self, cfg: LoopClosure, icp: IcpParams, covariance_inflation: float):
        self.cfg = cfg
        # with oriented_matching, only points that saw the same side of a surface pair (IcpParams.oriented)
        self.icp = replace(icp, oriented=cfg.oriented_matching)
        self.inflation = covariance_inflation
        self._local_maps: OrderedDict[tuple, tuple] = OrderedDict()   # key -> (reference, grids, conditioning)
        self.reason = ""

    @property
    def cached_maps(self) -> int:
        """How many local maps the cache holds."""
        return len(self._local_maps)

    def run(self, job: VerifyJob) -> VerifyOutcome:
        """Match keyframe k's points against j's local map; no match when it is not convincing."""
        counts: dict[str, int] = {}
        wide_search = False

        def outcome(match: LoopMatch | None = None, counted: str | None = None, map_made: bool = True):
            if counted:
                counts[counted] = counts.get(counted, 0) + 1
            return VerifyOutcome(match, "" if match else self.reason, counts, wide_search, map_made)

        cfg = self.cfg
        guess, win_xy, win_th, source = job.guess, job.window_m, job.window_rad, (job.source, job.source_normals)
        entry = self._local_map(job)
        if entry is None:
            self.reason = "local map too small"
            return outcome(map_made=False)
        reference, _, conditioning = entry
        wide = win_xy > cfg.icp_basin_m or win_th > cfg.icp_basin_rad
        # A wide search in a map that does not pin down both axes (a bare corridor) slides along it,
        # and across it to any parallel corridor in the window: it may only say k's heading
        corridor_search = wide and conditioning < cfg.min_conditioning
        if corridor_search:
            counts["ill_conditioned"] = 1
            if not (cfg.corridor_searches and cfg.corridor_loops):
                self.reason = f"map conditioning {conditioning:.3f}"
                return outcome()
        res = None
        if win_xy <= cfg.icp_first_m and win_th <= cfg.icp_first_rad and not corridor_search:
            # Moderate uncertainty: ICP from the estimate first; the correlative search only if it fails
            res = self._refine(source, reference, guess, wide)
            if res is not None and wide:
                moved = res.pose - guess
                if np.hypot(moved[0], moved[1]) > 0.5 * win_xy or abs(wrap_angle(moved[2])) > 0.5 * win_th:
                    res = None
        if res is None and wide:
            far = win_xy > 1.5
            if far and job.k - job.last_wide_search < cfg.wide_search_every:
                self.reason = "rate-limited"
                return outcome()
            wide_search = far
            # a far search works on a 0.1 m lattice (ICP refines it): a quarter of the cells
            grid, coarse = self._grids(job.key, 0.1 if far else 0.05, 4)
            corr = search(source[0], grid, guess, win_xy, win_th, coarse_factor=4,
                          step_theta_rad=np.radians(2.0 if far else 1.0), coarse=coarse,
                          heading_only=corridor_search)
            if corr.score < 0.3 or corr.runner_up > 0.9 * corr.score:
                self.reason = f"correlative score {corr.score:.2f} runner-up {corr.runner_up:.2f}"
                return outcome(counted="rejected")
            res = self._refine(source, reference, corr.pose, wide)
        elif res is None and not wide:
            res = self._refine(source, reference, guess, wide)
        if res is None:
            return outcome(counted="rejected")
        counts["verified"] = 1
        j, k = job.j, job.k
        if corridor_search:
            # Across the corridor a parallel one aliases as well as the right one (it is not in j's
            # local map to compete: a narrow ring closed the wrong way, 2 m ATE), so only the heading
            # is kept
            measurement, information = heading_only(res.pose, res.information, guess)
            return outcome(LoopMatch(j, k, measurement, inverse_psd(information) * self.inflation, guess, res,
                                     corridor=True), counted="corridor")
        if self._is_corridor(res, wide):
            measurement, information = without_along_track(res.pose, res.information, guess)
            return outcome(LoopMatch(j, k, measurement, inverse_psd(information) * self.inflation, guess, res,
                                     corridor=True), counted="corridor")
        return outcome(LoopMatch(j, k, res.pose, res.covariance * self.inflation, guess, res))

    def _is_corridor(self, res: IcpResult, wide: bool) -> bool:
        """The match leaves a direction of travel free: degenerate, or too ill-conditioned for a wide search."""
        return res.degenerate or (wide and _conditioning(res.information[:2, :2]) < self.cfg.min_conditioning)

    def _refine(self, source: tuple[np.ndarray, np.ndarray], reference, start, wide: bool) -> IcpResult | None:
        """ICP (with seed 003's recovery) from ``start``; None unless the match passes the quality gates.

        A corridor match passes only if corridor loops are on (see :func:`without_along_track`)."""
        cfg = self.cfg
        try:
            points, normals = source
            res = match(points, reference, start, self.icp, normals)
            res = recover_from_local_minimum(points, reference, res, self.icp,
                                             quality_threshold_m2=cfg.max_rmse_m ** 2,
                                             offset_m=0.25, offset_rad=0.1, source_normals=normals)
        except DegenerateMatch as exc:
            self.reason = f"icp: {exc}"
            return None
        cond = _conditioning(res.information[:2, :2])
        if (res.inlier_ratio < cfg.min_inlier_ratio or res.rmse_m > cfg.max_rmse_m
                or (self._is_corridor(res, wide) and not cfg.corridor_loops)):
            self.reason = f"icp inliers {res.inlier_ratio:.2f} rmse {res.rmse_m:.3f} cond {cond:.3f}"
            return None
        return res

    def _grids(self, key: tuple, resolution_m: float, coarse_factor: int):
        """Likelihood grid of a local map and its max-pooled coarse version (both cached)."""
        reference, grids, conditioning = self._local_maps[key]
        if resolution_m not in grids:
            # cells beyond the map score 0 either way, so a small margin suffices
            grids[resolution_m] = build_likelihood_grid(reference.points, resolution_m=resolution_m,
                                                        sigma_m=resolution_m, margin_m=1.0)
        if (resolution_m, coarse_factor) not in grids:
            grids[(resolution_m, coarse_factor)] = coarse_grid(grids[resolution_m], coarse_factor)
        return grids[resolution_m], grids[(resolution_m, coarse_factor)]

    def _local_map(self, job: VerifyJob):
        """(reference cloud, grids, conditioning) of the job's local map, in j's frame; None if too small."""
        entry = self._local_maps.get(job.key)
        if entry is not None:
            self._local_maps.move_to_end(job.key)
            return entry
        reference = assemble_reference(job.anchor2scans, list(job.scans), 0.025)
        if reference.size < 3 * self.icp.min_inliers:
            return None
        n = reference.normals[reference.planar]
        entry = self._local_maps[job.key] = (reference, {}, _conditioning(n.T @ n))
        if len(self._local_maps) > self.MAX_CACHED_MAPS:
            self._local_maps.popitem(last=False)
        return entry


class LoopCloser:
    """Finds, verifies and gates loop closures for a growing keyframe set."""

    def __init__(self, cfg: LoopClosure, icp: IcpParams, covariance_inflation: float):
        self.cfg = cfg
        self.counters = LoopCounters()
        self._pending: list[LoopMatch] = []
        self._last: LoopMatch | None = None        # the last loop accepted (paces the search)
        self._anchor: LoopMatch | None = None      # the last one that pins both axes (bounds the drift)
        self.verifier = LoopVerifier(cfg, icp, covariance_inflation)   # for ``verify`` in this thread
        self._extents: dict[tuple[int, int], tuple[int, int]] = {}   # (j, half) -> keyframes [lo, hi) of its map
        self._last_wide_search = -10**9
        self._last_failure = -10**9
        self.last_reason = ""                     # why the last verification failed (diagnostics)

    def propose(self, k: int, poses: np.ndarray, path_m: np.ndarray, drift_var: np.ndarray) -> int | None:
        """The old keyframe most worth checking against keyframe k, or None.

        poses (n, 3) keyframe estimates; path_m (n,) distance travelled to each;
        drift_var (n, 2) accumulated chain variance (m^2, rad^2).
        """
        if self._last is not None and k - self._last.k < self.cfg.skip_after_loop:
            return None
        if k - self._last_failure < self.cfg.retry_after_failure:
            return None
        eligible = np.flatnonzero(path_m[: k + 1] <= path_m[k] - self.cfg.min_path_m)
        if eligible.size == 0:
            return None
        d = np.hypot(*(poses[eligible, :2] - poses[k, :2]).T)
        sig_xy, _ = self._relative_sigma(eligible, k, drift_var, d)
        radius = np.minimum(self.cfg.search_radius_m + 2.0 * sig_xy, 2.0 * self.cfg.search_radius_m)
        near = d <= radius
        if not near.any():
            return None
        self.counters.candidates += 1
        return int(eligible[near][np.argmin(d[near])])

    def relative_sigma(self, j, k: int, drift_var: np.ndarray, dist_m) -> tuple[np.ndarray, np.ndarray]:
        """Relative (sigma_xy m, sigma_theta rad) of keyframe k w.r.t. keyframes j (m,), dist_m apart."""
        return self._relative_sigma(j, k, drift_var, dist_m)

    def note_revisit(self, j: int, k: int) -> None:
        """Keyframe k was made off old keyframe j after a revisit (graph.revisit): as good as a loop
        between them for pacing the search and bounding the drift."""
        m = LoopMatch(j, k, np.zeros(3), np.eye(3), np.zeros(3), None)
        self._last = self._anchor = m

    def _relative_sigma(self, j, k: int, drift_var: np.ndarray, dist_m):
        """Relative (sigma_xy m, sigma_theta rad) of k w.r.t. j: along the chain, or via the last loop
        that pins both axes."""
        j = np.atleast_1d(j)
        dv = np.abs(drift_var[k] - drift_var[j])                     # (m, 2)
        if self._anchor is not None and self._anchor.k < drift_var.shape[0]:
            # a corridor loop is no shortcut: it leaves the drift along the corridor as it was
            lj, lk = self._anchor.j, self._anchor.k
            via = np.abs(drift_var[k] - drift_var[lk]) + np.abs(drift_var[j] - drift_var[lj]) + 1e-4
            dv = np.minimum(dv, via)
        var_xy = dv[:, 0] + dv[:, 1] * (np.asarray(dist_m) + 1.0) ** 2
        scale = self.cfg.chain_sigma_scale
        return scale * np.sqrt(var_xy), scale * np.sqrt(dv[:, 1])

    def verify(self, j: int, k: int, poses: np.ndarray, chain: np.ndarray, drift_var: np.ndarray,
               scans: list[OrientedScan], source: OrientedScan) -> LoopMatch | None:
        """Verify the candidate in this thread: ``prepare``, then ``LoopVerifier.run``, then ``finish``."""
        job = self.prepare(j, k, poses, chain, drift_var, scans, source)
        return None if job is None else self.finish(job, self.verifier.run(job))

    def prepare(self, j: int, k: int, poses: np.ndarray, chain: np.ndarray, drift_var: np.ndarray,
                scans: list[OrientedScan], source: OrientedScan,
                segments: np.ndarray | None = None) -> VerifyJob | None:
        """Candidate j for keyframe k as a self-contained job (``LoopVerifier.run``); None without a local map.

        poses (n, 3) global estimates (for the guess and the search window); chain (n, 3) poses
        composed from sequential edges only (for placing j's neighbours consistently); source
        k's points with their normals, base frame; segments (n,) graph.keyframes' runs of chained
        keyframes.
        """
        cfg = self.cfg
        guess = between(poses[j], poses[k])
        d = float(np.hypot(guess[0], guess[1]))
        sig_xy, sig_th = (float(v[0]) for v in self._relative_sigma(j, k, drift_var, d))
        win_xy = float(np.clip(3.0 * sig_xy, cfg.min_window_m, cfg.max_window_m))
        win_th = float(np.clip(3.0 * sig_th, np.radians(3.0), cfg.max_window_rad))
        # far searches need a bigger map to be discriminative (a corridor is seen far ahead)
        half = cfg.wide_local_map_keyframes if win_xy > 1.5 else cfg.local_map_keyframes
        key = (j, half)
        # A local map keeps the keyframes it was first made of: the same map whichever process
        # makes it, and however often its cache there is emptied
        lo, hi = self._extents.get(key, (max(0, j - half), min(len(scans), j + half + 1, k - 1)))
        if segments is not None and key not in self._extents:
            # only keyframes chained to j: across a revisit's start the chain poses do not agree
            same = segments[lo:hi] == segments[j]
            run = np.flatnonzero(~same)
            before, after = run[run < j - lo], run[run > j - lo]
            lo, hi = lo + (int(before[-1]) + 1 if before.size else 0), lo + (int(after[0]) if after.size else hi - lo)
        if hi <= lo:
            self._last_failure = k
            self.last_reason = "no local map"
            return None
        self._extents[key] = (lo, hi)
        anchor2scans = between(chain[j], chain[lo:hi])
        return VerifyJob(j, k, guess, win_xy, win_th, (j, half, lo, hi), anchor2scans, tuple(scans[lo:hi]),
                         np.asarray(source.points, float), np.asarray(source.normals, float), self._last_wide_search)

    def finish(self, job: VerifyJob, outcome: VerifyOutcome) -> LoopMatch | None:
        """Book a job's outcome -- counters, the pacing of later searches -- and return its match or None."""
        for name, n in outcome.counts.items():
            setattr(self.counters, name, getattr(self.counters, name) + n)
        if outcome.wide_search:
            self._last_wide_search = job.k
        if not outcome.map_made:
            self._extents.pop(job.key[:2], None)    # too few points yet: made afresh next time
        if outcome.match is None:
            self._last_failure = job.k
            self.last_reason = outcome.reason
        return outcome.match

    def gate(self, m: LoopMatch, poses: np.ndarray, drift_var: np.ndarray) -> list[LoopMatch]:
        """The loops to add now: ``m`` if it agrees with the estimate, or a confirmed pending pair."""
        d = float(np.hypot(m.guess[0], m.guess[1]))
        sig_xy, sig_th = (float(v[0]) for v in self._relative_sigma(m.j, m.k, drift_var, d))
        err = m.measurement - m.guess
        err[2] = float(wrap_angle(err[2]))
        prior = np.diag([sig_xy ** 2, sig_xy ** 2, sig_th ** 2]) + m.covariance
        maha = float(err @ np.linalg.solve(prior, err))
        big = np.hypot(err[0], err[1]) > self.cfg.confirm_m or abs(err[2]) > self.cfg.confirm_rad
        # An estimate this uncertain cannot tell the right match from a look-alike one nearby
        # (a corridor a few metres off): it vouches for no loop, a second loop must confirm it
        vague = sig_xy > self.cfg.confirm_m or sig_th > self.cfg.confirm_rad
        in_gate = maha <= self.cfg.gate_chi2
        if in_gate and not big and not vague:
            return self._accept([m])
        m = replace(m, in_gate=in_gate)
        # Large correction: wait for a second loop whose cycle with this one closes
        for p in reversed(self._pending):
            if self._consistent(p, m, poses):
                self._pending.remove(p)
                return self._accept([p, m])
        self._pending.append(m)
        self._pending = self._pending[-10:]
        self.counters.pending = len(self._pending)
        return []

    def _consistent(self, a: LoopMatch, b: LoopMatch, poses: np.ndarray) -> bool:
        """Cycle j_a -> k_a -> k_b -> j_b -> j_a through both loops and two short chains."""
        if a.k == b.k:
            return False
        # A loop that contradicts the estimate's own uncertainty needs independent evidence:
        # a second match against the same local map would repeat its aliasing
        if a.j == b.j and not (a.in_gate and b.in_gate):
            return False
        cycle = compose(compose(compose(a.measurement, between(poses[a.k], poses[b.k])), invert(b.measurement)),
                        between(poses[b.j], poses[a.j]))
        return bool(np.hypot(cycle[0], cycle[1]) <= self.cfg.consistency_m
                    and abs(cycle[2]) <= self.cfg.consistency_rad)

    def retracted(self, removed: list[tuple[int, int]], reinstated: list[tuple[int, int]]) -> None:
        """Loops (j, k) the graph has taken out (no longer a shortcut for uncertainty) or put back."""
        self.counters.retracted += len(removed) - len(reinstated)
        if self._last is not None and (self._last.j, self._last.k) in removed:
            self._last = None
        if self._anchor is not None and (self._anchor.j, self._anchor.k) in removed:
            self._anchor = None

    def _accept(self, loops: list[LoopMatch]) -> list[LoopMatch]:
        self.counters.accepted += len(loops)
        self._last = loops[-1]
        self._anchor = next((m for m in reversed(loops) if not m.corridor), self._anchor)
        self.counters.pending = len(self._pending)
        return loops


def without_along_track(pose: np.ndarray, information: np.ndarray, guess: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """A corridor match as a constraint on cross-track position and heading only.

    pose, guess (3,) k in j's frame: the match and the estimate; information (3, 3) the
    match's, over (x, y, θ). The along-track axis u is the weakest direction of the
    translation information. Its coordinate is marginalised out (Schur complement, so
    what remains is what the match knows whatever u is) and given a variance of
    CORRIDOR_ALONG_SIGMA_M², i.e. no say; the measurement takes the guess's u coordinate.
    Returns (measurement (3,), information (3, 3)).
    """
    info = 0.5 * (information + information.T)
    _, evecs = np.linalg.eigh(info[:2, :2])
    basis = np.zeros((3, 3))                      # columns: along-track, cross-track, heading
    basis[:2, 0], basis[:2, 1], basis[2, 2] = evecs[:, 0], evecs[:, 1], 1.0
    b = basis.T @ info @ basis
    a, cross = max(b[0, 0], 1e-12), b[1:, 0].copy()
    kept = np.zeros((3, 3))
    kept[1:, 1:] = b[1:, 1:] - np.outer(cross, cross) / a
    kept[0, 0] = 1.0 / CORRIDOR_ALONG_SIGMA_M ** 2
    along = evecs[:, 0]
    measurement = np.asarray(pose, float).copy()
    measurement[:2] -= along * float(along @ (measurement[:2] - np.asarray(guess, float)[:2]))
    return measurement, basis @ kept @ basis.T


def heading_only(pose: np.ndarray, information: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A match as a constraint on heading only: the translation marginalised out (Schur complement)
    and given CORRIDOR_ALONG_SIGMA_M in both axes, the measurement's translation the guess's.
    pose, guess (3,) k in j's frame; information (3, 3) over (x, y, θ). Returns (measurement, information)."""
    info = 0.5 * (information + information.T)
    tt, tth = info[:2, :2], info[:2, 2]
    kept = np.zeros((3, 3))
    kept[:2, :2] = np.eye(2) / CORRIDOR_ALONG_SIGMA_M ** 2
    kept[2, 2] = max(float(info[2, 2] - tth @ np.linalg.solve(tt + 1e-12 * np.eye(2), tth)), 1e-12)
    measurement = np.array([guess[0], guess[1], pose[2]], float)
    return measurement, kept


def _conditioning(scatter: np.ndarray) -> float:
    """Smallest over largest eigenvalue of a 2x2 scatter/information: 0 for a corridor, 1 for a room."""
    ev = np.linalg.eigvalsh(0.5 * (scatter + scatter.T))
    return float(max(ev[0], 0.0) / max(ev[-1], 1e-12))
