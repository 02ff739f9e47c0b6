"""The pose-graph backend: iSAM2 fed only new factors, plus a batch re-optimisation.

Keyframe ``i`` is the GTSAM variable ``X(i)``; line landmark ``k`` (optional) is ``L(k)``. Relative-pose factors are
GTSAM's C++ ``BetweenFactorPose2``; their covariance is in the Pose2 tangent
space at the measurement (end frame), as GTSAM defines it.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from cairn.graph.errors import GraphError
from cairn.graph.loop_outliers import Constraint, between_chi2, loop_inliers
from cairn.graph.line_factors import (FLOOR_SIGMA_ALPHA_RAD, FLOOR_SIGMA_RHO_M, HUBER_SCALE, landmark_line,
                                pose_line_factor)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FactorRecord:
    """What was added, kept for export and for batch re-optimisation."""

    i: int
    j: int
    measurement: np.ndarray     # (3,) pose of j in i
    information: np.ndarray     # (3, 3) tangent space at the measurement
    kind: str
    robust: bool


def gaussian_from_information(information: np.ndarray) -> gtsam.noiseModel.Base:
    info = 0.5 * (information + information.T)
    return gtsam.noiseModel.Gaussian.Information(info)


BATCH_MAX_ITERATIONS = 50
# A batch stops once an iteration lowers the error by less than this fraction. While mapping, 1e-3:
# from iSAM2's estimate the last tenth of a per cent of a robust graph's error takes as many
# iterations as the rest, and iSAM2 goes on from the batch at every keyframe; the final estimate
# (``final=True``) is converged to 1e-5.
BATCH_RELATIVE_TOLERANCE = 1e-3
FINAL_RELATIVE_TOLERANCE = 1e-5


def gauss_newton(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int = 50,
                 relative_tolerance: float = 1e-5, max_halvings: int = 5) -> gtsam.Values:
    """Gauss-Newton with step halving: linearise, solve, retract; keep a step only if the error falls.

    For graphs with Python CustomFactors. GTSAM's optimizers spend about ten times what one
    linearise + solve costs per iteration on such graphs (Intel with Python line factors: 0.22 s
    against 22 ms; with C++ factors only the two agree), so the loop is run from here.
    Stops when an accepted step lowers the error by less than ``relative_tolerance``.
    """
    values, error = gtsam.Values(initial), graph.error(initial)
    for _ in range(max_iterations):
        delta = graph.linearize(values).optimize()
        for _ in range(max_halvings + 1):
            candidate = values.retract(delta)
            new_error = graph.error(candidate)
            if new_error <= error:
                break
            delta = delta.scale(0.5)
        else:
            return values                  # no step lowers the error: at a minimum, to this precision
        decrease = error - new_error
        values, error = candidate, new_error
        if decrease <= relative_tolerance * max(error, 1e-12):
            break
    return values


class PoseGraph:
    """Incremental 2D pose graph over keyframes."""

    def __init__(self, relinearize_m: float = 0.01, relinearize_rad: float = 0.01, relinearize_skip: int = 1,
                 cauchy_scale: float = 1.0):
        params = gtsam.ISAM2Params()
        # a variable is relinearised once its delta exceeds these in position or heading
        thresholds = gtsam.ISAM2ThresholdMap()
        for symbol in ("x", "l"):
            thresholds.insert((symbol, np.array([relinearize_m, relinearize_m, relinearize_rad])))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = relinearize_skip
        self._params = params
        self._isam = gtsam.ISAM2(params)
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._all_factors = gtsam.NonlinearFactorGraph()
        self._records: list[FactorRecord] = []
        self._loop_arrays: tuple | None = None   # the loops' (i, j, measurement, information) stacked, when read
        self._record_factors: list[gtsam.NonlinearFactor] = []   # the factor of each record
        self._other_factors: list[gtsam.NonlinearFactor] = []    # prior, lines, spots
        self._retracted: list[tuple[FactorRecord, gtsam.NonlinearFactor]] = []   # loops out of the graph
        self._prior: tuple[np.ndarray, np.ndarray] | None = None
        self._n = 0
        self._cauchy_scale = cauchy_scale
        self._values = gtsam.Values()        # the estimate when last read in full (see ``_estimate``)
        self._stale = False                  # iSAM2 has updated since
        self._poses: np.ndarray | None = None   # keyframe rows of the full estimate, when read
        self.updates = 0
        self.batch_optimisations = 0
        self.optimise_s = 0.0
        self.last_update_ms = 0.0
        self._landmarks: list[int] = []
        self._python_factors = False   # CustomFactors (camera spots): the batch uses gauss_newton
        self.line_factors = 0

    @property
    def size(self) -> int:
        return self._n

    @property
    def _estimate(self) -> gtsam.Values:
        """The whole estimate, read from iSAM2 once per update that needs it (an O(n) copy)."""
        if self._stale:
            self._values = self._isam.calculateEstimate()
            self._stale = False
        return self._values

    def _set_estimate(self, values: gtsam.Values) -> None:
        self._values, self._stale, self._poses = values, False, None

    def _updated(self) -> None:
        """iSAM2 changed the estimate: reads go to it, not to the last copy."""
        self._stale, self._poses = True, None

    @property
    def records(self) -> tuple[FactorRecord, ...]:
        return tuple(self._records)

    def add_first(self, pose, sigmas=(1e-3, 1e-3, 1e-4)) -> int:
        """The first keyframe, anchored by a prior (x m, y m, theta rad sigmas)."""
        if self._n:
            raise GraphError("the graph already has a first pose")
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, float))
        p = gtsam.Pose2(*map(float, pose))
        f = gtsam.PriorFactorPose2(X(0), p, noise)
        self._new_factors.add(f)
        self._all_factors.add(f)
        self._other_factors.append(f)
        self._new_values.insert(X(0), p)
        self._prior = (np.asarray(pose, float), np.asarray(sigmas, float))
        self._n = 1
        return 0

    def add_next(self, initial_pose) -> int:
        """A new keyframe variable with its initial estimate; returns its index."""
        i = self._n
        self._new_values.insert(X(i), gtsam.Pose2(*map(float, initial_pose)))
        self._n += 1
        return i

    def add_between(self, i: int, j: int, measurement, information, kind: str, robust: bool = False) -> None:
        """Relative pose of j in i with its information (tangent space at the measurement)."""
        info = np.asarray(information, float)
        noise = gaussian_from_information(info)
        if robust:
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(self._cauchy_scale), noise)
        f = gtsam.BetweenFactorPose2(X(i), X(j), gtsam.Pose2(*map(float, measurement)), noise)
        self._new_factors.add(f)
        self._all_factors.add(f)
        self._records.append(FactorRecord(i, j, np.asarray(measurement, float), info, kind, robust))
        if kind == "loop":
            self._loop_arrays = None
        self._record_factors.append(f)

    def add_line_landmark(self, k: int, initial: gtsam.Pose2) -> None:
        """A line landmark L(k) with its initial value (graph.line_factors.landmark_pose)."""
        self._new_values.insert(L(k), initial)
        self._landmarks.append(k)

    def add_line_observation(self, i: int, k: int, measured, covariance, base2laser, base2map,
                             floor_sigmas=(FLOOR_SIGMA_RHO_M, FLOOR_SIGMA_ALPHA_RAD),
                             huber_scale: float | None = HUBER_SCALE, anchors: bool = False) -> None:
        """Keyframe i (estimated at base2map) saw landmark k as the laser-frame line ``measured`` (ρ, α)
        with covariance (2, 2); ``anchors`` for the sighting the landmark was made from."""
        landmark = (self._new_values.atPose2(L(k)) if self._new_values.exists(L(k))
                    else self._isam.calculateEstimatePose2(L(k)))
        f = pose_line_factor(X(i), L(k), measured, covariance, base2laser, base2map, landmark,
                             floor_sigmas[0], floor_sigmas[1], huber_scale, anchors)
        self._new_factors.add(f)
        self._all_factors.add(f)
        self._other_factors.append(f)
        self.line_factors += 1

    def add_factor(self, factor: gtsam.NonlinearFactor) -> None:
        """Any other factor on the graph's variables (camera spots); kept for batch re-optimisation."""
        self._python_factors |= isinstance(factor, gtsam.CustomFactor)
        self._new_factors.add(factor)
        self._all_factors.add(factor)
        self._other_factors.append(factor)

    @staticmethod
    def pose_key(i: int) -> int:
        return X(i)

    @staticmethod
    def line_key(k: int) -> int:
        return L(k)

    def line_landmarks(self) -> dict[int, np.ndarray]:
        """{k: (ρ ≥ 0 m, α rad)} current estimate of every line landmark, map frame."""
        return {k: landmark_line(self._estimate.atPose2(L(k))) for k in self._landmarks
                if self._estimate.exists(L(k))}

    @property
    def pending(self) -> bool:
        """Factors or variables added since the last update."""
        return bool(self._new_factors.size() or self._new_values.size())

    def update(self, extra_iterations: int = 0) -> None:
        """Hand iSAM2 the new factors and values only, then clear them."""
        t0 = time.perf_counter()
        self._isam.update(self._new_factors, self._new_values)
        for _ in range(extra_iterations):
            self._isam.update()
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._updated()
        dt = time.perf_counter() - t0
        self.updates += 1
        self.optimise_s += dt
        self.last_update_ms = 1e3 * dt

    def reoptimise_batch(self, start: gtsam.Values | None = None, final: bool = False) -> None:
        """Levenberg-Marquardt over the whole graph from the current estimate (or ``start``), then
        restart iSAM2 on it.

        Used when a loop closure lands: iSAM2's incremental relinearisation can
        lag behind a large correction. ``final``: converged tightly (the session settles).
        """
        if self._new_factors.size():
            self.update()
        t0 = time.perf_counter()
        start = self._estimate if start is None else start
        tolerance = FINAL_RELATIVE_TOLERANCE if final else BATCH_RELATIVE_TOLERANCE
        if self._python_factors:
            result = gauss_newton(self._all_factors, start, BATCH_MAX_ITERATIONS, tolerance)
        else:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(BATCH_MAX_ITERATIONS)
            params.setRelativeErrorTol(tolerance)
            result = gtsam.LevenbergMarquardtOptimizer(self._all_factors, start, params).optimize()
        self._isam = gtsam.ISAM2(self._params)
        self._isam.update(self._all_factors, result)
        self._updated()
        self.batch_optimisations += 1
        self.optimise_s += time.perf_counter() - t0

    def _restart(self, start: gtsam.Values) -> None:
        """iSAM2 made afresh on every factor, linearised at ``start``."""
        t0 = time.perf_counter()
        self._isam = gtsam.ISAM2(self._params)
        self._isam.update(self._all_factors, start)
        self._updated()
        self.optimise_s += time.perf_counter() - t0

    def loop_chi2(self, pairs: set[tuple[int, int]] | None = None) -> dict[tuple[int, int], float]:
        """{(i, j): squared Mahalanobis residual at the current estimate} of every loop closure, or of the
        loops between the keyframe ``pairs`` given (their poses read alone)."""
        if self._loop_arrays is None:
            loops = [rec for rec in self._records if rec.kind == "loop"]
            self._loop_arrays = (np.array([r.i for r in loops], dtype=np.int64), np.array([r.j for r in loops], dtype=np.int64),
                                 np.array([r.measurement for r in loops]).reshape(-1, 3),
                                 np.array([r.information for r in loops]).reshape(-1, 3, 3))
        i, j, z, info = self._loop_arrays
        if pairs is not None:
            rows = np.array([(a, b) in pairs for a, b in zip(i.tolist(), j.tolist())], dtype=bool)
            i, j, z, info = i[rows], j[rows], z[rows], info[rows]
        if not i.size:
            return {}
        if pairs is None:
            poses = self.poses()
        else:
            keys = np.unique(np.concatenate([i, j]))
            poses = np.zeros((self._n, 3))
            poses[keys] = [self.pose(int(k)) for k in keys]
        chi2 = between_chi2(i, j, z, info, poses)
        return {(a, b): c for a, b, c in zip(i.tolist(), j.tolist(), chi2.tolist())}

    def loop_count(self) -> int:
        """Loop closures in the graph."""
        if self._loop_arrays is None:
            self.loop_chi2(set())              # stacks the loops' arrays
        return int(self._loop_arrays[0].size)

    def retracted_loops(self) -> list[tuple[int, int]]:
        """(i, j) of the loop closures out of the graph (``retract_outlier_loops``)."""
        return [(rec.i, rec.j) for rec, _ in self._retracted]

    def retract_outlier_loops(self, inlier_chi2: float) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """Take out the loop closures the rest of the graph contradicts; put back those it now supports.

        Graduated non-convexity (Yang et al. 2020) with the truncated-least-squares loss over
        the pose graph: the prior and the sequential edges are known inliers; every loop ever
        accepted, in the graph or retracted before, is Gaussian. GNC needs no good starting
        point, so a wrong loop that bent the estimate is found once enough right ones
        contradict it, which the loops' Cauchy kernels alone cannot undo from inside the
        basin the wrong loop made; and since retracted loops keep their vote, right loops
        that arrived one at a time against two wrong ones win once they outnumber them.
        A loop whose residual at GNC's optimum stays beyond ``inlier_chi2`` (weight < 0.5)
        is out of the graph, the rest in; the whole graph is then re-optimised from GNC's
        poses (also when nothing changed, if they lie in a better basin). GNC runs on the
        keyframes the loops touch, the chains between them folded (graph.loop_outliers).
        Returns (retracted, reinstated) loops as (i, j).
        """
        if self._new_factors.size():
            self.update()
        candidates = [(rec, f) for rec, f in zip(self._records, self._record_factors) if rec.kind == "loop"]
        n_active = len(candidates)
        candidates += self._retracted
        if not candidates:
            return [], []
        t0 = time.perf_counter()
        poses = self.poses()
        known = [Constraint(r.i, r.j, r.measurement, r.information) for r in self._records if r.kind != "loop"]
        loops = [Constraint(r.i, r.j, r.measurement, r.information) for r, _ in candidates]
        inlier, moved = loop_inliers(poses, self._prior, known, loops, inlier_chi2)
        self.optimise_s += time.perf_counter() - t0
        retracted = [(c[0].i, c[0].j) for c, ok in zip(candidates[:n_active], inlier[:n_active]) if not ok]
        reinstated = [(c[0].i, c[0].j) for c, ok in zip(candidates[n_active:], inlier[n_active:]) if ok]
        if retracted or reinstated:
            kept = [(rec, f) for rec, f in zip(self._records, self._record_factors) if rec.kind != "loop"]
            kept += [c for c, ok in zip(candidates, inlier) if ok]
            self._retracted = [c for c, ok in zip(candidates, inlier) if not ok]
            self._records = [rec for rec, _ in kept]
            self._loop_arrays = None
            self._record_factors = [f for _, f in kept]
            self._all_factors = gtsam.NonlinearFactorGraph()
            for f in self._other_factors + self._record_factors:
                self._all_factors.add(f)
        start = gtsam.Values(self._estimate)
        for i in range(self._n):
            start.update(X(i), gtsam.Pose2(*map(float, moved[i])))
        if retracted or reinstated or self._all_factors.error(start) < self._all_factors.error(self._estimate):
            # GNC's poses are the pose graph's optimum already: iSAM2 restarts from them, and the
            # keyframes' updates carry the walls' and spots' factors the rest of the way
            self._restart(start)
        if retracted or reinstated:
            log.info("loop closures the graph contradicts: %s retracted, %s reinstated", retracted, reinstated)
        return retracted, reinstated

    def pose(self, i: int) -> np.ndarray:
        """(3,) current estimate of keyframe i (read alone: no copy of the whole estimate); a keyframe
        not yet handed to iSAM2 reads its initial estimate."""
        key = X(i)
        if self._new_values.exists(key):
            p = self._new_values.atPose2(key)
        else:
            p = self._values.atPose2(key) if not self._stale else self._isam.calculateEstimatePose2(key)
        return np.array([p.x(), p.y(), p.theta()])

    def poses(self) -> np.ndarray:
        """(n, 3) current estimate of every keyframe, in index order (factors pending go to iSAM2 first)."""
        if self._n == 0:
            return np.zeros((0, 3))
        if self.pending:
            self.update()
        return self.optimised_poses()

    def current_poses(self) -> np.ndarray:
        """(n, 3) every keyframe's estimate as it stands, without handing iSAM2 what waits: those not
        yet handed to it read their initial estimates. Reading it changes nothing later."""
        optimised = self.optimised_poses()
        if len(optimised) == self._n:
            return optimised
        rest = [self._new_values.atPose2(X(i)) for i in range(len(optimised), self._n)]
        return np.vstack([optimised, np.array([[p.x(), p.y(), p.theta()] for p in rest]).reshape(-1, 3)])

    def optimised_poses(self) -> np.ndarray:
        """(m, 3) iSAM2's estimate of the keyframes it holds (those not yet handed to it left out)."""
        if self._n == 0 or not self._isam.size():
            return np.zeros((0, 3))
        if self._poses is None:
            values = self._estimate
            arr = np.asarray(gtsam.utilities.extractPose2(values), float).reshape(-1, 3)
            keys = np.asarray(values.keys(), np.uint64)
            n_keyframes = int(np.count_nonzero((keys >> np.uint64(56)) == X(0) >> 56))
            self._poses = arr[len(arr) - n_keyframes:]
            self._poses.flags.writeable = False
        return self._poses

    def marginal_covariance(self, i: int) -> np.ndarray:
        return np.asarray(self._isam.marginalCovariance(X(i)))

    def marginal_covariances(self) -> np.ndarray:
        """(n, 3, 3) marginal covariances of every keyframe (tangent space), from the full graph."""
        if self._n == 0:
            return np.zeros((0, 3, 3))
        values = self._estimate
        if self._new_values.size():   # every factor's keys must have a value: iSAM2's, or the initial one
            values = gtsam.Values(values)
            values.insert(self._new_values)
        marginals = gtsam.Marginals(self._all_factors, values)
        return np.stack([np.asarray(marginals.marginalCovariance(X(i))) for i in range(self._n)])

    def error(self) -> float:
        return float(self._all_factors.error(self._estimate))
