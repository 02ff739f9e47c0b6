"""Pose–line factors: analytic Jacobians against numerical ones, and walls mapped in the graph."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from clients.sim import square_room, simulate_run
from graph.config import LineLandmarks, SessionConfig
from graph.line_factors import (FLOOR_SIGMA_ALPHA_RAD, FLOOR_SIGMA_RHO_M, landmark_from_observation, line_error,
                                measurement_noise, pose_line_factor)
from graph.pipeline import SlamPipeline
from worlds import feed_run, position_errors

EPS = 1e-6


def _numerical_jacobians(pose, base2laser, landmark, measured):
    """Central differences of line_error: pose through Pose2.retract (GTSAM's tangent), landmark in R²."""
    p = gtsam.Pose2(*pose)
    h_pose = np.zeros((2, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = EPS
        plus, minus = p.retract(d), p.retract(-d)
        h_pose[:, j] = (line_error((plus.x(), plus.y(), plus.theta()), base2laser, landmark, measured)
                        - line_error((minus.x(), minus.y(), minus.theta()), base2laser, landmark, measured)) / (2 * EPS)
    h_landmark = np.zeros((2, 2))
    for j in range(2):
        d = np.zeros(2)
        d[j] = EPS
        h_landmark[:, j] = (line_error(pose, base2laser, landmark + d, measured)
                            - line_error(pose, base2laser, landmark - d, measured)) / (2 * EPS)
    return h_pose, h_landmark


def _random_states(rng, n):
    """(pose, base2laser, landmark, measured) with the measurement near the prediction."""
    for _ in range(n):
        pose = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        base2laser = rng.uniform([-0.5, -0.5, -1.0], [0.5, 0.5, 1.0])
        landmark = np.array([rng.uniform(0.0, 6.0), rng.uniform(-math.pi, math.pi)])
        predicted = line_error(pose, base2laser, landmark, np.zeros(2))
        measured = predicted + rng.normal(0.0, [0.05, 0.05])
        yield pose, base2laser, landmark, measured


def test_jacobians_match_numerical_at_random_states():
    rng = np.random.default_rng(0)
    for pose, base2laser, landmark, measured in _random_states(rng, 50):
        _, h_pose, h_landmark = line_error(pose, base2laser, landmark, measured, jacobians=True)
        num_pose, num_landmark = _numerical_jacobians(pose, base2laser, landmark, measured)
        np.testing.assert_allclose(h_pose, num_pose, atol=1e-6)
        np.testing.assert_allclose(h_landmark, num_landmark, atol=1e-6)


@pytest.mark.parametrize("alpha", [math.pi - 1e-4, -math.pi + 1e-4, math.pi / 2 + 1e-4])
def test_jacobians_near_angle_wrap_and_flip(alpha):
    """α' near ±π (wrap) and a measurement whose normal points the other way (ρ flip)."""
    pose = np.array([0.3, -0.2, 0.1])
    base2laser = np.array([0.1, 0.05, 0.0])
    landmark = np.array([2.0, alpha + 0.1])
    for flipped in (False, True):
        measured = line_error(pose, base2laser, landmark, np.zeros(2))
        if flipped:
            measured = np.array([-measured[0], measured[1] + math.pi])
        e, h_pose, h_landmark = line_error(pose, base2laser, landmark, measured, jacobians=True)
        np.testing.assert_allclose(e, 0.0, atol=1e-9)
        num_pose, num_landmark = _numerical_jacobians(pose, base2laser, landmark, measured)
        np.testing.assert_allclose(h_pose, num_pose, atol=1e-6)
        np.testing.assert_allclose(h_landmark, num_landmark, atol=1e-6)


def test_custom_factor_linearises_with_the_analytic_jacobians():
    pose, base2laser = np.array([1.0, 2.0, 0.5]), np.array([0.2, 0.0, 0.0])
    measured = np.array([3.0, 0.3])
    landmark = landmark_from_observation(pose, base2laser, measured) + [0.01, 0.002]
    noise = gtsam.noiseModel.Unit.Create(2)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2(*pose))
    values.insert(L(0), landmark)
    factor = pose_line_factor(X(0), L(0), measured, base2laser, noise)
    _, h_pose, h_landmark = line_error(pose, base2laser, landmark, measured, jacobians=True)
    a, _ = factor.linearize(values).jacobian()
    np.testing.assert_allclose(a, np.hstack([h_pose, h_landmark]), atol=1e-12)
    # The initial value is the observation carried into the map frame: zero error there
    exact = landmark_from_observation(pose, base2laser, measured)
    np.testing.assert_allclose(line_error(pose, base2laser, exact, measured), 0.0, atol=1e-12)


def test_the_factor_floors_are_the_session_defaults():
    lines = LineLandmarks()
    assert (lines.floor_sigma_rho_m, lines.floor_sigma_alpha_rad) == (FLOOR_SIGMA_RHO_M, FLOOR_SIGMA_ALPHA_RAD)


def test_noise_floor_and_kernel():
    tiny = np.diag([1e-10, 1e-10])
    robust = measurement_noise(tiny, 0.02, 0.01, 1.345)
    gaussian = measurement_noise(tiny, 0.02, 0.01, None)
    np.testing.assert_allclose(gaussian.whiten(np.array([0.02, 0.01])), [1.0, 1.0], rtol=1e-4)
    assert isinstance(robust, gtsam.noiseModel.Robust)


def _true_lines(walls):
    """(ρ, α) of each wall's infinite line, map frame."""
    out = []
    for x0, y0, x1, y1 in walls:
        t = np.array([x1 - x0, y1 - y0]) / math.hypot(x1 - x0, y1 - y0)
        n = np.array([t[1], -t[0]])
        out.append((float(n @ [x0, y0]), math.atan2(n[1], n[0])))
    return out


def _line_error(estimate, truth):
    """(|Δρ| m, |Δα| rad) of two (ρ, α) lines, with either normal direction."""
    best = (math.inf, math.inf)
    for sign, turn in ((1.0, 0.0), (-1.0, math.pi)):
        d_alpha = abs(math.remainder(estimate[1] + turn - truth[1], 2 * math.pi))
        d_rho = abs(sign * estimate[0] - truth[0])
        if d_alpha < math.pi / 2 and d_rho + d_alpha < sum(best):
            best = (d_rho, d_alpha)
    return best


@pytest.fixture(scope="module")
def square_runs():
    run = simulate_run(square_room(), 400, np.random.default_rng(0), "medium")
    out = {}
    for enabled in (False, True):
        pipeline = SlamPipeline(SessionConfig(lines={"enabled": enabled}))
        feed_run(pipeline, run)
        out[enabled] = pipeline
    return run, out


def test_square_room_landmarks_match_the_walls(square_runs):
    run, pipelines = square_runs
    status = pipelines[True].status()["lines"]
    landmarks = pipelines[True].line_landmarks()
    assert status["landmarks"] == len(landmarks) >= 4
    assert status["factors"] > status["landmarks"]
    truth = _true_lines(run.plan.walls)
    for rho_alpha in landmarks.values():
        d_rho, d_alpha = min((_line_error(rho_alpha, t) for t in truth), key=sum)
        assert d_rho < 0.03 and d_alpha < math.radians(1.0)


def test_square_room_poses_no_worse_with_lines(square_runs):
    run, pipelines = square_runs

    def rmse(p):
        return float(np.sqrt(np.mean(position_errors(p.snapshot().poses, run.true_poses) ** 2)))

    assert pipelines[False].status()["lines"]["factors"] == 0
    # Both are millimetres here (about 5 mm): a tenth of that, or a millimetre, is no worse
    assert rmse(pipelines[True]) <= max(1.1 * rmse(pipelines[False]), rmse(pipelines[False]) + 0.001)
