"""SE(2) helpers: group identities, angle wrapping, compose Jacobians."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.frontends.pose2d import between, compose, compose_jacobians, invert, transform_points, wrap_angle

RNG_POSES = np.random.default_rng(0)
POSES = np.column_stack([RNG_POSES.uniform(-5, 5, (20, 2)), RNG_POSES.uniform(-np.pi, np.pi, 20)])
IDENTITY = np.zeros(3)


def assert_poses_close(a, b, atol=1e-9):
    """Positions equal, headings equal modulo 2π."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(wrap_angle(a[..., 2] - b[..., 2]), 0.0, atol=atol)


def test_wrap_angle_lands_in_half_open_interval():
    angles = np.array([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 7.0, -7.0, 1e-12])
    wrapped = wrap_angle(angles)
    assert np.all((wrapped >= -np.pi) & (wrapped < np.pi))
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-12)
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(0.5) == pytest.approx(0.5)


def test_known_composition():
    # Facing +y, one metre forward and a quarter turn left: at (1, 1) facing -x
    assert_poses_close(compose([1.0, 0.0, np.pi / 2], [1.0, 0.0, np.pi / 2]), [1.0, 1.0, np.pi])
    assert_poses_close(invert([1.0, 0.0, np.pi / 2]), [0.0, 1.0, -np.pi / 2])


def test_identity_and_inverse():
    for p in POSES:
        assert_poses_close(compose(p, IDENTITY), p)
        assert_poses_close(compose(IDENTITY, p), p)
        assert_poses_close(compose(p, invert(p)), IDENTITY)
        assert_poses_close(compose(invert(p), p), IDENTITY)
        assert_poses_close(invert(invert(p)), p)


def test_associativity_and_between():
    a, b, c = POSES[:3]
    assert_poses_close(compose(compose(a, b), c), compose(a, compose(b, c)))
    for w2a, w2b in zip(POSES[:-1], POSES[1:]):
        a2b = between(w2a, w2b)
        assert_poses_close(compose(w2a, a2b), w2b)
        assert_poses_close(between(w2b, w2a), invert(a2b))
    assert_poses_close(between(POSES[0], POSES[0]), IDENTITY)


def test_batched_equals_one_by_one():
    batched = compose(POSES[:-1], POSES[1:])
    for k, (a, b) in enumerate(zip(POSES[:-1], POSES[1:])):
        np.testing.assert_allclose(batched[k], compose(a, b))
    inv = invert(POSES)
    for k, p in enumerate(POSES):
        np.testing.assert_allclose(inv[k], invert(p))


def test_transform_points_matches_compose():
    a2b = POSES[0]
    pts_b = POSES[1:, :2]
    as_poses = compose(np.broadcast_to(a2b, (pts_b.shape[0], 3)), np.column_stack([pts_b, np.zeros(len(pts_b))]))
    np.testing.assert_allclose(transform_points(a2b, pts_b), as_poses[:, :2], atol=1e-12)


def numerical_jacobians(a2b, b2c, eps=1e-6):
    """Central differences of compose in (x, y, theta), heading difference wrapped."""
    j1, j2 = np.zeros((3, 3)), np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        for jac, plus, minus in ((j1, compose(a2b + d, b2c), compose(a2b - d, b2c)),
                                 (j2, compose(a2b, b2c + d), compose(a2b, b2c - d))):
            diff = plus - minus
            diff[2] = wrap_angle(diff[2])
            jac[:, k] = diff / (2 * eps)
    return j1, j2


@pytest.mark.parametrize("k", range(6))
def test_compose_jacobians_match_numerical_differentiation(k):
    a2b, b2c = POSES[2 * k], POSES[2 * k + 1]
    j1, j2 = compose_jacobians(a2b, b2c)
    n1, n2 = numerical_jacobians(a2b, b2c)
    np.testing.assert_allclose(j1, n1, atol=1e-6)
    np.testing.assert_allclose(j2, n2, atol=1e-6)


def test_compose_jacobians_across_the_heading_wrap():
    # Headings whose sum crosses ±π: the Jacobian must not see the 2π jump
    a2b, b2c = np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.3, 0.4])
    j1, j2 = compose_jacobians(a2b, b2c)
    n1, n2 = numerical_jacobians(a2b, b2c)
    np.testing.assert_allclose(j1, n1, atol=1e-6)
    np.testing.assert_allclose(j2, n2, atol=1e-6)
