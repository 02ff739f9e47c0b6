"""The loop search of a session: at each keyframe, propose an old keyframe, verify, gate, add.

graph.loops decides (candidates, verification by scan matching, gates); this room applies its
decisions to the pose graph: robust loop factors, a batch re-optimisation when a loop moves the
estimate far, and -- paced -- the retraction of loops the rest of the graph contradicts.

A keyframe's verification runs in the session's background thread (graph.background) while the
session goes on with the next keyframe's scans, and lands at that next keyframe.
"""
from __future__ import annotations

import time
from concurrent.futures import Future

import numpy as np

from cairn.frontends.odometry import start_to_end_frame
from cairn.frontends.pose2d import wrap_angle
from cairn.frontends.submap import OrientedScan
from cairn.graph.background import BackgroundWorker
from cairn.graph.backend import PoseGraph
from cairn.graph.config import LoopClosure
from cairn.graph.keyframes import KeyframeTrack
from cairn.graph.local_matching import inverse_psd
from cairn.graph.loops import LoopCloser


class LoopSearch:
    """Owns the loop closer and the pacing of retractions; reads the keyframe track, writes the graph."""

    # A search reads every keyframe's estimate, which iSAM2 hands over as an O(n) copy: it is read
    # in full this often, and in between only the newest keyframes are read (older estimates move
    # when a loop lands, and then the copy is read afresh)
    POSES_REFRESH_KEYFRAMES = 10
    # A loop that moves the estimate by less than this waits for the next regular iSAM2 update (a few
    # keyframes later, sharing its re-elimination): no later proposal or gate could tell the difference
    DEFER_M = 0.05
    DEFER_RAD = 0.01

    def __init__(self, cfg: LoopClosure, icp, covariance_inflation: float, graph: PoseGraph, track: KeyframeTrack,
                 worker: BackgroundWorker):
        self.cfg = cfg
        self._worker = worker
        self._inflight: tuple | None = None   # (job, future outcome, poses and drift it was proposed from)
        self.closer = LoopCloser(cfg, icp, covariance_inflation)
        self._graph = graph
        self._track = track
        self._poses: np.ndarray | None = None
        self._poses_read_at = 0
        self._examined_conflicts: set[tuple[int, int]] = set()   # loops in conflict that GNC kept
        self._last_look = 0                # keyframe count at the last look for conflicts (the first waits too)
        self._unchecked: set[tuple[int, int]] = set()   # loops landed since that look
        self._big = False                  # the loops added move the estimate far: land them by a batch
        self.seconds = {"loop_search": 0.0, "optimisation": 0.0}

    def poses_with(self, k: int, estimate: np.ndarray) -> np.ndarray:
        """(k + 1, 3) keyframe estimates, keyframe k's (not in the graph yet) given."""
        return self._search_poses(k, estimate)

    def estimate_moved(self) -> None:
        """Something other than a loop moved old keyframes (a batch, spots, refinement)."""
        self._poses = None

    def keyframe(self, k: int, scan: OrientedScan, estimate: np.ndarray) -> bool:
        """Keyframe k (its points with normals, base frame; its initial estimate (3,)) is in the graph, not yet
        optimised: the previous keyframe's search lands, and keyframe k's is proposed and handed to the
        verification thread. True when a loop added corrects the estimate by more than
        ``DEFER_M`` / ``DEFER_RAD``: then ``land`` optimises at once; smaller corrections wait for the
        caller's next regular update."""
        t0 = time.perf_counter()
        loops = self._collect()
        track = self._track
        poses = self._search_poses(k, estimate)
        j = self.closer.propose(k, poses, track.path_m, track.drift_var)
        if j is not None:
            job = self.closer.prepare(j, k, poses, track.chain, track.drift_var, track.scans, scan,
                                      track.segment)
            if job is not None:
                self._inflight = (job, self._submit(job), poses, track.drift_var)
        self._poses = None if loops else poses[:k]      # a loop moves old keyframes: read them afresh
        urgent = self._add(loops)
        self.seconds["loop_search"] += time.perf_counter() - t0
        return urgent

    def flush(self) -> bool:
        """Land the search still in flight (the session settles); True when loops were added."""
        loops = self._collect()
        if loops:
            self._poses = None
            self._add(loops)
        return bool(loops)

    def _submit(self, job) -> Future:
        return self._worker.submit(self.closer.verifier.run, job)

    def _collect(self) -> list:
        """The search in flight, booked and gated against the estimate it was proposed from."""
        if self._inflight is None:
            return []
        job, future, poses, drift = self._inflight
        self._inflight = None
        found = self.closer.finish(job, future.result())
        return self.closer.gate(found, poses, drift) if found is not None else []

    def _add(self, loops) -> bool:
        """The loops' factors into the graph; whether one of them must land at once."""
        self._big = urgent = False
        for m in loops:
            info = inverse_psd(start_to_end_frame(m.measurement, m.covariance))
            self._graph.add_between(m.j, m.k, m.measurement, info, "loop", robust=True)
            self._unchecked.add((m.j, m.k))
            err = m.measurement - m.guess
            moved, turned = float(np.hypot(err[0], err[1])), abs(float(wrap_angle(err[2])))
            self._big |= moved > self.cfg.batch_after_m or turned > self.cfg.batch_after_rad
            urgent |= moved > self.DEFER_M or turned > self.DEFER_RAD
        return urgent

    def land(self) -> None:
        """Optimise after the loops ``keyframe`` added: a batch when one moves the estimate far, else the
        keyframe's own iSAM2 update (the next keyframes' updates carry its correction on; two more
        iterations at once changed no figure of the shared logs' replicated matrix); then look for
        loops the graph contradicts."""
        t0 = time.perf_counter()
        if self._big:
            self._graph.reoptimise_batch()
        else:
            self._graph.update()
        self.retract_contradicted()
        self.seconds["optimisation"] += time.perf_counter() - t0

    def retract_contradicted(self, paced: bool = True) -> None:
        """A loop outside the gate at the optimum is a conflict: let GNC say which loops are wrong.

        Paced to one look per ``loop_closure.retract_every`` keyframes while mapping, at the loops
        landed since the last look: a wrong loop shows as one of them the graph cannot satisfy,
        whichever of the two is wrong, and by then iSAM2 has had the keyframes since to converge.
        When the session settles, every loop is looked at."""
        cfg = self.cfg
        n = len(self._track)
        if not cfg.retract_outliers or not self._graph.loop_count():
            return
        if paced:
            if n - self._last_look < cfg.retract_every or not self._unchecked:
                return
            chi2 = self._graph.loop_chi2(self._unchecked)
        else:
            chi2 = self._graph.loop_chi2()
        self._last_look = n
        self._unchecked = set()
        conflicts = {ij for ij, c in chi2.items() if c > cfg.gate_chi2}
        if conflicts <= self._examined_conflicts:
            return
        self._poses = None
        removed, reinstated = self._graph.retract_outlier_loops(cfg.gate_chi2)
        self.closer.retracted(removed, reinstated)
        self._examined_conflicts = {ij for ij, c in self._graph.loop_chi2().items() if c > cfg.gate_chi2}

    def _search_poses(self, k: int, estimate: np.ndarray) -> np.ndarray:
        """(k + 1, 3) keyframe estimates for proposing and preparing a search at keyframe k, whose own
        estimate is given (it is not optimised yet)."""
        cache = self._poses
        if cache is None or k - self._poses_read_at >= self.POSES_REFRESH_KEYFRAMES:
            cache = self._graph.optimised_poses()[:k]
            self._poses_read_at = k
        if cache.shape[0] < k:
            cache = np.vstack([cache, [self._graph.pose(i) for i in range(cache.shape[0], k)]])
        return np.vstack([cache, np.asarray(estimate, float)[None]])
