"""Odometry: interpolation at scan stamps, alpha noise, compounding, reported covariances."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.frontends.errors import FrontendError
from cairn.frontends.odometry import (AlphaNoise, OdometryBuffer, compound, increment_with_covariance,
                                start_to_end_frame)
from cairn.frontends.pose2d import between, compose, wrap_angle


def buffer_of(stamps, poses, covs=None) -> OdometryBuffer:
    buf = OdometryBuffer()
    for k, (t, p) in enumerate(zip(stamps, poses)):
        buf.add(t, p, None if covs is None else covs[k])
    return buf


def test_interpolation_at_and_between_stamps():
    buf = buffer_of([1.0, 2.0, 4.0], [[0.0, 0.0, 0.0], [1.0, 0.5, 0.2], [3.0, 0.5, 0.6]])
    pose, cov = buf.interpolate(2.0)
    np.testing.assert_allclose(pose, [1.0, 0.5, 0.2])
    assert cov is None
    np.testing.assert_allclose(buf.interpolate(1.5)[0], [0.5, 0.25, 0.1])
    np.testing.assert_allclose(buf.interpolate(3.0)[0], [2.0, 0.5, 0.4])
    np.testing.assert_allclose(buf.interpolate(3.5)[0], [2.5, 0.5, 0.5])


def test_interpolation_holds_outside_the_span():
    buf = buffer_of([1.0, 2.0], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(buf.interpolate(0.0)[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(buf.interpolate(9.0)[0], [1.0, 0.0, 0.0])
    assert buf.covers(2.0) and not buf.covers(2.1)


@pytest.mark.parametrize("t0, t1", [(np.pi - 0.1, -np.pi + 0.1), (-np.pi + 0.1, np.pi - 0.1)])
def test_interpolation_takes_the_short_way_across_pi(t0, t1):
    buf = buffer_of([0.0, 1.0], [[0.0, 0.0, t0], [0.0, 0.0, t1]])
    mid = buf.interpolate(0.5)[0][2]
    # the short way passes through ±π, never through 0
    assert abs(wrap_angle(mid - np.pi)) == pytest.approx(0.0, abs=1e-9)
    quarter = buf.interpolate(0.25)[0][2]
    assert wrap_angle(quarter - t0) == pytest.approx(0.25 * wrap_angle(t1 - t0), abs=1e-9)
    assert -np.pi <= quarter < np.pi


def test_interpolated_covariance_and_stamp_order():
    covs = [np.diag([0.01, 0.01, 0.001]), np.diag([0.03, 0.05, 0.003])]
    buf = buffer_of([0.0, 1.0], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], covs)
    np.testing.assert_allclose(buf.interpolate(0.5)[1].covariance, np.diag([0.02, 0.03, 0.002]))
    with pytest.raises(FrontendError):
        buf.add(1.0, [2.0, 0.0, 0.0])
    with pytest.raises(FrontendError):
        OdometryBuffer().interpolate(0.0)


def test_alpha_covariance_grows_with_motion():
    noise = AlphaNoise()
    still = noise.covariance([0.0, 0.0, 0.0])
    assert np.all(np.diag(still) > 0)                      # floors keep it positive definite
    short, long = noise.covariance([0.1, 0.0, 0.0]), noise.covariance([1.0, 0.0, 0.0])
    assert np.all(np.diag(long) > np.diag(short)) and np.all(np.diag(short) > np.diag(still))
    turn_small, turn_big = noise.covariance([0.0, 0.0, 0.1]), noise.covariance([0.0, 0.0, 1.0])
    assert np.all(np.diag(turn_big) > np.diag(turn_small))
    # direction of travel and of turning do not matter
    np.testing.assert_allclose(noise.covariance([-1.0, 0.0, -0.5]), noise.covariance([0.0, 1.0, 0.5]))


def test_compound_covariance_matches_monte_carlo():
    rng = np.random.default_rng(0)
    a2b, b2c = np.array([1.0, 0.2, 0.6]), np.array([0.8, -0.3, -0.4])
    cov_ab = np.diag([0.02, 0.01, 0.02]) ** 2
    cov_bc = np.diag([0.015, 0.02, 0.01]) ** 2
    a2c, cov_ac = compound(a2b, cov_ab, b2c, cov_bc)
    np.testing.assert_allclose(a2c, compose(a2b, b2c))
    n = 20000
    samples = compose(a2b + rng.multivariate_normal(np.zeros(3), cov_ab, n),
                      b2c + rng.multivariate_normal(np.zeros(3), cov_bc, n))
    dev = samples - a2c
    dev[:, 2] = wrap_angle(dev[:, 2])
    empirical = dev.T @ dev / n
    # first-order propagation against sampling: agree to a few percent of the scale
    scale = np.sqrt(np.outer(np.diag(cov_ac), np.diag(cov_ac)))
    np.testing.assert_array_less(np.abs(empirical - cov_ac), 0.08 * scale)


def test_increment_uses_reported_covariance_growth():
    noise = AlphaNoise()
    odom_a, odom_b = np.array([1.0, 2.0, np.pi / 2]), np.array([1.0, 3.0, np.pi / 2])
    cov_a = np.diag([0.01, 0.02, 0.001])
    # odom-frame growth mostly along odom y, which is the start frame's x (heading +π/2)
    cov_b = cov_a + np.diag([0.001, 0.004, 0.0005])
    delta, cov = increment_with_covariance(odom_a, cov_a, odom_b, cov_b, noise)
    np.testing.assert_allclose(delta, between(odom_a, odom_b))
    np.testing.assert_allclose(delta, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(cov, np.diag([0.004, 0.001, 0.0005]), atol=1e-12)


def test_increment_falls_back_to_alpha_model():
    noise = AlphaNoise()
    odom_a, odom_b = np.array([0.0, 0.0, 0.0]), np.array([0.5, 0.1, 0.2])
    expected = noise.covariance(between(odom_a, odom_b))
    shrunk = np.diag([0.01, 0.01, 0.001])
    for cov_a, cov_b in ((None, None), (np.eye(3) * 0.01, None),
                         (shrunk, shrunk),                                   # no growth: singular
                         (shrunk, shrunk - np.diag([0.001, 0.0, 0.0]))):      # shrinking: not PD
        _, cov = increment_with_covariance(odom_a, cov_a, odom_b, cov_b, noise)
        np.testing.assert_allclose(cov, expected)


def test_start_to_end_frame_rotates_by_the_increment_heading():
    cov_start = np.diag([0.04, 0.01, 0.002])
    cov_end = start_to_end_frame([1.0, 0.0, np.pi / 2], cov_start)
    # after a quarter turn, the start frame's x is the end frame's -y
    np.testing.assert_allclose(cov_end, np.diag([0.01, 0.04, 0.002]), atol=1e-12)
    np.testing.assert_allclose(start_to_end_frame([1.0, 0.0, 0.0], cov_start), cov_start)
