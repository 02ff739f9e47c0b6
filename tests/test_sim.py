"""The simulator the other tests and the demos drive: walls, laser, route, odometry."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.bench.sim import (cast_rays, dead_end_corridor, drift_odometry, l_shaped_floor, ring_corridor, rooms_floorplan,
                         simulate_run, simulate_scan, square_room)
from cairn.frontends.pose2d import between

PLANS = {"square": square_room(), "l_shaped": l_shaped_floor(), "rooms": rooms_floorplan(np.random.default_rng(7)),
         "ring": ring_corridor(), "dead_end": dead_end_corridor()}


def distance_to_walls(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance (n,) m from each point to the nearest wall segment."""
    a, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    rel = points[:, None, :] - a[None]
    u = np.clip((rel * e).sum(-1) / (e * e).sum(-1), 0, 1)
    return np.linalg.norm(rel - u[..., None] * e, axis=-1).min(axis=1)


def crosses(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> bool:
    """Whether segment p→q properly intersects any wall."""
    def orient(a, b, c):
        return np.sign((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))
    a, b = walls[:, :2], walls[:, 2:]
    return bool(np.any((orient(p, q, a) * orient(p, q, b) < 0) & (orient(a, b, p) * orient(a, b, q) < 0)))


def test_ray_hits_wall_at_known_distance():
    walls = square_room(8.0).walls
    angles = np.array([0.0, np.pi / 2, -np.pi / 2, np.pi, np.pi / 4])
    ranges = cast_rays(walls, [2.0, 3.0, 0.0], angles, 30.0)
    np.testing.assert_allclose(ranges, [6.0, 5.0, 3.0, 2.0, 5.0 * np.sqrt(2)], atol=1e-9)
    # Turned laser: its x axis points along map +y
    np.testing.assert_allclose(cast_rays(walls, [2.0, 3.0, np.pi / 2], np.array([0.0]), 30.0), [5.0])


def test_scan_layout_noise_and_no_return():
    rng = np.random.default_rng(0)
    scan = simulate_scan(square_room(8.0).walls, [4.0, 4.0, 0.0], 3.0, rng)
    assert scan.ranges.size == 180 and scan.stamp == 3.0
    assert scan.angle_min == pytest.approx(-np.pi / 2) and scan.angle_increment == pytest.approx(np.pi / 180)
    assert scan.ranges[90] == pytest.approx(4.0, abs=0.05)              # beam 90 looks straight ahead
    assert np.all(scan.valid)
    far = simulate_scan(square_room(8.0).walls, [1.0, 2.0, 0.0], 0.0, rng, max_range_m=3.0)
    assert far.ranges[90] == far.range_max == 3.0 and not far.valid[90]   # wall 7 m ahead: no return
    assert far.valid[0] and far.ranges[0] == pytest.approx(2.0, abs=0.05)  # wall 2 m to the right


def test_scan_points_lie_on_walls():
    plan = PLANS["l_shaped"]
    run = simulate_run(plan, 50, np.random.default_rng(2), "none")
    for pose, scan in zip(run.true_poses[::10], run.scans[::10]):
        pts = scan.points()
        c, s = np.cos(pose[2]), np.sin(pose[2])
        world = pose[:2] + pts @ np.array([[c, s], [-s, c]])
        assert np.all(distance_to_walls(world, plan.walls) < 0.06)


@pytest.mark.parametrize("name", sorted(PLANS))
def test_route_never_crosses_a_wall(name):
    plan = PLANS[name]
    run = simulate_run(plan, 1500, np.random.default_rng(0), "none")
    xy = run.true_poses[:, :2]
    assert distance_to_walls(xy, plan.walls).min() > 0.4
    assert not any(crosses(p, q, plan.walls) for p, q in zip(xy[:-1], xy[1:]))
    lo, hi = plan.bounds
    assert np.all((xy > lo) & (xy < hi))


def test_motion_follows_speed_and_scan_period():
    run = simulate_run(PLANS["square"], 200, np.random.default_rng(0), "none", scan_period_s=0.1, speed_mps=1.0)
    np.testing.assert_allclose(np.diff(run.stamps), 0.1)
    step = np.linalg.norm(np.diff(run.true_poses[:, :2], axis=0), axis=1)
    assert step.max() <= 0.1 + 1e-9
    assert np.median(step) == pytest.approx(0.1)
    assert np.abs(between(run.true_poses[:-1], run.true_poses[1:])[:, 2]).max() <= 0.1 + 1e-9


def test_closed_route_is_driven_again():
    run = simulate_run(PLANS["square"], 400, np.random.default_rng(0), "none")   # one lap is 12 m
    start = run.true_poses[0, :2]
    back = np.linalg.norm(run.true_poses[150:, :2] - start, axis=1)
    assert back.min() < 0.06


def test_odometry_drifts_with_noise_and_is_exact_without():
    true = simulate_run(PLANS["l_shaped"], 600, np.random.default_rng(0), "none").true_poses
    np.testing.assert_allclose(drift_odometry(true, np.random.default_rng(1), "none"), true, atol=1e-9)
    errors = {}
    for level in ("low", "high"):
        odom = drift_odometry(true, np.random.default_rng(1), level)
        np.testing.assert_allclose(odom[0], true[0])
        errors[level] = np.linalg.norm(odom[:, :2] - true[:, :2], axis=1)
    assert errors["high"][-1] > errors["low"][-1] > 0.05
    assert errors["high"][:50].mean() < errors["high"][-50:].mean()   # drift grows with distance


def test_runs_are_deterministic_in_the_seed():
    a = simulate_run(PLANS["rooms"], 100, np.random.default_rng(5), "medium")
    b = simulate_run(PLANS["rooms"], 100, np.random.default_rng(5), "medium")
    c = simulate_run(PLANS["rooms"], 100, np.random.default_rng(6), "medium")
    np.testing.assert_array_equal(a.odom_poses, b.odom_poses)
    np.testing.assert_array_equal(a.scans[-1].ranges, b.scans[-1].ranges)
    np.testing.assert_array_equal(a.true_poses, c.true_poses)
    assert not np.array_equal(a.odom_poses, c.odom_poses)


def test_rooms_floorplan_varies_with_the_generator():
    a, b = rooms_floorplan(np.random.default_rng(1)), rooms_floorplan(np.random.default_rng(2))
    assert a.walls.shape != b.walls.shape or not np.allclose(a.walls, b.walls)
    np.testing.assert_array_equal(a.walls, rooms_floorplan(np.random.default_rng(1)).walls)
    assert a.closed and np.allclose(a.route[0], a.route[-1])


def test_laser_offset_moves_the_scan_origin():
    run = simulate_run(PLANS["square"], 1, np.random.default_rng(0), "none", base2laser=(0.5, 0.0, 0.0),
                       range_sigma_m=0.0)
    plain = simulate_run(PLANS["square"], 1, np.random.default_rng(0), "none", range_sigma_m=0.0)
    assert run.scans[0].ranges[90] == pytest.approx(plain.scans[0].ranges[90] - 0.5)
