"""The session pipeline: measurements in stamp order -> factors -> iSAM2 -> snapshots.

Deterministic by construction: the same sequence of ``add_odometry`` /
``add_scan`` calls gives the same estimate, whatever the batching, so the
server can rebuild a session by replaying its measurement log.
"""
from __future__ import annotations

import bisect
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from cairn.frontends.odometry import AlphaNoise, increment_with_covariance, start_to_end_frame
from cairn.frontends.pose2d import between, compose
from cairn.frontends.scan import LaserScan
from cairn.frontends.spots import SpotMeasurement
from cairn.frontends.submap import orient_scan
from cairn.graph.background import BackgroundWorker
from cairn.graph.backend import PoseGraph
from cairn.graph.config import FusionMode, SessionConfig
from cairn.graph.keyframes import Keyframe, KeyframeTrack
from cairn.graph.line_landmarks import LineLandmarks
from cairn.graph.local_matching import inverse_psd
from cairn.graph.loop_search import LoopSearch
from cairn.graph.measurement_input import MeasurementInput
from cairn.graph.refinement import ScansInMap, refinement_constraints
from cairn.graph.revisit import Revisits, transfer
from cairn.graph.sequential import SequentialMatching
from cairn.graph.snapshot import Snapshot
from cairn.graph.spot_map import SpotAssociator, SpotRecord

log = logging.getLogger(__name__)


@dataclass
class _Counters:
    scans_processed: int = 0
    spots_received: int = 0
    spots_before_first_scan: int = 0
    coasted: int = 0                    # scans placed by odometry since the last matched one
    refined: int = 0                    # keyframes before this one have been refined
    refinement_constraints: int = 0
    refinement_corridor: int = 0        # of which cross-track and heading only
    timings_s: dict = field(default_factory=lambda: {"optimisation": 0.0, "lines": 0.0, "refinement": 0.0})


