"""Map-scans: ray casting against analytic distances in a rectangular room, as segments and as a grid."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cairn.bench.sim import cast_rays, l_shaped_floor
from cairn.frontends.errors import FrontendError
from cairn.frontends.raycast import GridMap, SegmentMap, polygon_segments

ROOM_M = (10.0, 6.0)                       # a room [0, 10] x [0, 6] m
POSE = np.array([3.0, 2.0, 0.3])           # sensor pose in it (x m, y m, θ rad)
ANGLES = -math.pi + (2 * math.pi / 360) * np.arange(360)


def room_distances(pose, angles) -> np.ndarray:
    """Exact range (n,) from pose to the walls of ROOM_M along each beam."""
    phi = pose[2] + angles
    c, s = np.cos(phi), np.sin(phi)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (ROOM_M[0] - pose[0]) / c, np.where(c < 0, -pose[0] / c, np.inf))
        ty = np.where(s > 0, (ROOM_M[1] - pose[1]) / s, np.where(s < 0, -pose[1] / s, np.inf))
    return np.minimum(tx, ty)


def room_grid(resolution_m: float, margin_cells: int = 20) -> GridMap:
    """The room as a grid whose wall cells lie just outside it: their inner faces are the walls."""
    w, h = (int(round(d / resolution_m)) for d in ROOM_M)
    occ = np.zeros((h + 2 * margin_cells, w + 2 * margin_cells), bool)
    i0 = margin_cells
    occ[i0 - 1, i0 - 1:i0 + w + 1] = occ[i0 + h, i0 - 1:i0 + w + 1] = True
    occ[i0 - 1:i0 + h + 1, i0 - 1] = occ[i0 - 1:i0 + h + 1, i0 + w] = True
    return GridMap(occ, origin_xy=[-margin_cells * resolution_m] * 2, resolution_m=resolution_m)


def test_segments_match_the_analytic_room():
    room = SegmentMap(polygon_segments([[0, 0], [ROOM_M[0], 0], ROOM_M, [0, ROOM_M[1]]]))
    scan = room.cast(POSE, ANGLES, 30.0)
    assert scan.hit.all()
    np.testing.assert_allclose(scan.ranges, room_distances(POSE, ANGLES), atol=1e-9)


def test_segments_agree_with_the_simulator_in_its_floor_plans():
    plan = l_shaped_floor()
    floor = SegmentMap(plan.walls)
    rng = np.random.default_rng(0)
    poses = np.column_stack([plan.route[:, 0] + rng.uniform(-0.3, 0.3, len(plan.route)),
                             plan.route[:, 1] + rng.uniform(-0.3, 0.3, len(plan.route)),
                             rng.uniform(-math.pi, math.pi, len(plan.route))])
    scans = floor.cast(poses, ANGLES, 30.0)
    for pose, ranges, hit in zip(poses, scans.ranges, scans.hit):
        expected = cast_rays(plan.walls, pose, ANGLES, 30.0)
        np.testing.assert_array_equal(hit, np.isfinite(expected))
        np.testing.assert_allclose(ranges[hit], expected[hit], atol=1e-9)


def test_beams_with_no_hit_report_max_range_and_are_flagged():
    wall = SegmentMap(np.array([[[2.0, -1.0], [2.0, 1.0]]]))          # one short wall ahead
    scan = wall.cast([0.0, 0.0, 0.0], np.array([0.0, 0.3, math.pi / 2, math.pi]), 5.0)
    np.testing.assert_allclose(scan.ranges, [2.0, 2.0 / math.cos(0.3), 5.0, 5.0])
    np.testing.assert_array_equal(scan.hit, [True, True, False, False])
    far = wall.cast([0.0, 0.0, 0.0], np.array([0.0]), 1.5)              # the wall lies beyond max range
    assert far.ranges[0] == 1.5 and not far.hit[0]


def test_non_uniform_beams_and_pose_batches_agree_with_single_casts():
    plan = l_shaped_floor()
    floor = SegmentMap(plan.walls)
    angles = np.sort(np.random.default_rng(1).uniform(-math.pi, math.pi, 200))
    poses = np.array([[3.0, 5.0, 0.4], [8.0, 1.0, -2.0], [19.0, 10.0, 3.0]])
    batch = floor.cast(poses, angles, 30.0)
    for pose, ranges in zip(poses, batch.ranges):
        expected = cast_rays(plan.walls, pose, angles, 30.0)
        np.testing.assert_allclose(ranges, np.where(np.isfinite(expected), expected, 30.0), atol=1e-9)


@pytest.mark.parametrize("resolution_m", [0.05, 0.02])
def test_grid_matches_the_analytic_room_within_a_cell(resolution_m):
    grid = room_grid(resolution_m)
    scan = grid.cast(POSE, ANGLES, 30.0)
    exact = room_distances(POSE, ANGLES)
    assert scan.hit.all()
    # a beam enters the wall cell at the wall face; a march step may clip a cell corner
    # only within half a cell of the wall, i.e. along the beam half a cell / sin(incidence)
    phi = POSE[2] + ANGLES
    incidence = np.maximum(np.minimum(np.abs(np.cos(phi)), np.abs(np.sin(phi))), 0.05)
    err = np.abs(scan.ranges - exact)
    assert np.median(err) < 1e-6
    assert np.all(err <= resolution_m * (0.5 / incidence + 1e-3))


def test_grid_beams_leaving_the_grid_or_range_are_max_range():
    occ = np.zeros((100, 100), bool)
    occ[:, 80] = True                                                    # a wall at x = 4.0 m
    grid = GridMap(occ, origin_xy=[0.0, 0.0], resolution_m=0.05)
    scan = grid.cast([1.0, 2.5, 0.0], np.array([0.0, math.pi, math.pi / 2]), 10.0)
    np.testing.assert_allclose(scan.ranges, [3.0, 10.0, 10.0], atol=1e-9)
    np.testing.assert_array_equal(scan.hit, [True, False, False])
    short = grid.cast([1.0, 2.5, 0.0], np.array([0.0]), 2.0)
    assert short.ranges[0] == 2.0 and not short.hit[0]
    # from outside the grid, a beam pointing in still finds the wall
    outside = grid.cast([-3.0, 2.5, 0.0], np.array([0.0]), 10.0)
    np.testing.assert_allclose(outside.ranges, [7.0], atol=1e-9)


def test_grid_from_probability_and_bad_input():
    prob = np.full((20, 20), 0.5)
    prob[:, 10] = 0.9
    grid = GridMap.from_probability(prob, [0.0, 0.0], 0.1)
    np.testing.assert_allclose(grid.cast([0.25, 1.0, 0.0], np.array([0.0]), 5.0).ranges, [0.75], atol=1e-9)
    with pytest.raises(FrontendError, match="poses"):
        grid.cast(np.zeros((2, 2)), np.array([0.0]), 5.0)
    with pytest.raises(FrontendError, match="segments"):
        SegmentMap(np.zeros((3, 3)))
