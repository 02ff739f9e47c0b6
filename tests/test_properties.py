"""Property tests: random scans, odometry and poses never crash a frontend with anything but a CairnError.

Inputs span what can reach a frontend: the wire refuses NaN and infinity and
negative ranges, but a LaserScan from Python may hold them ("no return"), so
scans here do too. Each property either gets an answer, checked for shape and
finiteness where the frontend promises it, or a documented ``CairnError``
subclass; anything else (IndexError, LinAlgError, ...) fails the test.
Deterministic: ``derandomize=True``, no example database.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cairn.frontends.errors import CairnError
from cairn.frontends.fusion import CiCriterion, covariance_intersection
from cairn.frontends.icp import IcpMetric, IcpParams, build_reference, match, recover_from_local_minimum
from cairn.frontends.lines import extract_segments, fit_line, segment_from_points
from cairn.frontends.odometry import AlphaNoise, OdometryBuffer, increment_with_covariance
from cairn.frontends.scan import LaserScan, scan_normals, voxel_downsample

PROPERTY = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
angle = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
stamp = st.floats(0.0, 1e6, allow_nan=False, allow_infinity=False)
pose = st.tuples(st.floats(-100, 100), st.floats(-100, 100), angle).map(np.array)


@st.composite
def scans(draw, min_beams: int = 2, max_beams: int = 400):
    """A LaserScan with any beam count, field of view and ranges (including inf, NaN, negative)."""
    n = draw(st.integers(min_beams, max_beams))
    ranges = draw(arrays(float, n, elements=st.one_of(
        st.floats(0.0, 100.0), st.floats(-1.0, 0.0), st.sampled_from([np.inf, np.nan, 0.0]))))
    increment = draw(st.floats(-0.1, 0.1, allow_nan=False).filter(lambda v: abs(v) > 1e-6))
    range_min = draw(st.floats(0.0, 1.0))
    range_max = draw(st.floats(range_min + 0.01, 120.0))
    return LaserScan(stamp=draw(stamp), angle_min=draw(angle), angle_increment=increment,
                     range_min=range_min, range_max=range_max, ranges=ranges)


@st.composite
def wall_scans(draw):
    """A scan of a random polygonal room seen from inside it (structured enough for ICP and lines)."""
    n = draw(st.integers(30, 360))
    angles = np.linspace(-np.pi, np.pi, n, endpoint=False)
    half_w, half_h = draw(st.floats(1.0, 20.0)), draw(st.floats(1.0, 20.0))
    ox, oy = draw(st.floats(-0.9, 0.9)) * half_w, draw(st.floats(-0.9, 0.9)) * half_h
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (half_w - ox) / c, np.where(c < 0, (-half_w - ox) / c, np.inf))
        ty = np.where(s > 0, (half_h - oy) / s, np.where(s < 0, (-half_h - oy) / s, np.inf))
    noise = draw(arrays(float, n, elements=st.floats(-0.05, 0.05)))
    ranges = np.minimum(tx, ty) + noise
    return LaserScan(stamp=0.0, angle_min=-np.pi, angle_increment=2 * np.pi / n,
                     range_min=0.05, range_max=80.0, ranges=ranges)


def information_matrices():
    """Symmetric positive-definite (3, 3) matrices, eigenvalues 1e-6 .. 1e6."""
    return st.tuples(arrays(float, (3, 3), elements=st.floats(-1, 1)),
                     arrays(float, 3, elements=st.floats(-6, 6))).map(_spd)


def _spd(args) -> np.ndarray:
    m, log_eigs = args
    q, _ = np.linalg.qr(m + 3 * np.eye(3))
    return q @ np.diag(10.0 ** log_eigs) @ q.T


# -- scans --------------------------------------------------------------------
@PROPERTY
@given(scan=scans())
def test_scan_points_are_the_returned_beams(scan):
    points = scan.points()
    assert points.shape == (int(scan.valid.sum()), 2) and np.all(np.isfinite(points))
    assert scan.field_of_view >= 0


@PROPERTY
@given(ranges=arrays(float, st.integers(0, 3), elements=st.floats(0, 10)))
def test_too_few_beams_is_a_frontend_error(ranges):
    assume(ranges.size < 2)
    try:
        LaserScan(0.0, 0.0, 0.01, 0.1, 30.0, ranges)
    except CairnError:
        return
    raise AssertionError("a scan of fewer than 2 beams was accepted")


@PROPERTY
@given(scan=scans(), voxel_m=st.one_of(st.just(0.0), st.floats(1e-3, 2.0)))
def test_voxel_downsample_and_normals(scan, voxel_m):
    points = scan.points()
    thinned = voxel_downsample(points, voxel_m)
    assert thinned.shape[1] == 2 and len(thinned) <= len(points)
    normals, planar = scan_normals(points, scan.angle_increment)
    assert normals.shape == points.shape and planar.shape == (len(points),)
    assert np.all(np.isfinite(normals))


def test_voxel_downsample_with_a_denormal_voxel():
    """Voxels finer than floating point can resolve: every point is its own voxel, quietly."""
    points = np.array([[1.0, 0.0], [2.0, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(voxel_downsample(points, 1e-320), points)


# -- odometry -----------------------------------------------------------------
@PROPERTY
@given(steps=st.lists(st.tuples(st.floats(1e-3, 10.0), pose), min_size=1, max_size=30),
       queries=st.lists(stamp, min_size=1, max_size=10), with_covariance=st.booleans())
def test_odometry_interpolation_and_increments(steps, queries, with_covariance):
    buffer, t = OdometryBuffer(), 0.0
    for dt, p in steps:
        t += dt
        buffer.add(t, p, np.eye(3) * 0.01 * t if with_covariance else None)
    noise = AlphaNoise()
    previous = None
    for q in sorted(queries):
        p, unc = buffer.interpolate(q)
        assert p.shape == (3,) and np.all(np.isfinite(p))
        if previous is not None:
            delta, cov = increment_with_covariance(previous[0], previous[1], p, unc, noise)
            assert delta.shape == (3,) and np.all(np.isfinite(cov))
            assert np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > -1e-9)
        previous = (p, unc)


@PROPERTY
@given(first=stamp, second=stamp)
def test_odometry_out_of_order_is_a_frontend_error(first, second):
    buffer = OdometryBuffer()
    buffer.add(first, np.zeros(3))
    try:
        buffer.add(second, np.ones(3))
    except CairnError:
        assert second <= first
        return
    assert second > first


# -- ICP ----------------------------------------------------------------------
@settings(PROPERTY, max_examples=60)
@given(reference=wall_scans(), source=st.one_of(wall_scans(), scans(max_beams=200)), guess=pose,
       metric=st.sampled_from(list(IcpMetric)))
def test_icp_matches_or_reports_a_degenerate_match(reference, source, guess, metric):
    guess = np.array([guess[0] / 50, guess[1] / 50, guess[2] / 10])   # near, as odometry would give
    params = IcpParams(metric=metric)
    try:
        cloud = build_reference(reference.points())
        result = match(source.points(), cloud, guess, params)
        result = recover_from_local_minimum(source.points(), cloud, result, params, 1e-4, 0.1, 0.05)
    except CairnError:
        return
    assert result.pose.shape == (3,) and np.all(np.isfinite(result.pose))
    assert result.covariance.shape == (3, 3) and 0 <= result.inlier_ratio <= 1


@PROPERTY
@given(points=arrays(float, st.tuples(st.integers(0, 40), st.just(2)), elements=finite), guess=pose)
def test_icp_on_arbitrary_points(points, guess):
    try:
        match(points, build_reference(points), guess)
    except CairnError:
        pass


# -- lines --------------------------------------------------------------------
@PROPERTY
@given(scan=st.one_of(wall_scans(), scans()))
def test_line_extraction(scan):
    mask = scan.valid
    segments = extract_segments(scan.points(), scan.ranges[mask], scan.angle_increment)
    for seg in segments:
        assert np.isfinite(seg.rho) and np.isfinite(seg.alpha) and seg.length_m >= 0
        assert np.all(np.isfinite(seg.covariance))


@PROPERTY
@given(points=arrays(float, st.tuples(st.integers(2, 30), st.just(2)), elements=finite))
def test_line_fit_of_arbitrary_points(points):
    try:
        rho, alpha = fit_line(points)
        segment_from_points(points)
    except CairnError:
        return
    assert np.isfinite(rho) and np.isfinite(alpha)


@PROPERTY
@given(points=arrays(float, st.tuples(st.integers(0, 12), st.integers(1, 3)), elements=finite),
       ranges=arrays(float, st.integers(0, 12), elements=st.floats(0, 50)))
def test_line_extraction_refuses_bad_shapes_with_a_frontend_error(points, ranges):
    try:
        extract_segments(points, ranges, 0.01)
    except CairnError:
        pass


# -- fusion -------------------------------------------------------------------
@PROPERTY
@given(a=pose, b=pose, info_a=information_matrices(), info_b=information_matrices(),
       criterion=st.sampled_from(list(CiCriterion)))
def test_covariance_intersection(a, b, info_a, info_b, criterion):
    try:
        fused = covariance_intersection(a, info_a, b, info_b, criterion)
    except CairnError:
        return
    assert 0.0 <= fused.omega <= 1.0 and np.all(np.isfinite(fused.mean))
    assert np.all(np.linalg.eigvalsh(fused.covariance) > 0)