class SlamPipeline:
    """One session's SLAM: odometry and scans in, an optimised trajectory out.

    The work is split by who owns the state: the input stage (graph.measurement_input), the
    keyframe track (graph.keyframes), sequential matching (graph.sequential), the pose graph
    (graph.backend), the loop search (graph.loop_search), line landmarks (graph.line_landmarks)
    and camera spots (graph.spot_map); this class passes each scan through them in order.
    """

    def __init__(self, config: SessionConfig | None = None):
        self.config = config or SessionConfig()
        c = self.config
        self._base2laser = np.array([c.base2laser.x, c.base2laser.y, c.base2laser.theta])
        self._noise = AlphaNoise(**c.odometry_noise.model_dump())
        self._input = MeasurementInput(c.wheels, c.max_odometry_wait_s, self._process, self._drain_spots, c.motion)
        self._odom = self._input.odometry
        self._track = KeyframeTrack()
        self._graph = PoseGraph(cauchy_scale=c.loop_closure.cauchy_scale)
        self._sequential = SequentialMatching(c)
        matching = c.fusion is not FusionMode.odometry
        self._worker = BackgroundWorker(c.background)
        self._loops = LoopSearch(c.loop_closure, self._sequential.icp, c.scan_matching.covariance_inflation,
                                 self._graph, self._track, self._worker)
        self._search_loops = c.loop_closure.enabled and matching
        self._lines = LineLandmarks(c.lines, self._base2laser, self._graph) if c.lines.enabled and matching else None
        self._revisits = Revisits(c, self._sequential.icp, self._track)
        self._spots = SpotAssociator(c.spots)
        self._pending_spots: list[tuple[float, int, SpotMeasurement, float | None, float | None]] = []
        self._spot_records: list[SpotRecord] = []
        self._version = 0
        self._since_update = 0          # keyframes added since the last iSAM2 update
        self._last_matched: tuple = ()  # (odom, keyframe node, pose in it) of the last scan matched
        self.counters = _Counters()

    # ------------------------------------------------------------------ input
    def add_odometry(self, stamp: float, pose, covariance=None, transition=None) -> None:
        """odom2base (3,) at ``stamp``; see :meth:`cairn.graph.measurement_input.MeasurementInput.add_odometry`."""
        self._input.add_odometry(stamp, pose, covariance, transition)

    def add_wheel_ticks(self, stamp: float, left_ticks: float, right_ticks: float) -> None:
        """Cumulative wheel encoder counts; integrated into odometry (seed 002 §3.1)."""
        self._input.add_wheel_ticks(stamp, left_ticks, right_ticks)

    def add_imu(self, stamp: float, yaw_rate: float) -> None:
        """IMU yaw rate, rad/s; its integral gives the heading change between wheel messages."""
        self._input.add_imu(stamp, yaw_rate)

    def add_scan(self, scan: LaserScan) -> None:
        """A laser scan; processed once odometry covers its stamp."""
        self._input.add_scan(scan)

    def add_spot(self, stamp: float, laser_id: str, u_px: float, v_px: float, range_m: float,
                 sigma_px: float | None = None, sigma_range_m: float | None = None) -> None:
        """A laser spot imaged at pixel (u, v) with the laser's range (seed 001 eq. 3.24).

        Raises SpotError naming the field when the session's rig cannot take it (unknown laser,
        pixel outside the image, range not positive). Processed once a scan at or after its stamp is.
        """
        spot = SpotMeasurement(laser_id, float(u_px), float(v_px), float(range_m))
        self._spots.check(spot)
        bisect.insort(self._pending_spots, (float(stamp), self.counters.spots_received, spot, sigma_px,
                                            sigma_range_m), key=lambda item: item[:2])
        self.counters.spots_received += 1
        self._input.drain()

    def _drain_spots(self) -> None:
        if self._pending_spots and self._track.scan_count:
            self._process_spots()

    # ------------------------------------------------------------- processing
    def _process_spots(self) -> None:
        """Spots up to the last processed scan: anchor each to a keyframe, find its wall, add its factor."""
        track = self._track
        stamps = track.scan_stamps
        last = stamps[-1]
        added = False
        landmarks = None                         # the line landmarks, read once per call
        while self._pending_spots and self._pending_spots[0][0] <= last:
            stamp, _, spot, sigma_px, sigma_range_m = self._pending_spots.pop(0)
            i = int(np.searchsorted(stamps, stamp, side="right")) - 1
            if i < 0:
                self.counters.spots_before_first_scan += 1
                continue
            # Base pose at the spot's stamp in scan i's keyframe: the scan's offset, then odometry
            rel = track.scan_rel[i]
            if stamp > stamps[i] and self._odom.covers(stamp):
                rel = compose(rel, between(track.scan_odom[i], self._odom.interpolate(stamp)[0]))
            node = int(track.scan_keyframe[i])
            base2map = compose(self._graph.pose(node), rel)
            if landmarks is None:
                landmarks = ({k: (self._graph.line_key(k), line) for k, line in self._graph.line_landmarks().items()}
                             if self._lines is not None else {})
            record, factor = self._spots.observe(stamp, spot, sigma_px, sigma_range_m, node,
                                                 self._graph.pose_key(node), rel, base2map, landmarks)
            self._spot_records.append(record)
            if factor is not None:
                self._graph.add_factor(factor)
                added = True
        if added:
            t0 = time.perf_counter()
            self._graph.update()
            self._loops.estimate_moved()
            self._add_time("optimisation", t0)

    def _process(self, scan: LaserScan, odom: np.ndarray, odom_cov) -> None:
        odom = np.asarray(odom, float)
        track = self._track
        scan_index = track.scan_count
        self.counters.scans_processed += 1
        self._odom.prune(scan.stamp)
        jumped = self._input.take_jump()
        if len(track) and not jumped and self._coast(scan, odom):
            return
        sm = self.config.scan_matching
        points_laser = scan.points(max_range_m=self.config.map.max_range_m)
        r = np.hypot(points_laser[:, 0], points_laser[:, 1])
        match_laser = points_laser[(r <= sm.max_range_m) & (r >= sm.min_range_m)]
        oriented = orient_scan(match_laser, scan.angle_increment, self._base2laser, sm.voxel_m)

        if not len(track):
            node = self._graph.add_first(odom)
            track.add_keyframe(Keyframe(node, scan_index, scan.stamp, odom, odom_cov, oriented, points_laser))
            self._hang(scan.stamp, odom, node, np.zeros(3))
            if self._lines is not None:
                self._lines.keyframe(node, odom, points_laser, scan.angle_increment)
            self._update_graph()
            self._sequential.keyframe_added(track, None)
            return

        if self._revisits.anchor is not None:
            self._revisit_scan(scan, odom, odom_cov, oriented, points_laser)
            return
        last = track.last
        # Odometry increment from the last keyframe, with its covariance
        delta_odom, cov_odom = increment_with_covariance(last.odom, last.odom_cov, odom, odom_cov, self._noise)
        if jumped:
            m = self.config.motion
            cov_odom = cov_odom + np.diag([m.jump_sigma_m ** 2, m.jump_sigma_m ** 2, m.jump_sigma_rad ** 2])
        inc = self._sequential.increment(oriented.points, delta_odom, cov_odom)
        if not self._sequential.is_keyframe(inc.delta, scan.stamp - last.stamp):
            self._hang(scan.stamp, odom, last.node, inc.delta)
            return
        estimate = compose(self._graph.pose(last.node), inc.delta)
        if self._anchor_to_old(scan, odom, odom_cov, oriented, estimate, last.node):
            return
        self._add_keyframe(scan, odom, odom_cov, oriented, points_laser, last.node, inc, estimate)

    def _hang(self, stamp: float, odom: np.ndarray, node: int, rel: np.ndarray) -> None:
        """A matched scan (or a keyframe's) hangs off keyframe ``node`` at ``rel`` (3,)."""
        self._track.add_scan(stamp, odom, node, rel)
        self._last_matched = (odom, node, np.asarray(rel, float))

    def _coast(self, scan: LaserScan, odom: np.ndarray) -> bool:
        """A scan that moved less than ``scan_matching.min_travel_m`` / ``min_turn_rad`` since the last
        matched one, and would make no keyframe: it hangs where the last matched scan did, at that
        scan's pose and the (calibrated) odometry since. True when it did."""
        sm = self.config.scan_matching
        odom0, node, rel0 = self._last_matched
        step = between(odom0, odom)
        if math.hypot(step[0], step[1]) >= sm.min_travel_m or abs(step[2]) >= sm.min_turn_rad:
            return False
        rel = compose(rel0, self._sequential.calibrated(step))
        anchor = self._revisits.anchor
        if anchor is not None:
            moved, dt = self._revisits.moved_from_anchoring(rel), scan.stamp - anchor.stamp
        else:
            moved, dt = rel, scan.stamp - self._track.last.stamp
        if self._sequential.is_keyframe(moved, dt):
            return False
        self._track.add_scan(scan.stamp, odom, node, rel)
        self.counters.coasted += 1
        return True

    def _add_keyframe(self, scan: LaserScan, odom, odom_cov, oriented, points_laser, parent: int, inc, estimate,
                      from_old: bool = False) -> None:
        """The scan as a new keyframe, its edge ``inc`` from keyframe ``parent`` (the last keyframe, or the
        old one a revisit leaves from)."""
        track = self._track
        node = self._graph.add_next(estimate)
        self._graph.add_between(parent, node, inc.delta, inverse_psd(start_to_end_frame(inc.delta, inc.covariance)),
                                inc.kind)
        travelled = None
        if from_old:
            last = track.last
            travelled = float(np.hypot(*between(last.odom, odom)[:2]))
        track.add_keyframe(Keyframe(node, track.scan_count, scan.stamp, odom, odom_cov, oriented, points_laser),
                           inc.delta, inc.covariance, parent, travelled)
        self._hang(scan.stamp, odom, node, np.zeros(3))
        if from_old and self._search_loops:
            self._loops.closer.note_revisit(parent, node)
        if self._lines is not None:
            self._lines.keyframe(node, estimate, points_laser, scan.angle_increment)
        if self._search_loops and self._loops.keyframe(node, oriented, estimate):
            self._loops.land()
            self._revisits.forget_maps()
            self._since_update = 0
        else:
            self._update_graph()
        self._sequential.keyframe_added(track, None if from_old else inc)

    def _keyframe_poses(self) -> np.ndarray:
        """(k, 3) every keyframe's estimate, as the loop search reads them."""
        track = self._track
        return self._loops.poses_with(len(track), self._graph.pose(track.last.node))[:-1]

    def _anchor_to_old(self, scan: LaserScan, odom, odom_cov, oriented, estimate, last_node: int) -> bool:
        """A would-be keyframe near an old one, with the estimate certain enough: anchor the scan to the
        old keyframe instead (graph.revisit). True when it did."""
        if not (self.config.keyframes.reuse and self._search_loops):
            return False
        track = self._track
        poses = self._loops.poses_with(len(track), estimate)[:-1]
        near = self._revisits.candidates(poses, estimate)
        if not near.size:
            return False
        d = np.hypot(*(poses[near, :2] - estimate[:2]).T)
        sig_xy, sig_th = self._loops.closer.relative_sigma(near, last_node, track.drift_var, d)
        certain = np.flatnonzero(self._revisits.certain_enough(sig_xy, sig_th))
        if not certain.size:
            self._revisits.counters["refused"] += 1
            return False
        j, sig_xy, sig_th = int(near[certain[0]]), float(sig_xy[certain[0]]), float(sig_th[certain[0]])
        matcher = self._revisits.matcher(j, lambda: poses)
        guess = between(poses[j], estimate)
        prior = np.diag([sig_xy ** 2, sig_xy ** 2, sig_th ** 2]) + 1e-8 * np.eye(3)
        inc = self._sequential.fused(matcher, oriented.points, guess, prior, guess)
        if not self._revisits.good_enough(inc.match, guess, prior):
            self._revisits.counters["refused"] += 1
            return False
        self._revisits.anchor_at(j, inc.delta, inc.covariance, odom, odom_cov, scan.stamp, switch=False)
        self._revisits.counters["anchored_scans"] += 1
        self._hang(scan.stamp, odom, j, inc.delta)
        return True

    def _revisit_scan(self, scan: LaserScan, odom, odom_cov, oriented, points_laser) -> None:
        """A scan while anchored to an old keyframe: matched against its local map; anchored on to the old
        keyframe nearest once it has moved a keyframe's distance, or a new keyframe when none is near or
        the match is lost."""
        rv, track = self._revisits, self._track
        a = rv.anchor
        delta_odom, cov_odom = increment_with_covariance(a.odom, a.odom_cov, odom, odom_cov, self._noise)
        guess, cov_guess = rv.guess(self._sequential.calibrated(delta_odom), cov_odom)
        inc = self._sequential.fused(rv.matcher(a.node, self._keyframe_poses), oriented.points, guess, cov_guess,
                                     delta_odom)
        moved = rv.moved_from_anchoring(inc.delta)
        lost = inc.match is None
        if not lost and not self._sequential.is_keyframe(moved, scan.stamp - a.stamp):
            rv.counters["anchored_scans"] += 1
            self._hang(scan.stamp, odom, a.node, inc.delta)
            return
        poses = self._keyframe_poses()
        map_pose = compose(poses[a.node], inc.delta)
        near = np.zeros(0, dtype=np.int64) if lost else rv.candidates(poses, map_pose)
        j = int(near[0]) if near.size else None
        if j is not None:
            rel, cov = transfer(inc.delta, inc.covariance, between(poses[a.node], poses[j]))
            rv.anchor_at(j, rel, cov, odom, odom_cov, scan.stamp, switch=True)
            rv.counters["anchored_scans"] += 1
            self._hang(scan.stamp, odom, j, rel)
            return
        rv.release()
        self._add_keyframe(scan, odom, odom_cov, oriented, points_laser, a.node, inc, map_pose, from_old=True)

    # Keyframes without a loop are handed to iSAM2 this many at a time: their edges chain on from the
    # last optimised one, so until then their estimates are its pose composed with the edges, and
    # the re-elimination at the top of the tree is shared by the batch
    UPDATE_EVERY_KEYFRAMES = 4

    def _update_graph(self) -> None:
        self._since_update += 1
        if self._since_update < self.UPDATE_EVERY_KEYFRAMES:
            return
        t0 = time.perf_counter()
        self._graph.update()
        self._since_update = 0
        self._add_time("optimisation", t0)
        if self._search_loops:
            self._loops.retract_contradicted()      # the loops that waited for this update

    def _add_time(self, what: str, t0: float) -> None:
        timings = self.counters.timings_s
        timings[what] = timings.get(what, 0.0) + time.perf_counter() - t0

    def settle(self) -> None:
        """The session is idle: settle loop conflicts left waiting; refine the map if the config asks
        (graph.refinement), keyframes not yet refined."""
        t0 = time.perf_counter()
        if self._search_loops and self._loops.flush():
            self._loops.land()
        if self._graph.pending:
            self._graph.update()
        if self._search_loops:
            self._loops.retract_contradicted(paced=False)
        self._add_time("optimisation", t0)
        cfg = self.config.refinement
        c = self.counters
        n = len(self._track)
        if not cfg.enabled or n <= c.refined:
            return
        t0 = time.perf_counter()
        keyframes = [k for k in range(c.refined, n) if k % cfg.every_keyframes == 0]
        poses, scans = self._graph.poses(), self._track.scans
        args = (poses, scans)
        rest = (self._sequential.icp, cfg, self.config.scan_matching.covariance_inflation, ScansInMap(poses, scans))
        # every other keyframe's matches in the background thread, the rest here meanwhile
        half = self._worker.submit(refinement_constraints, *args, keyframes[1::2], *rest)
        constraints = refinement_constraints(*args, keyframes[0::2], *rest) + half.result()
        constraints.sort(key=lambda r: r.k)
        c.refined = n
        for r in constraints:
            self._graph.add_between(r.j, r.k, r.measurement, inverse_psd(start_to_end_frame(r.measurement, r.covariance)),
                                    "refinement", robust=True)
        if constraints:
            self._graph.reoptimise_batch(final=True)
            self._loops.estimate_moved()
            self._revisits.forget_maps()
        c.refinement_constraints += len(constraints)
        c.refinement_corridor += sum(r.corridor for r in constraints)
        self._add_time("refinement", t0)

    def close(self) -> None:
        """Stop the session's background thread (the session ends)."""
        self._worker.close()

    def release(self) -> None:
        """The session is idle: give back the background thread (the next job starts one again)."""
        self._worker.close()

    def line_landmarks(self) -> dict[int, np.ndarray]:
        """{k: (ρ m, α rad)} optimised line landmarks, map frame (empty unless lines are enabled)."""
        return self._graph.line_landmarks()

    # ----------------------------------------------------------------- output
    def status(self) -> dict:
        c = self.counters
        g = self._graph
        track = self._track
        timings = {**c.timings_s, **self._sequential.timings_s, "loop_search": self._loops.seconds["loop_search"]}
        timings["optimisation"] += self._loops.seconds["optimisation"]
        timings["lines"] += self._lines.seconds if self._lines is not None else 0.0
        return {
            "odometry_received": self._input.odometry_received,
            "scans_received": self._input.scans_received,
            "scans_processed": c.scans_processed,
            "scans_coasted": c.coasted,
            "scans_pending": self._input.scans_pending,
            "waiting": self._input.waiting(),
            "scans_without_odometry": self._input.scans_without_odometry,
            "odometry_jumps": self._input.odometry_jumps,
            "keyframes": len(track),
            "last_stamp": float(track.scan_stamps[-1]) if track.scan_count else None,
            "scan_matching": dict(self._sequential.matcher.counters.__dict__),
            "optimiser": {
                "factors": len(g.records) + (1 if g.size else 0),
                "updates": g.updates,
                "batch_optimisations": g.batch_optimisations,
                "last_update_ms": round(g.last_update_ms, 3),
                "total_s": round(g.optimise_s, 4),
            },
            "loop_closures": dict(self._loops.closer.counters.__dict__),
            "lines": {"landmarks": self._lines.landmarks if self._lines is not None else 0, "factors": g.line_factors},
            "spots": {"received": c.spots_received, "pending": len(self._pending_spots),
                      "processed": len(self._spot_records),
                      "factors": sum(r.has_factor for r in self._spot_records),
                      "before_first_scan": c.spots_before_first_scan,
                      "factor_time_s": round(self._spots.timer.seconds, 4)},
            "refinement": {"keyframes_refined": c.refined, "constraints": c.refinement_constraints,
                           "corridor": c.refinement_corridor},
            "odometry_calibration": self._sequential.calibration.summary(),
            "revisits": dict(self._revisits.counters, anchored=self._revisits.anchor is not None),
            "timings_s": {k: round(v, 4) for k, v in timings.items()},
        }

    def snapshot(self, with_covariance: bool = False) -> Snapshot:
        """The current estimate: one pose per processed scan, keyframe scans for maps."""
        self._version += 1
        track = self._track
        if not track.scan_count:
            s = Snapshot.empty(self._base2laser)
            return Snapshot(**{**s.__dict__, "version": self._version, "status": self.status()})
        kf_poses = self._graph.current_poses()   # a look changes nothing later
        covs = None
        if with_covariance:
            covs = self._graph.marginal_covariances()[track.scan_keyframe]
        return Snapshot(
            version=self._version,
            stamps=track.scan_stamps.copy(),
            poses=track.scan_poses(kf_poses),
            covariances=covs,
            keyframe_index=np.asarray([kf.scan_index for kf in track.keyframes], dtype=int),
            keyframe_points=tuple(kf.points_laser for kf in track.keyframes),
            base2laser=self._base2laser.copy(),
            edges=self._graph.records,           # FactorRecord carries Edge's fields: no per-snapshot copies
            spots=tuple(r.to_map(kf_poses[r.node]) for r in self._spot_records),
            status=self.status(),
        )
