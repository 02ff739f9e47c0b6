"""Spot factors: analytic Jacobians against numerical ones, and poses / walls recovered in a graph."""
from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from cairn.bench.spots import ROOM_WALLS, SIGMA_PX, SIGMA_RANGE_M, first_wall, seed_rig
from cairn.frontends.spots import SpotMeasurement, measure, triangulate, wall_lines
from cairn.graph.line_factors import landmark_line
from cairn.graph.spot_factors import (spot_error, spot_factor, spot_noise, spot_on_line_factor, spot_on_wall_factor,
                                spot_wall_error, spot_wall_noise)

EPS = 1e-6
LINES = wall_lines(ROOM_WALLS)


def _spots(rig, pose, rng, sigma_px=SIGMA_PX, sigma_range_m=SIGMA_RANGE_M):
    """(spot, wall line) of every laser from ``pose``, with measurement noise."""
    out = []
    for laser_id in rig.lasers:
        wall, _ = first_wall(pose, rig, laser_id, LINES)
        z = measure(pose, rig, laser_id, LINES[wall]) + rng.normal(0.0, [sigma_px, sigma_px, sigma_range_m])
        out.append((SpotMeasurement(laser_id, *z), LINES[wall]))
    return out


def _retracted(pose, j, eps):
    d = np.zeros(3)
    d[j] = eps
    p = gtsam.Pose2(*pose).retract(d)
    return np.array([p.x(), p.y(), p.theta()])


def test_spot_factor_jacobian_matches_numerical():
    rng, rig = np.random.default_rng(0), seed_rig()
    for _ in range(30):
        pose = np.array([*rng.uniform(-1.5, 1.5, 2), rng.uniform(-math.pi, math.pi)])
        for spot, wall in _spots(rig, pose, rng):
            _, h = spot_error(pose, rig, spot, wall, jacobians=True)
            num = np.column_stack([(spot_error(_retracted(pose, j, EPS), rig, spot, wall)
                                    - spot_error(_retracted(pose, j, -EPS), rig, spot, wall)) / (2 * EPS)
                                   for j in range(3)])
            np.testing.assert_allclose(h, num, rtol=1e-5, atol=1e-5)


def test_spot_wall_jacobians_match_numerical():
    rng = np.random.default_rng(0)
    for _ in range(50):
        pose = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
        point, line = rng.uniform(-2, 2, 2), np.array([rng.uniform(0, 4), rng.uniform(-math.pi, math.pi)])
        _, h_pose, h_line = spot_wall_error(pose, point, line, jacobians=True)
        num_pose = np.column_stack([(spot_wall_error(_retracted(pose, j, EPS), point, line)
                                     - spot_wall_error(_retracted(pose, j, -EPS), point, line)) / (2 * EPS)
                                    for j in range(3)])
        num_line = np.column_stack([(spot_wall_error(pose, point, line + d) - spot_wall_error(pose, point, line - d))
                                    / (2 * EPS) for d in np.eye(2) * EPS])
        np.testing.assert_allclose(h_pose, num_pose, atol=1e-6)
        np.testing.assert_allclose(h_line, num_line, atol=1e-6)


def _optimise(graph, values):
    return gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()


def test_direct_spot_factors_localise_a_pose_from_a_wrong_guess():
    rng, rig = np.random.default_rng(0), seed_rig()
    truth = np.array([0.2, 0.3, math.radians(45.0)])
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for spot, wall in _spots(rig, truth, rng):
        graph.add(spot_factor(X(0), rig, spot, wall, spot_noise(SIGMA_PX, SIGMA_RANGE_M)))
    values.insert(X(0), gtsam.Pose2(0.3, 0.45, math.radians(48.0)))
    est = _optimise(graph, values).atPose2(X(0))
    assert np.hypot(est.x() - truth[0], est.y() - truth[1]) < 2e-3
    assert abs(est.theta() - truth[2]) < math.radians(0.1)


def test_spot_on_wall_factors_localise_a_pose_from_a_wrong_guess():
    rng, rig = np.random.default_rng(0), seed_rig()
    truth = np.array([-0.4, 0.6, math.radians(10.0)])
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for spot, wall in _spots(rig, truth, rng):
        point = triangulate(rig, spot.laser_id, spot.u_px, spot.v_px, SIGMA_PX, spot.range_m, SIGMA_RANGE_M)
        graph.add(spot_on_wall_factor(X(0), point, wall, spot_wall_noise(point, truth, wall)))
    values.insert(X(0), gtsam.Pose2(-0.3, 0.5, math.radians(14.0)))
    est = _optimise(graph, values).atPose2(X(0))
    assert np.hypot(est.x() - truth[0], est.y() - truth[1]) < 5e-3
    assert abs(est.theta() - truth[2]) < math.radians(0.2)


def test_spot_on_line_factors_map_a_wall_from_known_poses():
    rng, rig = np.random.default_rng(0), seed_rig()
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4, 1e-4, 1e-5]))
    east = LINES[1]                                    # x = 2.5
    k = 0
    for i, y in enumerate(np.linspace(-1.0, 1.0, 5)):
        pose = np.array([0.5, y, math.radians(-30.0 + 15.0 * i)])
        graph.add(gtsam.PriorFactorPose2(X(i), gtsam.Pose2(*pose), pose_noise))
        values.insert(X(i), gtsam.Pose2(*pose))
        for spot, wall in _spots(rig, pose, rng):
            if np.allclose(wall, east):
                point = triangulate(rig, spot.laser_id, spot.u_px, spot.v_px, SIGMA_PX, spot.range_m, SIGMA_RANGE_M)
                graph.add(spot_on_line_factor(X(i), L(0), point, spot_wall_noise(point, pose, wall)))
                k += 1
    assert k >= 2
    # The landmark as the graph keeps it (graph.line_factors): a Pose2 on the wall, 20 cm and 3° off
    values.insert(L(0), gtsam.Pose2(2.3, 0.0, 0.05 - math.pi / 2))
    # Spots say nothing of where along the wall the landmark's anchor is: a weak prior holds it
    graph.add(gtsam.PriorFactorPose2(L(0), values.atPose2(L(0)), gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1e3, 1e3]))))
    line = landmark_line(_optimise(graph, values).atPose2(L(0)))
    assert abs(line[0] - 2.5) < 2e-3 and abs(line[1]) < 2e-3
