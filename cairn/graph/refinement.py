"""Map refinement: each keyframe matched against the other passes through its neighbourhood.

Loop closures tie a keyframe to one earlier place, found while the robot drove. Once a
run is over (or paused), every keyframe can be matched against a local map of all the
keyframes near it at the optimised estimate, except its own stretch of path (those are
tied by the sequential edges already). Each good match is one more robust constraint,
and a batch re-optimisation spreads them. Only small corrections count: this refines a
consistent map, it does not close loops.

A match in a corridor pins the corridor's cross-track position and heading but not where
along it the scan sits (its along-track "information" would be the odometry's, counted
twice). As a corridor loop does (cairn.graph.loops.without_along_track), it keeps what it knows:
its along-track part is marginalised out and its along-track offset is the estimate's
(``refinement.corridor_constraints``; off, such matches are skipped).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
from scipy.spatial import cKDTree

from cairn.frontends.errors import DegenerateMatch
from cairn.frontends.icp import IcpParams, ReferenceCloud, match
from cairn.frontends.pose2d import between, rotation, wrap_angle
from cairn.frontends.submap import OrientedScan, merged_reference
from cairn.graph.config import MapRefinement
from cairn.graph.local_matching import inverse_psd
from cairn.graph.loops import without_along_track


@dataclass(frozen=True)
class RefinementConstraint:
    """Keyframe k's pose in keyframe j's frame (3,) and its covariance (3, 3), from one scan-to-map match."""

    j: int
    k: int
    measurement: np.ndarray
    covariance: np.ndarray
    corridor: bool = False     # cross-track and heading only: the along-track offset is the estimate's


def refinement_constraints(poses: np.ndarray, scans: list[OrientedScan], keyframes: Iterable[int],
                           icp: IcpParams, cfg: MapRefinement, covariance_inflation: float,
                           placed: ScansInMap | None = None) -> list[RefinementConstraint]:
    """Constraints for ``keyframes`` against the others' local maps.

    poses (n, 3) optimised keyframe poses, map frame; scans: each keyframe's points with
    normals, base frame. The local map of k is every keyframe within ``radius_m`` of it and
    more than ``min_gap_keyframes`` away along the path; each constraint is k's pose in the
    nearest of them (j). The scans are placed in the map frame once and matched there: the
    same residuals as in j's frame, so the pose and its covariance only change frames.
    ``placed``: those placed scans, when the caller has them (threads refining halves share one).
    """
    poses = np.asarray(poses, float)
    tree = cKDTree(poses[:, :2])
    placed = placed if placed is not None else ScansInMap(poses, scans)
    out = []
    for k in keyframes:
        near = np.asarray(tree.query_ball_point(poses[k, :2], cfg.radius_m), dtype=np.int64)
        near = np.sort(near[np.abs(near - k) > cfg.min_gap_keyframes])
        if near.size < cfg.min_neighbours:
            continue
        j = int(near[np.argmin(np.hypot(*(poses[near, :2] - poses[k, :2]).T))])
        try:
            res = match(scans[k].points, placed.reference(near, cfg.voxel_m), poses[k], icp)
        except DegenerateMatch:
            continue
        if res.inlier_ratio < cfg.min_inlier_ratio or res.rmse_m > cfg.max_rmse_m:
            continue
        # Map frame -> j's frame: x_j = R_jᵀ (x - t_j), θ_j = θ - θ_j; linear, so the covariance rotates
        to_j = np.eye(3)
        to_j[:2, :2] = rotation(poses[j, 2]).T
        measurement, moved = between(poses[j], res.pose), res.pose - poses[k]
        covariance = to_j @ res.covariance @ to_j.T
        ev = np.linalg.eigvalsh(0.5 * (res.information[:2, :2] + res.information[:2, :2].T))
        corridor = bool(res.degenerate or ev[0] < cfg.min_conditioning * ev[-1])
        if corridor:
            if not cfg.corridor_constraints:
                continue
            guess = between(poses[j], poses[k])
            measurement, information = without_along_track(measurement, to_j @ res.information @ to_j.T, guess)
            moved, covariance = measurement - guess, inverse_psd(information)   # no along-track part
        if np.hypot(moved[0], moved[1]) > cfg.max_correction_m or abs(wrap_angle(moved[2])) > cfg.max_correction_rad:
            continue
        out.append(RefinementConstraint(j, k, measurement, covariance * covariance_inflation, corridor))
    return out


class ScansInMap:
    """Every keyframe's oriented points in the map frame, concatenated, for local maps cut from them.

    Filled scan by scan, so building it holds the result and one scan's temporaries, no more.
    """

    def __init__(self, poses: np.ndarray, scans: list[OrientedScan]):
        sizes = np.array([sc.size for sc in scans], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(sizes)])
        n = int(self._starts[-1])
        self.points, self.normals = np.empty((n, 2)), np.empty((n, 2))
        self.planar = np.empty(n, dtype=bool)
        cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        for i, sc in enumerate(scans):
            a, b = self._starts[i], self._starts[i + 1]
            c, s = cos[i], sin[i]
            pts, nrm = sc.points, sc.normals
            self.points[a:b, 0] = poses[i, 0] + c * pts[:, 0] - s * pts[:, 1]
            self.points[a:b, 1] = poses[i, 1] + s * pts[:, 0] + c * pts[:, 1]
            self.normals[a:b, 0] = c * nrm[:, 0] - s * nrm[:, 1]
            self.normals[a:b, 1] = s * nrm[:, 0] + c * nrm[:, 1]
            self.planar[a:b] = sc.planar

    def reference(self, keyframes: np.ndarray, voxel_m: float) -> ReferenceCloud:
        """The local map of keyframes (increasing), thinned to a voxel each."""
        starts, ends = self._starts[keyframes], self._starts[keyframes + 1]
        rows = np.repeat(ends - np.cumsum(ends - starts), ends - starts) + np.arange(int((ends - starts).sum()))
        return merged_reference(self.points[rows], self.normals[rows], self.planar[rows], voxel_m)
