"""Camera-spot geometry: projection and triangulation round-trip, Jacobians, covariance, bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cairn.frontends.errors import CairnError
from cairn.frontends.spots import (PinholeCamera, SpotError, SpotLaser, SpotMeasurement, SpotRig, UnknownLaser,
                             beam_range, measure, nearest_wall, triangulate, wall_lines, wall_point)

ROOM = np.array([[-2.5, -2.5, 2.5, -2.5], [2.5, -2.5, 2.5, 2.5], [2.5, 2.5, -2.5, 2.5], [-2.5, 2.5, -2.5, -2.5]])
EPS = 1e-6


def _rig(phi_deg: float = 30.0, beta_deg: float = 45.0, baseline_m: float = 0.1) -> SpotRig:
    """One laser (seed Table 1 mounting) and a camera beside it, looking along the beam."""
    phi, beta = math.radians(phi_deg), math.radians(beta_deg)
    laser = SpotLaser((0.1 * math.cos(phi), 0.1 * math.sin(phi)), 0.15, phi, beta, "cam")
    side = baseline_m * np.array([-math.sin(phi), math.cos(phi), 0.0])
    camera = PinholeCamera.from_focal_length(5e-3, 10e-6, 640, 480, position_m=tuple(laser.origin_base + side),
                                             yaw_rad=phi, pitch_rad=beta)
    return SpotRig({"cam": camera}, {"spot": laser})


def _wall_hit(pose, rig, laser_id="spot"):
    """(wall line, range) of the first wall the beam meets."""
    hits = []
    for line in wall_lines(ROOM):
        try:
            hits.append((beam_range(pose, rig.laser(laser_id), line), line))
        except SpotError:
            continue
    l, line = min(hits, key=lambda h: h[0])
    return line, l


def test_wall_point_lies_on_the_wall_and_projects_back():
    rig = _rig()
    pose = np.array([0.2, 0.3, math.radians(45.0)])
    line, l = _wall_hit(pose, rig)
    p_map = wall_point(pose, rig.laser("spot"), l)
    assert p_map[:2] @ [math.cos(line[1]), math.sin(line[1])] == pytest.approx(line[0], abs=1e-12)
    assert p_map[2] == pytest.approx(0.15 - l * math.sin(math.radians(45.0)))   # Z_L - l sin β, eq. (2.14)
    z = measure(pose, rig, "spot", line)
    assert rig.cameras["cam"].contains(z[0], z[1]) and z[2] == pytest.approx(l)
    spot = triangulate(rig, "spot", z[0], z[1], sigma_px=1.0)        # camera ray and beam only
    assert spot.range_m == pytest.approx(l, rel=1e-9)
    # Back to the map through the pose: the same wall point
    c, s = math.cos(pose[2]), math.sin(pose[2])
    np.testing.assert_allclose(pose[:2] + [[c, -s], [s, c]] @ spot.point_xy, p_map[:2], atol=1e-9)


def test_measurement_jacobian_matches_numerical():
    rng = np.random.default_rng(0)
    rig = _rig()
    for _ in range(50):
        pose = np.array([*rng.uniform(-1.5, 1.5, 2), rng.uniform(-math.pi, math.pi)])
        line, _ = _wall_hit(pose, rig)
        _, h = measure(pose, rig, "spot", line, jacobian=True)
        num = np.zeros((3, 3))
        for j in range(3):
            d = np.zeros(3)
            d[j] = EPS
            num[:, j] = (measure(pose + d, rig, "spot", line) - measure(pose - d, rig, "spot", line)) / (2 * EPS)
        np.testing.assert_allclose(h, num, rtol=1e-5, atol=1e-5)


def test_projection_jacobian_matches_numerical():
    camera = _rig().cameras["cam"]
    p = np.array([0.3, -0.2, 2.0])
    _, j = camera.project(p, jacobian=True)
    num = np.column_stack([(camera.project(p + d) - camera.project(p - d)) / (2 * EPS) for d in np.eye(3) * EPS])
    np.testing.assert_allclose(j, num, rtol=1e-6)


@pytest.mark.parametrize("with_range", [False, True])
def test_covariance_matches_the_monte_carlo_spread(with_range):
    rng = np.random.default_rng(0)
    rig = _rig(baseline_m=0.3)
    pose = np.array([0.2, 0.3, math.radians(45.0)])
    line, l = _wall_hit(pose, rig)
    z = measure(pose, rig, "spot", line)
    sigma_px, sigma_range_m = 2.0, 0.05
    range_noise = {"sigma_range_m": sigma_range_m} if with_range else {}
    predicted = triangulate(rig, "spot", z[0], z[1], sigma_px, range_m=l if with_range else None, **range_noise)
    points = []
    for _ in range(2000):
        u, v = z[:2] + rng.normal(0.0, sigma_px, 2)
        r = l + rng.normal(0.0, sigma_range_m) if with_range else None
        points.append(triangulate(rig, "spot", u, v, sigma_px, range_m=r, **range_noise).point_base)
    spread = np.cov(np.array(points).T)
    d = rig.laser("spot").direction_base
    ratio = math.sqrt(d @ spread @ d / (d @ predicted.covariance @ d))
    assert 1 / 1.5 < ratio < 1.5
    np.testing.assert_allclose(predicted.covariance_xy, predicted.covariance[:2, :2])
    # The fused range is tighter than either source alone
    if with_range:
        assert predicted.sigma_range_m < sigma_range_m


def test_spots_are_checked_against_the_rig():
    rig = _rig()
    SpotMeasurement("spot", 320.0, 240.0, 2.0).check(rig)
    for spot, name in [(SpotMeasurement("spot", 640.0, 240.0, 2.0), "u_px"),
                       (SpotMeasurement("spot", 320.0, -1.0, 2.0), "v_px"),
                       (SpotMeasurement("spot", 320.0, 240.0, -0.5), "range_m"),
                       (SpotMeasurement("spot", 320.0, 240.0, float("nan")), "range_m")]:
        with pytest.raises(SpotError, match=name) as err:
            spot.check(rig)
        assert err.value.field == name and isinstance(err.value, CairnError)
    with pytest.raises(UnknownLaser, match="laser_id") as err:
        SpotMeasurement("nope", 320.0, 240.0, 2.0).check(rig)
    assert err.value.field == "laser_id"


@pytest.mark.parametrize("kwargs, name", [
    ({"fx_px": 0.0}, "fx_px"), ({"fy_px": -5.0}, "fy_px"), ({"cx_px": 700.0}, "cx_px"),
    ({"cy_px": float("nan")}, "cy_px"), ({"width_px": 0}, "width_px"), ({"height_px": 2.5}, "height_px"),
    ({"position_m": (0.0, 0.0)}, "position_m"), ({"pitch_rad": 2.0}, "pitch_rad")])
def test_bad_camera_intrinsics_name_the_field(kwargs, name):
    good = dict(fx_px=500.0, fy_px=500.0, cx_px=320.0, cy_px=240.0, width_px=640, height_px=480)
    with pytest.raises(SpotError, match=name) as err:
        PinholeCamera(**{**good, **kwargs})
    assert err.value.field == name
    with pytest.raises(SpotError, match="pixel_pitch_m"):
        PinholeCamera.from_focal_length(5e-3, 0.0, 640, 480)


def test_bad_laser_mounting_and_rig_name_the_field():
    with pytest.raises(SpotError, match="beta_rad"):
        SpotLaser((0.0, 0.0), 0.15, 0.0, math.pi / 2, "cam")
    with pytest.raises(SpotError, match="position_m"):
        SpotLaser((0.0, 0.0, 0.0), 0.15, 0.0, 0.5, "cam")
    with pytest.raises(SpotError, match="lasers.a.camera_id"):
        SpotRig({}, {"a": SpotLaser((0.0, 0.0), 0.15, 0.0, 0.5, "cam")})
    with pytest.raises(SpotError, match="wall"):   # beam pointing away from the wall
        beam_range((0.0, 0.0, math.pi), _rig(phi_deg=0.0).laser("spot"), (2.5, 0.0))


def test_nearest_wall_gates_and_refuses_corners():
    assert nearest_wall((2.4, 0.0), ROOM, gate_m=0.2) == 1
    assert nearest_wall((0.0, 0.0), ROOM, gate_m=0.2) == -1
    assert nearest_wall((2.4, 2.4), ROOM, gate_m=0.2) == -1      # two walls within the gate
