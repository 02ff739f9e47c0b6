"""Sequential matching: each scan's increment from the last keyframe, from odometry and the local map.

The odometry increment (calibrated online, frontends.calibration) is the initial guess of a
match against the local map of the recent keyframes (graph.local_matching); the edge is their
Covariance Intersection (seed 000 eqs. 1-8), the match alone, or the odometry alone, by the
session's fusion mode.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cairn.frontends.calibration import OdometryCalibrator
from cairn.frontends.fusion import covariance_intersection
from cairn.frontends.icp import IcpResult
from cairn.frontends.pose2d import between
from cairn.frontends.submap import assemble_reference
from cairn.graph.config import FusionMode, SessionConfig
from cairn.graph.keyframes import KeyframeTrack
from cairn.graph.local_matching import SubmapMatcher, icp_params, inverse_psd


@dataclass(frozen=True)
class Increment:
    """A scan's pose in the last keyframe (3,), its covariance (3, 3, start frame), how it was formed
    ("odometry" | "scan" | "fused"), and the match behind it, if any."""

    delta: np.ndarray
    covariance: np.ndarray
    kind: str
    match: IcpResult | None
    raw_odometry: np.ndarray      # the odometry increment before calibration


class SequentialMatching:
    """Owns the local map of the recent keyframes and the odometry calibration."""

    def __init__(self, config: SessionConfig):
        self.config = config
        sm = config.scan_matching
        self.icp = icp_params(sm)
        self.matcher = SubmapMatcher(sm, self.icp)
        self.calibration = OdometryCalibrator()
        self.timings_s = {"scan_matching": 0.0, "fusion": 0.0}

    def increment(self, points_base: np.ndarray, delta_odom: np.ndarray, cov_odom: np.ndarray) -> Increment:
        """The scan (points (m, 2), base frame) relative to the last keyframe, odometry increment given."""
        return self.fused(self.matcher, points_base, self.calibrated(delta_odom), cov_odom, delta_odom)

    def calibrated(self, delta_odom: np.ndarray) -> np.ndarray:
        """The odometry increment with the learnt systematic error removed (when calibration is on)."""
        return self.calibration.correct(delta_odom) if self.config.odometry_calibration else delta_odom

    def fused(self, matcher: SubmapMatcher | None, points_base: np.ndarray, guess: np.ndarray, cov_guess: np.ndarray,
              raw: np.ndarray) -> Increment:
        """The scan's pose in the frame of ``matcher``'s local map: its match from ``guess`` (3,) with
        covariance (3, 3), fused with the guess (or either alone, by the fusion mode)."""
        mode = self.config.fusion
        if (mode is FusionMode.odometry or matcher is None or matcher.reference is None
                or points_base.shape[0] < self.icp.min_inliers):
            return Increment(guess, cov_guess, "odometry", None, raw)
        delta_odom, cov_odom = guess, cov_guess
        t0 = time.perf_counter()
        result = matcher.match(points_base, delta_odom, cov_odom)
        t1 = time.perf_counter()
        self.timings_s["scan_matching"] += t1 - t0
        if result is None:
            return Increment(delta_odom, cov_odom, "odometry", None, raw)
        inflation = self.config.scan_matching.covariance_inflation
        if mode is FusionMode.icp:
            return Increment(result.pose, result.covariance * inflation, "scan", result, raw)
        # CI fusion, seed 000 eqs. (3)-(4)
        fused = covariance_intersection(delta_odom, inverse_psd(cov_odom), result.pose,
                                        result.information / inflation, self.config.ci_criterion)
        self.timings_s["fusion"] += time.perf_counter() - t1
        return Increment(fused.mean, fused.covariance, "fused", result, raw)

    def keyframe_added(self, track: KeyframeTrack, increment: Increment | None) -> None:
        """Learn the odometry calibration from the keyframe's match; make the local map anew.

        The local map holds the newest keyframe and the ``submap_keyframes - 1`` its sequential edges
        come from, placed by the sequential chain, in the newest keyframe's frame: a loop closure
        corrects the map globally but must not bend the local one.
        """
        if increment is not None and increment.match is not None:
            self.calibration.update(increment.raw_odometry, increment.match.pose, increment.match.information)
        t0 = time.perf_counter()
        # the newest keyframe and those its sequential edges come from, placed by the chain
        members = track.ancestors(len(track) - 1, self.config.scan_matching.submap_keyframes)[::-1]
        chain = track.chain
        ref = assemble_reference(between(chain[members[-1]], chain[members]), [track.scans[i] for i in members],
                                 0.5 * self.config.scan_matching.voxel_m)
        self.matcher.set_reference(ref if ref.size >= self.icp.min_inliers else None)
        self.timings_s["scan_matching"] += time.perf_counter() - t0

    def is_keyframe(self, delta, dt: float) -> bool:
        """The scan is far enough from the last keyframe, in distance, turn and time."""
        k = self.config.keyframes
        if dt < k.min_interval_s:
            return False
        return bool(np.hypot(delta[0], delta[1]) >= k.min_distance_m or abs(delta[2]) >= k.min_rotation_rad)
