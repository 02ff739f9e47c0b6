"""The session pipeline: measurements in stamp order -> factors -> iSAM2 -> snapshots.

Deterministic by construction: the same sequence of ``add_odometry`` /
``add_scan`` calls gives the same estimate, whatever the batching, so the
server can rebuild a session by replaying its measurement log.
"""
from __future__ import annotations

import bisect
import logging
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from frontends.calibration import OdometryCalibrator
from frontends.fusion import covariance_intersection
from frontends.line_association import AssociationParams, LineMap
from frontends.odometry import (AlphaNoise, PoseUncertainty, increment_with_covariance,
                                start_to_end_frame)
from frontends.pose2d import between, compose, wrap_angle
from frontends.scan import LaserScan
from frontends.spots import SpotMeasurement
from frontends.submap import OrientedScan, assemble_reference, orient_scan
from graph.backend import PoseGraph
from graph.config import FusionMode, SessionConfig
from graph.line_factors import landmark_pose
from graph.line_map import associate_segments
from graph.local_matching import SubmapMatcher, icp_params, inverse_psd
from graph.loops import LoopCloser, VerifyJob
from graph.measurement_input import MeasurementInput
from graph.offload import Offload
from graph.refinement import refinement_constraints
from graph.snapshot import Snapshot
from graph.spot_map import SpotAssociator, SpotRecord

log = logging.getLogger(__name__)

# A keyframe's line segments are observed this many keyframes after it, so that their extraction
# (graph.offload) overlaps the keyframes in between
LINE_LAG_KEYFRAMES = 2


@dataclass
class _Keyframe:
    node: int
    scan_index: int
    stamp: float
    odom: np.ndarray            # odom2base at the stamp
    scan: OrientedScan          # matching points with normals, base frame
    points_laser: np.ndarray    # (m, 2) all returned beams, laser frame (for maps)
    odom_cov: PoseUncertainty | None = None


@dataclass
class _Counters:
    scans_processed: int = 0
    spots_received: int = 0
    spots_before_first_scan: int = 0
    timings_s: dict = field(default_factory=lambda: {"scan_matching": 0.0, "fusion": 0.0, "optimisation": 0.0})


@dataclass(frozen=True)
class _Search:
    """A loop search handed over, until its outcome lands."""

    job: VerifyJob
    ticket: int                   # its job's in graph.offload
    poses: np.ndarray             # the estimate it was proposed from: the gate judges against it
    drift: np.ndarray


