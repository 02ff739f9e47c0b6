"""Pose–line factors: GTSAM's BetweenFactorPose2 against the (ρ, α) measurement model, and walls mapped in the graph."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from cairn.bench.sim import square_room, simulate_run
from cairn.graph.config import LineLandmarks, SessionConfig
from cairn.graph.line_factors import (ALONG_WALL_SIGMA_M, FLOOR_SIGMA_ALPHA_RAD, FLOOR_SIGMA_RHO_M, landmark_line, landmark_pose,
                                line_error, pose_line_factor)
from cairn.graph.pipeline import SlamPipeline
from worlds import feed_run, position_errors

EPS = 1e-6
SIGMA = np.diag([0.03 ** 2, 0.02 ** 2])          # a segment's (ρ, α) covariance, before the floor


def _total_covariance():
    return SIGMA + np.diag([FLOOR_SIGMA_RHO_M ** 2, FLOOR_SIGMA_ALPHA_RAD ** 2])


def _values(pose: gtsam.Pose2, landmark: gtsam.Pose2) -> gtsam.Values:
    values = gtsam.Values()
    values.insert(X(0), pose)
    values.insert(L(0), landmark)
    return values


def _reference_cost(pose: gtsam.Pose2, base2laser, landmark: gtsam.Pose2, measured) -> float:
    """½ eᵀ Σ⁻¹ e of the measurement model, the landmark read as its (ρ, α)."""
    e = line_error((pose.x(), pose.y(), pose.theta()), base2laser, landmark_line(landmark), measured)
    return 0.5 * float(e @ np.linalg.solve(_total_covariance(), e))


def _random_sightings(rng, n, pose_sigmas=(0.03, 0.03, 0.01)):
    """(pose, base2laser, measured, landmark): a wall seen from a pose, its landmark anchored up to
    5 m along the wall from the foot point, the pose estimate ``pose_sigmas`` off the one that saw it."""
    for _ in range(n):
        truth = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        base2laser = rng.uniform([-0.5, -0.5, -1.0], [0.5, 0.5, 1.0])
        measured = np.array([rng.uniform(0.5, 8.0), rng.uniform(-math.pi, math.pi)])
        landmark = landmark_pose(truth, base2laser, measured).compose(gtsam.Pose2(rng.uniform(-5.0, 5.0), 0.0, 0.0))
        pose = gtsam.Pose2(*truth).retract(rng.normal(0.0, pose_sigmas))
        yield pose, base2laser, measured, landmark


def _factor(pose, base2laser, measured, landmark, huber_scale=None):
    return pose_line_factor(X(0), L(0), measured, SIGMA, base2laser, (pose.x(), pose.y(), pose.theta()), landmark,
                            huber_scale=huber_scale)


def test_the_factor_measures_the_line_error_near_its_estimate():
    """Pose a few cm and half a degree off, the landmark's line moved as much, its anchor a few cm along
    the wall: GTSAM's factor costs what the (ρ, α) measurement model does, to second order (ρ Δα² / 2
    and the like, a few per cent). Without the Logmap coupling term it is 40 % off at the median."""
    rng = np.random.default_rng(0)
    relative = []
    for pose, base2laser, measured, landmark in _random_sightings(rng, 100):
        factor = _factor(pose, base2laser, measured, landmark)
        for _ in range(5):
            p = pose.retract(rng.normal(0.0, [0.05, 0.05, 0.01]))
            lm = landmark.retract(rng.normal(0.0, [0.03, 0.03, 0.01]))
            reference = _reference_cost(p, base2laser, lm, measured)
            relative.append(abs(factor.error(_values(p, lm)) - reference) / max(reference, 0.02))
    assert np.median(relative) < 0.02 and max(relative) < 0.2


def test_the_factor_linearises_to_the_measurement_models_information():
    """Where the sighting agrees with the estimate, the factor's Gauss-Newton information is Jᵀ Σ⁻¹ J
    of line_error (landmark through its (ρ, α)), up to the along-wall coordinate's 1/ALONG_WALL_SIGMA_M²."""
    rng = np.random.default_rng(1)
    for pose, base2laser, measured, landmark in _random_sightings(rng, 30, pose_sigmas=(0.0, 0.0, 0.0)):
        factor = _factor(pose, base2laser, measured, landmark)
        a, _ = factor.linearize(_values(pose, landmark)).jacobian()
        jac = np.zeros((2, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = EPS
            plus = [pose.retract(d[:3]), landmark.retract(d[3:])]
            minus = [pose.retract(-d[:3]), landmark.retract(-d[3:])]
            e = [line_error((p.x(), p.y(), p.theta()), base2laser, landmark_line(lm), measured) for p, lm in (plus, minus)]
            jac[:, j] = (e[0] - e[1]) / (2 * EPS)
        expected = jac.T @ np.linalg.solve(_total_covariance(), jac)
        expected[3, 3] += ALONG_WALL_SIGMA_M ** -2
        np.testing.assert_allclose(a.T @ a, expected, rtol=1e-4, atol=1e-4)


def test_a_flipped_measurement_is_the_same_line():
    """(ρ, α) and (-ρ, α + π) are one line: the same factor."""
    rng = np.random.default_rng(2)
    for pose, base2laser, measured, landmark in _random_sightings(rng, 20):
        flipped = np.array([-measured[0], measured[1] + math.pi])
        values = _values(pose.retract(rng.normal(0.0, [0.1, 0.1, 0.02])), landmark)
        assert (_factor(pose, base2laser, flipped, landmark).error(values)
                == pytest.approx(_factor(pose, base2laser, measured, landmark).error(values), rel=1e-9, abs=1e-12))


def test_a_landmark_starts_on_the_wall_it_was_seen_on():
    rng = np.random.default_rng(3)
    for pose, base2laser, measured, _ in _random_sightings(rng, 20):
        xyt = (pose.x(), pose.y(), pose.theta())
        np.testing.assert_allclose(line_error(xyt, base2laser, landmark_line(landmark_pose(xyt, base2laser, measured)),
                                              measured), 0.0, atol=1e-9)


def test_landmark_line_jacobian_matches_numerical():
    """d(ρ, α)/dδ of a landmark, as the camera-spot factors use it, either side of the origin."""
    for landmark in (gtsam.Pose2(2.0, 3.0, 0.4), gtsam.Pose2(-1.0, 0.5, 2.9), gtsam.Pose2(0.3, -4.0, -2.0)):
        _, d = landmark_line(landmark, jacobian=True)
        num = np.zeros((2, 3))
        for j in range(3):
            step = np.zeros(3)
            step[j] = EPS
            diff = landmark_line(landmark.retract(step)) - landmark_line(landmark.retract(-step))
            diff[1] = math.remainder(diff[1], 2 * math.pi)
            num[:, j] = diff / (2 * EPS)
        np.testing.assert_allclose(d, num, atol=1e-6)


def test_the_factor_floors_are_the_session_defaults():
    lines = LineLandmarks()
    assert (lines.floor_sigma_rho_m, lines.floor_sigma_alpha_rad) == (FLOOR_SIGMA_RHO_M, FLOOR_SIGMA_ALPHA_RAD)


def test_the_huber_kernel_caps_a_wrong_sighting():
    """Far from the wall, the robust factor costs linearly in the error (Huber: k (r - k/2), r the whitened
    error), the Gaussian one quadratically (r² / 2)."""
    pose, base2laser, measured, landmark = next(_random_sightings(np.random.default_rng(4), 1))
    far = landmark.retract(np.array([0.0, 1.0, 0.0]))      # the wall a metre off
    robust = _factor(pose, base2laser, measured, landmark, huber_scale=1.345).error(_values(pose, far))
    gaussian = _factor(pose, base2laser, measured, landmark).error(_values(pose, far))
    r = math.sqrt(2.0 * gaussian)
    assert r > 10.0 and robust == pytest.approx(1.345 * (r - 1.345 / 2), rel=1e-6)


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
    # Both are millimetres here (about 5 mm): a tenth of that, or a millimetre and a half, is no worse
    assert rmse(pipelines[True]) <= max(1.1 * rmse(pipelines[False]), rmse(pipelines[False]) + 0.0015)
