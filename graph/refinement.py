"""Map refinement: each keyframe matched against the other passes through its neighbourhood.

Loop closures tie a keyframe to one earlier place, found while the robot drove. Once a
run is over (or paused), every keyframe can be matched against a local map of all the
keyframes near it at the optimised estimate, except its own stretch of path (those are
tied by the sequential edges already). Each good match is one more robust constraint,
and a batch re-optimisation spreads them. Only matches that pin down both axes count
(a corridor's along-track "information" would be the odometry's, counted twice), and
only small corrections: this refines a consistent map, it does not close loops.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
from scipy.spatial import cKDTree

from frontends.errors import DegenerateMatch
from frontends.icp import IcpParams, match
from frontends.pose2d import between, wrap_angle
from frontends.submap import OrientedScan, assemble_reference
from graph.config import MapRefinement


@dataclass(frozen=True)
class RefinementConstraint:
    """Keyframe k's pose in keyframe j's frame (3,) and its covariance (3, 3), from one scan-to-map match."""

    j: int
    k: int
    measurement: np.ndarray
    covariance: np.ndarray


def refinement_constraints(poses: np.ndarray, scans: list[OrientedScan], keyframes: Iterable[int],
                           icp: IcpParams, cfg: MapRefinement, covariance_inflation: float
                           ) -> list[RefinementConstraint]:
    """Constraints for ``keyframes`` against the others' local maps.

    poses (n, 3) optimised keyframe poses, map frame; scans: each keyframe's points with
    normals, base frame. The local map of k is every keyframe within ``radius_m`` of it and
    more than ``min_gap_keyframes`` away along the path, in the frame of the nearest one (j).
    """
    poses = np.asarray(poses, float)
    tree = cKDTree(poses[:, :2])
    out = []
    for k in keyframes:
        near = [i for i in tree.query_ball_point(poses[k, :2], cfg.radius_m) if abs(i - k) > cfg.min_gap_keyframes]
        if len(near) < cfg.min_neighbours:
            continue
        j = min(near, key=lambda i: float(np.hypot(*(poses[i, :2] - poses[k, :2]))))
        rel = np.array([between(poses[j], poses[i]) for i in near])
        reference = assemble_reference(rel, [scans[i] for i in near], cfg.voxel_m)
        guess = between(poses[j], poses[k])
        try:
            res = match(scans[k].points, reference, guess, icp)
        except DegenerateMatch:
            continue
        moved = res.pose - guess
        ev = np.linalg.eigvalsh(0.5 * (res.information[:2, :2] + res.information[:2, :2].T))
        if (res.inlier_ratio < cfg.min_inlier_ratio or res.rmse_m > cfg.max_rmse_m or res.degenerate
                or np.hypot(moved[0], moved[1]) > cfg.max_correction_m
                or abs(wrap_angle(moved[2])) > cfg.max_correction_rad
                or ev[0] < cfg.min_conditioning * ev[-1]):
            continue
        out.append(RefinementConstraint(j, k, res.pose, res.covariance * covariance_inflation))
    return out
