"""The scans' floor under a reference: how far a log's own scans pull away from its reference.

A reference trajectory is a measurement too (the shared logs' is a SLAM result), and where it
disagrees with the scans, a scan-based estimate cannot follow it there, however good its
frontends. This module measures that disagreement. It builds a pose graph on the reference:

- every pair of scans the reference puts within ``radius_m`` of each other and within
  ``max_turn_rad`` in heading is aligned by Cairn's point-to-line ICP, started from the
  reference; a match that passes the pipeline's quality gate becomes an edge with its closed-form
  covariance (inflated as the pipeline inflates it), under a Cauchy kernel;
- consecutive scans are also tied by the reference's own increments, as ideal odometry:
  unbiased, with sigma ``odometry_fraction`` of each step's distance and turn (and a fifth of
  it in rad per metre).

It solves from the reference and scores the optimum against it, as the referee scores an
estimate (SE(2)-aligned ATE). On a simulated log whose reference is its truth, the floor is
millimetres. Wherever it is larger, the scans and the reference disagree by about that much,
even with perfect odometry. An estimate closer to the reference than the floor has followed
the reference's odometry against its scans.

This is a figure of merit for the reference, not a strict bound for an estimate. Pairwise
alignment sees less than scan-to-submap matching, and a weaker ``odometry_fraction`` lets the
scans pull harder. So the floor is quoted with its fraction.

    floor = reference_floor(ref_stamps, ref_poses, carmen_log)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from cairn.clients.carmen import CarmenLog
from cairn.clients.evaluate import MAX_DT_S, aligned_ate_rmse, nearest_in_time
from cairn.frontends.errors import CairnError, DegenerateMatch
from cairn.frontends.icp import build_reference, match
from cairn.frontends.pose2d import between, wrap_angle
from cairn.frontends.scan import voxel_downsample
from cairn.graph.config import ScanMatching, SessionConfig
from cairn.graph.local_matching import icp_params

ODOMETRY_FRACTION = 0.05   # ideal odometry's sigma: 5 % of each step (medium noise's alpha1 in noisy_odometry.py)
RADIUS_M = 2.0             # scans this close by the reference are aligned
MAX_TURN_RAD = 0.8
MIN_INLIER_RATIO = 0.4     # the loop verifier's gate: a pair that overlaps less says too little
CAUCHY_SCALE = 1.0         # in sigmas, as the pipeline's loop closures


class FloorError(CairnError):
    """The reference and the log have too little in common for a floor."""


@dataclass(frozen=True)
class ScanFloor:
    """The scan-consistent trajectory nearest the reference, and its distance from it (m)."""

    scans: int                 # scans with a reference pose
    pairs: int                 # scan pairs aligned into the graph
    odometry_fraction: float
    ate_rmse_m: float          # of the optimum against the reference, SE(2)-aligned
    poses: np.ndarray = field(repr=False, compare=False)   # (scans, 3) the optimum, sensor poses

    def as_dict(self) -> dict:
        return {"scans": self.scans, "pairs": self.pairs, "odometry_fraction": self.odometry_fraction,
                "ate_rmse_m": self.ate_rmse_m}


def scan_floor(poses, points, odometry_fraction: float = ODOMETRY_FRACTION, radius_m: float = RADIUS_M,
               max_turn_rad: float = MAX_TURN_RAD, config: SessionConfig | None = None) -> ScanFloor:
    """The floor of scans placed at reference poses.

    poses   (n, 3) reference sensor poses in the map frame (x m, y m, θ rad), in the order driven
    points  n arrays (m_i, 2) of returns in each sensor frame, m
    config  the session config whose scan matching (ICP gates, range noise, inflation, quality
            gate, downsampling) aligns the pairs; the defaults when None
    """
    poses = np.asarray(poses, float).reshape(-1, 3)
    if len(points) != len(poses):
        raise FloorError(f"{len(poses)} poses but {len(points)} scans")
    if len(poses) < 2:
        raise FloorError("a floor needs at least two scans")
    if odometry_fraction <= 0:
        raise FloorError(f"odometry_fraction must be positive, got {odometry_fraction}")
    sm = (config or SessionConfig()).scan_matching
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*poses[0]), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    values = gtsam.Values()
    for i, p in enumerate(poses):
        values.insert(i, gtsam.Pose2(*p))
    for i in range(len(poses) - 1):
        step = between(poses[i], poses[i + 1])
        graph.add(gtsam.BetweenFactorPose2(i, i + 1, gtsam.Pose2(*step),
                                           _ideal_odometry_noise(step, odometry_fraction)))
    pairs = _aligned_pairs(poses, [np.asarray(p, float).reshape(-1, 2) for p in points], sm, radius_m, max_turn_rad)
    kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_SCALE)
    for i, j, pose, info in pairs:
        noise = gtsam.noiseModel.Robust.Create(kernel, gtsam.noiseModel.Gaussian.Information(info))
        graph.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*pose), noise))
    solved = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    optimum = np.array([[solved.atPose2(i).x(), solved.atPose2(i).y(), solved.atPose2(i).theta()]
                        for i in range(len(poses))])
    return ScanFloor(len(poses), len(pairs), odometry_fraction, aligned_ate_rmse(poses, optimum), optimum)


def _aligned_pairs(poses: np.ndarray, clouds: list[np.ndarray], sm: ScanMatching, radius_m: float,
                   max_turn_rad: float) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """(i, j, pose of j in i, information) for each overlapping pair whose ICP from the reference passes."""
    params = icp_params(sm)
    references, sources, pairs = {}, {}, []
    for i, j in sorted(cKDTree(poses[:, :2]).query_pairs(radius_m)):
        guess = between(poses[i], poses[j])
        if abs(float(wrap_angle(guess[2]))) > max_turn_rad:
            continue
        if i not in references:
            references[i] = build_reference(clouds[i])
        if j not in sources:
            sources[j] = voxel_downsample(clouds[j], sm.voxel_m)
        try:
            result = match(sources[j], references[i], guess, params)
        except DegenerateMatch:
            continue
        if result.inlier_ratio < MIN_INLIER_RATIO or result.rmse_m > sm.max_rmse_m:
            continue
        info = result.information / sm.covariance_inflation     # as the pipeline inflates its covariances
        pairs.append((i, j, result.pose, 0.5 * (info + info.T)))
    return pairs


def _ideal_odometry_noise(step: np.ndarray, fraction: float) -> gtsam.noiseModel.Base:
    """Probabilistic Robotics' alpha model with alphas (f, 0, f, f / 5), plus 5 mm and 2 mrad floors."""
    dist, turn = float(np.hypot(step[0], step[1])), abs(float(wrap_angle(step[2])))
    sigma_m = fraction * dist + 0.005
    sigma_rad = fraction * turn + 0.2 * fraction * dist + 0.002
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_m, sigma_m, sigma_rad]))


def reference_floor(stamps, poses, carmen: CarmenLog, odometry_fraction: float = ODOMETRY_FRACTION,
                    config: SessionConfig | None = None) -> ScanFloor:
    """The floor of a log's scans under a reference trajectory (stamps (n,) s, poses (n, 3) of the laser).

    Each scan takes the reference pose nearest in time within ``cairn.clients.evaluate.MAX_DT_S``;
    scans without one are left out. Returns within the session's scan-matching range are used.
    """
    stamps, poses = np.asarray(stamps, float), np.asarray(poses, float).reshape(-1, 3)
    order = np.argsort(stamps, kind="stable")
    stamps, poses = stamps[order], poses[order]
    if not len(stamps) or not len(carmen):
        raise FloorError("nothing to align: the reference or the log is empty")
    paired, nearest = nearest_in_time(stamps, np.array([s.stamp for s in carmen]))
    if paired.size < 2:
        raise FloorError(f"fewer than two scans of the log have a reference pose within {MAX_DT_S * 1000:g} ms")
    config = config or SessionConfig()
    points = [carmen.laser_scan(int(i)).points(max_range_m=config.scan_matching.max_range_m) for i in paired]
    return scan_floor(poses[nearest], points, odometry_fraction, config=config)
