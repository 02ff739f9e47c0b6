"""Covariance Intersection of an odometry and a scan-matching increment (seed 000 eqs. 1-8)."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.frontends.fusion import CiCriterion, covariance_intersection
from cairn.frontends.pose2d import wrap_angle


def random_information(rng: np.random.Generator) -> np.ndarray:
    """A random positive-definite (3, 3) information matrix, 1e1 to 1e4 along random axes."""
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return (q * 10.0 ** rng.uniform(1.0, 4.0, 3)) @ q.T


def ci_trace(info_a, info_b, w) -> float:
    return float(np.trace(np.linalg.inv(w * info_a + (1.0 - w) * info_b)))


def random_pairs(n: int):
    rng = np.random.default_rng(0)
    for _ in range(n):
        a = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-0.5, 0.5)])
        b = a + rng.normal(0.0, 0.05, 3)
        yield a, random_information(rng), b, random_information(rng)


@pytest.mark.parametrize("criterion", list(CiCriterion))
def test_fused_estimate_has_the_ci_form(criterion):
    for a, ia, b, ib in random_pairs(20):
        fused = covariance_intersection(a, ia, b, ib, criterion)
        w = fused.omega
        assert 0.0 <= w <= 1.0
        # seed 000: Pzz^-1 = w Paa^-1 + (1 - w) Pbb^-1, z = Pzz (w Paa^-1 a + (1 - w) Pbb^-1 b)
        np.testing.assert_allclose(fused.information, w * ia + (1 - w) * ib, rtol=1e-12)
        np.testing.assert_allclose(fused.covariance, np.linalg.inv(fused.information), rtol=1e-9, atol=1e-15)
        expected = np.linalg.solve(fused.information, w * ia @ a + (1 - w) * ib @ b)
        np.testing.assert_allclose(fused.mean, expected, atol=1e-9)


def test_weight_minimises_the_trace():
    grid = np.linspace(0.0, 1.0, 501)
    for a, ia, b, ib in random_pairs(10):
        fused = covariance_intersection(a, ia, b, ib, CiCriterion.trace)
        best = min(ci_trace(ia, ib, w) for w in grid)
        assert np.trace(fused.covariance) <= best * (1 + 1e-3)


def test_weight_minimises_the_determinant():
    grid = np.linspace(0.0, 1.0, 501)
    for a, ia, b, ib in random_pairs(10):
        fused = covariance_intersection(a, ia, b, ib, CiCriterion.determinant)
        best = min(np.linalg.det(np.linalg.inv(w * ia + (1 - w) * ib)) for w in grid)
        assert np.linalg.det(fused.covariance) <= best * (1 + 1e-3)


def test_complementary_estimates_fuse_tighter_than_either():
    # a pins x (a corridor across), b pins y (a wall ahead); both know the heading
    a, b = np.array([1.0, 0.2, 0.1]), np.array([1.02, 0.18, 0.11])
    ia = np.diag([1.0 / 0.01 ** 2, 1.0 / 0.5 ** 2, 1.0 / 0.01 ** 2])
    ib = np.diag([1.0 / 0.5 ** 2, 1.0 / 0.01 ** 2, 1.0 / 0.01 ** 2])
    fused = covariance_intersection(a, ia, b, ib)
    trace = np.trace(fused.covariance)
    assert trace < min(np.trace(np.linalg.inv(ia)), np.trace(np.linalg.inv(ib)))
    assert 0.2 < fused.omega < 0.8
    # each axis follows the estimate that knows it
    assert abs(fused.mean[0] - a[0]) < 0.002 and abs(fused.mean[1] - b[1]) < 0.002


def test_one_estimate_dominating_wins():
    a, b = np.array([1.0, 0.0, 0.0]), np.array([1.1, 0.1, 0.05])
    ia = np.eye(3) * 1e6
    ib = np.eye(3) * 1.0
    fused = covariance_intersection(a, ia, b, ib)
    assert fused.omega == pytest.approx(1.0)
    np.testing.assert_allclose(fused.mean, a, atol=1e-9)
    np.testing.assert_allclose(fused.covariance, np.linalg.inv(ia), rtol=1e-6)


def test_identical_inputs_return_that_estimate():
    rng = np.random.default_rng(0)
    a, ia = np.array([0.4, -0.2, 0.3]), random_information(rng)
    fused = covariance_intersection(a, ia, a.copy(), ia.copy())
    np.testing.assert_allclose(fused.mean, a, atol=1e-12)
    np.testing.assert_allclose(fused.covariance, np.linalg.inv(ia), rtol=1e-9)


def test_singular_scan_information_fuses_cleanly():
    # odometry: full rank; scan match in a corridor along x: no information along x
    odom = np.array([1.0, 0.05, 0.02])
    icp = np.array([0.7, 0.0, 0.0])          # slid along the corridor, well placed across it
    info_odom = np.diag([1 / 0.05 ** 2, 1 / 0.05 ** 2, 1 / 0.02 ** 2])
    info_icp = np.diag([0.0, 1 / 0.005 ** 2, 1 / 0.002 ** 2])
    fused = covariance_intersection(odom, info_odom, icp, info_icp)
    assert np.all(np.isfinite(fused.mean)) and np.all(np.isfinite(fused.covariance))
    assert 0.0 < fused.omega < 1.0                      # both contribute
    assert np.all(np.linalg.eigvalsh(fused.covariance) > 0)
    assert fused.mean[0] == pytest.approx(odom[0], abs=1e-9)     # along the corridor: odometry
    assert abs(fused.mean[1] - icp[1]) < abs(odom[1] - icp[1])    # across it: pulled to the match
    assert fused.covariance[1, 1] < np.linalg.inv(info_odom)[1, 1]
    # the other way round (a singular, b full) is just as clean
    swapped = covariance_intersection(icp, info_icp, odom, info_odom)
    np.testing.assert_allclose(swapped.mean, fused.mean, atol=1e-6)


@pytest.mark.parametrize("theta_a, theta_b", [(np.pi - 0.02, -np.pi + 0.02), (-np.pi + 0.01, np.pi - 0.03)])
def test_heading_fusion_across_pi(theta_a, theta_b):
    # complementary in x / y, so both weigh in (0 < w < 1) and the headings blend
    ia = np.diag([1e4, 1e2, 1e3])
    ib = np.diag([1e2, 1e4, 1e3])
    fused = covariance_intersection([0.0, 0.0, theta_a], ia, [0.0, 0.0, theta_b], ib)
    assert 0.1 < fused.omega < 0.9
    # on the short arc through ±π between the two, in proportion to the weight
    arc = wrap_angle(theta_a - theta_b)
    assert abs(arc) < 0.05
    expected = wrap_angle(theta_b + fused.omega * arc)
    assert abs(wrap_angle(fused.mean[2] - expected)) < 1e-9
    assert abs(wrap_angle(fused.mean[2] - np.pi)) < 0.05
    assert -np.pi <= fused.mean[2] < np.pi