class SlamPipeline:
    """One session's SLAM: odometry and scans in, an optimised trajectory out."""

    def __init__(self, config: SessionConfig | None = None):
        self.config = config or SessionConfig()
        c = self.config
        self._base2laser = np.array([c.base2laser.x, c.base2laser.y, c.base2laser.theta])
        self._noise = AlphaNoise(**c.odometry_noise.model_dump())
        sm = c.scan_matching
        self._icp = icp_params(sm)
        self._loops = LoopCloser(c.loop_closure, self._icp, sm.covariance_inflation)
        self._offload = Offload(self._loops.verifier, c.background)
        self._search: _Search | None = None         # the loop search not landed yet
        self._line_wait: deque[tuple] = deque()  # (ticket, node, base2map) of the keyframes' segments
        self._path_m: list[float] = []          # distance travelled to each keyframe
        self._chain: list[np.ndarray] = []      # keyframe poses composed from sequential edges only
        self._drift_var: list[np.ndarray] = []  # chain variance (m^2, rad^2) to each keyframe
        self._input = MeasurementInput(c.wheels, c.max_odometry_wait_s, self._process, self._drain_spots)
        self._odom = self._input.odometry
        self._calibration = OdometryCalibrator()
        self._graph = PoseGraph(cauchy_scale=c.loop_closure.cauchy_scale)
        self._keyframes: list[_Keyframe] = []
        self._scan_stamps: list[float] = []
        self._scan_kf: list[int] = []            # keyframe node each processed scan hangs from
        self._scan_rel: list[np.ndarray] = []    # pose of the scan in its keyframe
        self._matcher = SubmapMatcher(sm, self._icp)   # owns the local map of recent keyframes
        self._line_map = LineMap(AssociationParams(match_map=c.lines.match_map))
        # Sightings of each wall (association id) not yet in the graph; graph landmark keys count up
        self._line_tracks: dict[int, list[tuple[int, np.ndarray, tuple[float, float], np.ndarray]]] = {}
        self._line_keys = 0
        self._spots = SpotAssociator(c.spots)
        self._pending_spots: list[tuple[float, int, SpotMeasurement, float | None, float | None]] = []
        self._spot_records: list[SpotRecord] = []
        self._scan_odom: list[np.ndarray] = []   # odometry pose at each processed scan, for spot offsets
        self._refined = 0                         # keyframes before this one have been refined
        self._examined_conflicts: set[tuple[int, int]] = set()   # loops in conflict that GNC kept
        self._last_retraction = 0          # keyframe count at the last look (the first waits retract_every too)
        self._refinement_constraints = 0
        self._refinement_corridor = 0      # of which cross-track and heading only
        self._version = 0
        self.counters = _Counters()

    # ------------------------------------------------------------------ input
    def add_odometry(self, stamp: float, pose, covariance=None, transition=None) -> None:
        """odom2base (3,) at ``stamp``; see :meth:`graph.measurement_input.MeasurementInput.add_odometry`."""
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
        if self._pending_spots and self._scan_stamps:
            self._process_spots()

    # ------------------------------------------------------------- processing
    def _process_spots(self) -> None:
        """Spots up to the last processed scan: anchor each to a keyframe, find its wall, add its factor."""
        last = self._scan_stamps[-1]
        added = False
        landmarks = None                         # the line landmarks, read once per call
        while self._pending_spots and self._pending_spots[0][0] <= last:
            stamp, _, spot, sigma_px, sigma_range_m = self._pending_spots.pop(0)
            i = bisect.bisect_right(self._scan_stamps, stamp) - 1
            if i < 0:
                self.counters.spots_before_first_scan += 1
                continue
            # Base pose at the spot's stamp in scan i's keyframe: the scan's offset, then odometry
            rel = self._scan_rel[i]
            if stamp > self._scan_stamps[i] and self._odom.covers(stamp):
                rel = compose(rel, between(self._scan_odom[i], self._odom.interpolate(stamp)[0]))
            node = self._scan_kf[i]
            base2map = compose(self._graph.pose(node), rel)
            if landmarks is None:
                landmarks = ({k: (self._graph.line_key(k), line) for k, line in self._graph.line_landmarks().items()}
                             if self.config.lines.enabled else {})
            record, factor = self._spots.observe(stamp, spot, sigma_px, sigma_range_m, node,
                                                 self._graph.pose_key(node), rel, base2map, landmarks)
            self._spot_records.append(record)
            if factor is not None:
                self._graph.add_factor(factor)
                added = True
        if added:
            t0 = time.perf_counter()
            self._graph.update()
            self._add_time("optimisation", t0)

    def _process(self, scan: LaserScan, odom: np.ndarray, odom_cov) -> None:
        self._scan_odom.append(np.asarray(odom, float))
        sm = self.config.scan_matching
        points_laser = scan.points(max_range_m=self.config.map.max_range_m)
        r = np.hypot(points_laser[:, 0], points_laser[:, 1])
        match_laser = points_laser[(r <= sm.max_range_m) & (r >= sm.min_range_m)]
        oriented = orient_scan(match_laser, scan.angle_increment, self._base2laser, sm.voxel_m)
        points_base = oriented.points
        scan_index = len(self._scan_stamps)
        self._scan_stamps.append(scan.stamp)
        self.counters.scans_processed += 1
        self._odom.prune(scan.stamp)

        if not self._keyframes:
            node = self._graph.add_first(odom)
            self._submit_lines(node, np.asarray(odom, float), points_laser, scan.angle_increment)
            self._add_keyframe(node, scan_index, scan.stamp, odom, odom_cov, oriented, points_laser)
            self._path_m.append(0.0)
            self._chain.append(np.asarray(odom, float))
            self._drift_var.append(np.zeros(2))
            self._scan_kf.append(node)
            self._scan_rel.append(np.zeros(3))
            self._graph.update()
            self._rebuild_reference()
            return

        last = self._keyframes[-1]
        # Odometry increment from the last keyframe, with its covariance
        delta_odom, cov_odom = increment_with_covariance(last.odom, last.odom_cov, odom, odom_cov, self._noise)
        raw_odom = delta_odom
        if self.config.odometry_calibration:
            delta_odom = self._calibration.correct(delta_odom)
        delta, cov, kind, matched = self._estimate_increment(points_base, delta_odom, cov_odom)

        if self._is_keyframe(delta, scan.stamp - last.stamp):
            kf_pose = self._graph.pose(last.node)
            estimate = compose(kf_pose, delta)
            node = self._graph.add_next(estimate)
            self._graph.add_between(last.node, node, delta, inverse_psd(start_to_end_frame(delta, cov)), kind)
            self._land_lines(node - LINE_LAG_KEYFRAMES)
            t0 = time.perf_counter()
            self._graph.update()
            self._add_time("optimisation", t0)
            self._add_keyframe(node, scan_index, scan.stamp, odom, odom_cov, oriented, points_laser)
            if matched is not None:
                self._calibration.update(raw_odom, matched.pose, matched.information)
            self._path_m.append(self._path_m[-1] + float(np.hypot(delta[0], delta[1])))
            self._chain.append(compose(self._chain[-1], delta))
            self._drift_var.append(self._drift_var[-1] + np.array([cov[0, 0] + cov[1, 1], cov[2, 2]]))
            self._scan_kf.append(node)
            self._scan_rel.append(np.zeros(3))
            if self.config.loop_closure.enabled and self.config.fusion is not FusionMode.odometry:
                self._close_loops(node, points_base)
            # after the loop search, so that the child verifies first: its outcome is wanted sooner
            self._submit_lines(node, estimate, points_laser, scan.angle_increment)
            self._rebuild_reference()
        else:
            self._scan_kf.append(last.node)
            self._scan_rel.append(delta)

    def _estimate_increment(self, points_base, delta_odom, cov_odom):
        """Increment from the last keyframe: odometry, scan matching, or their CI fusion."""
        mode = self.config.fusion
        if (mode is FusionMode.odometry or self._matcher.reference is None
                or points_base.shape[0] < self._icp.min_inliers):
            return delta_odom, cov_odom, "odometry", None
        t0 = time.perf_counter()
        result = self._matcher.match(points_base, delta_odom, cov_odom)
        self._add_time("scan_matching", t0)
        if result is None:
            return delta_odom, cov_odom, "odometry", None
        inflation = self.config.scan_matching.covariance_inflation
        icp_cov = result.covariance * inflation
        if mode is FusionMode.icp:
            return result.pose, icp_cov, "scan", result
        # CI fusion, seed 000 eqs. (3)-(4)
        t0 = time.perf_counter()
        icp_info = result.information / inflation
        fused = covariance_intersection(delta_odom, inverse_psd(cov_odom), result.pose, icp_info,
                                        self.config.ci_criterion)
        self._add_time("fusion", t0)
        return fused.mean, fused.covariance, "fused", result

    def _close_loops(self, k: int, points_base: np.ndarray) -> None:
        """Land the previous keyframe's loop search, then propose keyframe k's and hand its verification over.

        The verification runs in the background (graph.offload) while the rest of this keyframe
        and the next one's scan match and update are done; it lands before the next search is
        proposed, so every decision of the search is the one it would take with the loop added
        at once. Only the factors arrive a keyframe later.
        """
        self._land_search()
        t0 = time.perf_counter()
        poses = self._graph.poses()
        path = np.asarray(self._path_m)
        drift = np.asarray(self._drift_var)
        j = self._loops.propose(k, poses, path, drift)
        if j is not None:
            job = self._loops.prepare(j, k, poses, np.asarray(self._chain), drift,
                                      [kf.scan for kf in self._keyframes], points_base)
            if job is not None:
                self._search = _Search(job, self._offload.submit("verify", job), poses, drift)
        self._add_time("loop_search", t0)

    def _land_search(self) -> None:
        """Book the outcome of the search in flight, if any; gate its match against the estimate it was made
        from and add what passes."""
        search, self._search = self._search, None
        if search is None:
            return
        t0 = time.perf_counter()
        found = self._loops.finish(search.job, self._offload.collect(search.ticket))
        self._add_time("loop_search", t0)
        if found is None:
            return
        loops = self._loops.gate(found, search.poses, search.drift)
        if not loops:
            return
        t0 = time.perf_counter()
        big = False
        for m in loops:
            info = inverse_psd(start_to_end_frame(m.measurement, m.covariance))
            self._graph.add_between(m.j, m.k, m.measurement, info, "loop", robust=True)
            err = m.measurement - m.guess
            lc = self.config.loop_closure
            big |= bool(np.hypot(err[0], err[1]) > lc.batch_after_m or abs(wrap_angle(err[2])) > lc.batch_after_rad)
        if big:
            self._graph.reoptimise_batch()
        else:
            self._graph.update(extra_iterations=2)
        self._retract_contradicted_loops()
        self._add_time("optimisation", t0)

    def _add_time(self, what: str, t0: float) -> None:
        timings = self.counters.timings_s
        timings[what] = timings.get(what, 0.0) + time.perf_counter() - t0

    def _retract_contradicted_loops(self, paced: bool = True) -> None:
        """A loop newly outside the gate at the optimum is a conflict: let GNC say which loops are wrong.

        Paced to one look per ``loop_closure.retract_every`` keyframes while mapping (a conflict
        waits for the next look, or for the session to settle)."""
        lc = self.config.loop_closure
        if not lc.retract_outliers or (paced and len(self._keyframes) - self._last_retraction < lc.retract_every):
            return
        conflicts = {ij for ij, chi2 in self._graph.loop_chi2().items() if chi2 > lc.gate_chi2}
        if conflicts <= self._examined_conflicts:
            return
        self._last_retraction = len(self._keyframes)
        removed, reinstated = self._graph.retract_outlier_loops(lc.gate_chi2)
        self._loops.retracted(removed, reinstated)
        self._examined_conflicts = {ij for ij, chi2 in self._graph.loop_chi2().items() if chi2 > lc.gate_chi2}

    def _submit_lines(self, node: int, base2map: np.ndarray, points_laser: np.ndarray,
                      angle_increment: float) -> None:
        """Hand over the segment extraction of a new keyframe's returns (laser frame); observed
        LINE_LAG_KEYFRAMES keyframes later."""
        lc = self.config.lines
        if lc.enabled and self.config.fusion is not FusionMode.odometry:
            ticket = self._offload.submit("segments", (points_laser, angle_increment, lc.min_length_m))
            self._line_wait.append((ticket, node, np.asarray(base2map, float)))

    def _land_lines(self, upto_node: int | None = None) -> None:
        """Observe the segments of the keyframes up to ``upto_node`` (all when None), in keyframe order."""
        while self._line_wait and (upto_node is None or self._line_wait[0][1] <= upto_node):
            t0 = time.perf_counter()
            ticket, node, base2map = self._line_wait.popleft()
            segments = self._offload.collect(ticket)
            self._add_time("lines", t0)
            self._observe_lines(node, base2map, segments)

    def _observe_lines(self, node: int, base2map: np.ndarray, segments: list) -> None:
        """Walls seen by a keyframe (estimated at base2map when it was made): landmarks L(k) on first
        sight, a pose–line factor per sighting.

        Segments (laser frame) are associated in the map frame through that estimate
        (frontends.line_association); the factors measure them in the laser frame.
        """
        lc = self.config.lines
        t0 = time.perf_counter()
        ids = associate_segments(self._line_map, segments, compose(base2map, self._base2laser))
        seen = set()
        for j, k in ids.items():
            track = self._line_tracks.setdefault(k, [])
            if track and node - track[0][0] >= lc.max_span_keyframes:
                self._land_track(self._line_tracks.pop(k))
                track = self._line_tracks.setdefault(k, [])
            track.append((node, np.asarray(base2map, float), (segments[j].rho, segments[j].alpha),
                          segments[j].covariance))
            seen.add(k)
        for k in [k for k in self._line_tracks if k not in seen]:
            self._land_track(self._line_tracks.pop(k))
        self._add_time("lines", t0)

    def _land_track(self, track) -> None:
        """A wall's run of sightings into the graph at once: one landmark and a factor per sighting.

        Batched, so iSAM2 re-eliminates the keyframes a landmark ties together once, not at every
        sighting; bounded (``lines.max_span_keyframes``), so a corridor wall seen from a hundred
        keyframes does not tie them all into one dense clique -- it continues as a new landmark.
        A wall seen fewer than ``lines.min_sightings`` times constrains too little and is left out.
        """
        lc = self.config.lines
        if len(track) < lc.min_sightings:
            return
        key = self._line_keys
        self._line_keys += 1
        _, base2map, measured, _ = track[0]
        self._graph.add_line_landmark(key, landmark_pose(base2map, self._base2laser, measured))
        for n, (node, base2map, measured, covariance) in enumerate(track):
            self._graph.add_line_observation(node, key, measured, covariance, self._base2laser, base2map,
                                             (lc.floor_sigma_rho_m, lc.floor_sigma_alpha_rad), lc.huber_scale,
                                             anchors=n == 0)

    def settle(self) -> None:
        """The session is idle: observe the lines and land the loop still in flight, settle loop conflicts
        left waiting; refine the map if the config asks (graph.refinement), keyframes not yet refined."""
        self._land_lines()
        self._land_search()
        t0 = time.perf_counter()
        if self._graph.pending:
            self._graph.update()      # the last keyframes' walls
        self._retract_contradicted_loops(paced=False)
        self._add_time("optimisation", t0)
        cfg = self.config.refinement
        if not cfg.enabled or len(self._keyframes) <= self._refined:
            return
        t0 = time.perf_counter()
        keyframes = [k for k in range(self._refined, len(self._keyframes)) if k % cfg.every_keyframes == 0]
        args = (self._graph.poses(), [kf.scan for kf in self._keyframes])
        rest = (self._icp, cfg, self.config.scan_matching.covariance_inflation)
        # every other keyframe's matches in the child, the rest here meanwhile; one constraint per keyframe
        ticket = self._offload.submit("refine", (*args, keyframes[1::2], *rest))
        constraints = refinement_constraints(*args, keyframes[0::2], *rest) + self._offload.collect(ticket)
        constraints.sort(key=lambda c: c.k)
        self._refined = len(self._keyframes)
        for c in constraints:
            self._graph.add_between(c.j, c.k, c.measurement, inverse_psd(start_to_end_frame(c.measurement, c.covariance)),
                                    "refinement", robust=True)
        if constraints:
            self._graph.reoptimise_batch()
        self._refinement_constraints += len(constraints)
        self._refinement_corridor += sum(c.corridor for c in constraints)
        self._add_time("refinement", t0)

    def release(self) -> None:
        """Stop the child process of frontend jobs until there is work again: an idle session holds
        no process. The map does not change."""
        self._offload.stop()

    def close(self) -> None:
        """Stop the child process of frontend jobs for good (the session can go on without it)."""
        self._offload.close()

    def line_landmarks(self) -> dict[int, np.ndarray]:
        """{k: (ρ m, α rad)} optimised line landmarks, map frame (empty unless lines are enabled)."""
        return self._graph.line_landmarks()

    def _is_keyframe(self, delta, dt: float) -> bool:
        k = self.config.keyframes
        if dt < k.min_interval_s:
            return False
        return bool(np.hypot(delta[0], delta[1]) >= k.min_distance_m or abs(delta[2]) >= k.min_rotation_rad)

    def _add_keyframe(self, node, scan_index, stamp, odom, odom_cov, oriented, points_laser) -> None:
        self._keyframes.append(_Keyframe(node, scan_index, stamp, np.asarray(odom, float), oriented, points_laser,
                                         odom_cov))

    def _rebuild_reference(self) -> None:
        """Local map of the recent keyframes, in the newest keyframe's frame.

        Placed by the sequential chain, not the global estimate: a loop closure
        corrects the map globally but must not bend the local one.
        """
        n = self.config.scan_matching.submap_keyframes
        recent = self._keyframes[-n:]
        chain = self._chain[-len(recent):]
        poses = np.array([between(chain[-1], c) for c in chain])
        ref = assemble_reference(poses, [kf.scan for kf in recent], 0.5 * self.config.scan_matching.voxel_m)
        self._matcher.set_reference(ref if ref.size >= self._icp.min_inliers else None)

    # ----------------------------------------------------------------- output
    def status(self) -> dict:
        c = self.counters
        g = self._graph
        return {
            "odometry_received": self._input.odometry_received,
            "scans_received": self._input.scans_received,
            "scans_processed": c.scans_processed,
            "scans_pending": self._input.scans_pending,
            "scans_without_odometry": self._input.scans_without_odometry,
            "keyframes": len(self._keyframes),
            "last_stamp": self._scan_stamps[-1] if self._scan_stamps else None,
            "scan_matching": dict(self._matcher.counters.__dict__),
            "optimiser": {
                "factors": len(g.records) + (1 if g.size else 0),
                "updates": g.updates,
                "batch_optimisations": g.batch_optimisations,
                "last_update_ms": round(g.last_update_ms, 3),
                "total_s": round(g.optimise_s, 4),
            },
            "loop_closures": dict(self._loops.counters.__dict__),
            "lines": {"landmarks": self._line_keys, "factors": g.line_factors},
            "spots": {"received": c.spots_received, "pending": len(self._pending_spots),
                      "processed": len(self._spot_records),
                      "factors": sum(r.has_factor for r in self._spot_records),
                      "before_first_scan": c.spots_before_first_scan,
                      "factor_time_s": round(self._spots.timer.seconds, 4)},
            "refinement": {"keyframes_refined": self._refined, "constraints": self._refinement_constraints,
                           "corridor": self._refinement_corridor},
            "odometry_calibration": self._calibration.summary(),
            "background": {"child_process": self._offload.in_child, "jobs": self._offload.submitted},
            "timings_s": {k: round(v, 4) for k, v in c.timings_s.items()},
        }

    def snapshot(self, with_covariance: bool = False) -> Snapshot:
        """The current estimate: one pose per processed scan, keyframe scans for maps."""
        self._version += 1
        if not self._scan_stamps:
            s = Snapshot.empty(self._base2laser)
            return Snapshot(**{**s.__dict__, "version": self._version, "status": self.status()})
        kf_poses = self._graph.poses()
        anchors = kf_poses[np.asarray(self._scan_kf)]
        poses = compose(anchors, np.asarray(self._scan_rel))
        covs = None
        if with_covariance:
            kf_covs = self._graph.marginal_covariances()
            covs = kf_covs[np.asarray(self._scan_kf)]
        records = self._graph.records
        edges = records           # FactorRecord carries Edge's fields: no per-snapshot copies
        return Snapshot(
            version=self._version,
            stamps=np.asarray(self._scan_stamps),
            poses=poses,
            covariances=covs,
            keyframe_index=np.asarray([kf.scan_index for kf in self._keyframes], dtype=int),
            keyframe_points=tuple(kf.points_laser for kf in self._keyframes),
            base2laser=self._base2laser.copy(),
            edges=edges,
            spots=tuple(r.to_map(kf_poses[r.node]) for r in self._spot_records),
            status=self.status(),
        )
