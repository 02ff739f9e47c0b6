"""Occupancy grids built from scans at known poses (seed 002 §3.4)."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.bench.sim import simulate_run, square_room
from cairn.frontends.pose2d import compose
from cairn.graph.config import MapConfig
from cairn.graph.occupancy import OccupancyError, OccupancyGrid, build_occupancy_grid, occupancy_from_snapshot
from cairn.graph.snapshot import Snapshot

CFG = MapConfig()


def grid_at(grid: OccupancyGrid, xy) -> np.ndarray:
    """Log-odds of the cells holding map-frame points xy (n, 2)."""
    rc = grid.world_to_cell(xy)
    assert grid.contains(rc).all()
    return grid.log_odds[rc[:, 0], rc[:, 1]]


@pytest.fixture(scope="module")
def room_grid():
    """An 8 m square room mapped at 0.05 m from 300 true poses of the simulated robot."""
    run = simulate_run(square_room(8.0), 300, np.random.default_rng(0), "none")
    laser = compose(run.true_poses, np.broadcast_to(run.base2laser, run.true_poses.shape))
    return build_occupancy_grid(laser, [s.points() for s in run.scans], 0.05, CFG)


def test_room_walls_occupied_inside_free_outside_unknown(room_grid):
    p = room_grid.probability()
    t = np.linspace(0.3, 7.7, 200)
    for wall in [np.column_stack([t, np.zeros_like(t)]), np.column_stack([t, np.full_like(t, 8.0)]),
                 np.column_stack([np.zeros_like(t), t]), np.column_stack([np.full_like(t, 8.0), t])]:
        # The wall line lies on a cell border; the cell on either side may hold the hits
        inside = wall + 0.02 * np.sign(4.0 - wall)
        outside = wall - 0.02 * np.sign(4.0 - wall)
        rc_in, rc_out = room_grid.world_to_cell(inside), room_grid.world_to_cell(outside)
        wall_p = np.maximum(p[rc_in[:, 0], rc_in[:, 1]], p[rc_out[:, 0], rc_out[:, 1]])
        assert np.mean(wall_p > 0.65) > 0.95
    interior = np.stack(np.meshgrid(np.linspace(0.5, 7.5, 30), np.linspace(0.5, 7.5, 30)), -1).reshape(-1, 2)
    assert np.all(1.0 / (1.0 + np.exp(-grid_at(room_grid, interior))) < 0.196)
    beyond = np.array([[-0.15, 4.0], [8.15, 4.0], [4.0, -0.15], [4.0, 8.15]])
    assert np.all(grid_at(room_grid, beyond) == 0.0)
    assert p[0, 0] == pytest.approx(0.5)


def test_grid_spans_observations_with_unknown_margin(room_grid):
    lo = room_grid.origin_xy
    hi = lo + room_grid.size_m
    assert np.all(lo < [-0.05, -0.05]) and np.all(hi > [8.05, 8.05])
    assert np.all(lo > [-1.0, -1.0]) and np.all(hi < [9.0, 9.0])
    assert room_grid.log_odds.dtype == np.float32
    assert np.all(room_grid.log_odds[[0, -1], :] == 0) and np.all(room_grid.log_odds[:, [0, -1]] == 0)


def test_single_beam_marks_free_cells_then_hit():
    grid = build_occupancy_grid([[0.05, 0.05, 0.0]], [np.array([[1.0, 0.0]])], 0.1, CFG)
    xs = np.arange(0.05, 1.0, 0.1)
    free = grid_at(grid, np.column_stack([xs, np.full_like(xs, 0.05)]))
    np.testing.assert_allclose(free, -CFG.log_odds_miss, rtol=1e-6)
    assert grid_at(grid, [[1.05, 0.05]])[0] == pytest.approx(CFG.log_odds_hit)
    assert np.count_nonzero(grid.log_odds) == xs.size + 1


def test_repeated_scans_clamp_log_odds():
    pts = np.array([[2.0, 0.0], [2.0, 0.5]])
    grid = build_occupancy_grid(np.zeros((50, 3)), [pts] * 50, 0.1, CFG)
    assert grid.log_odds.max() == pytest.approx(CFG.log_odds_max)
    assert grid.log_odds.min() == pytest.approx(CFG.log_odds_min)
    assert grid.probability().max() == pytest.approx(1 / (1 + np.exp(-CFG.log_odds_max)), rel=1e-6)


def test_hit_wins_over_free_within_a_scan():
    # Beam 1 ends at (1, 0); beam 2 runs through that cell to (2, 0)
    grid = build_occupancy_grid([[0.05, 0.05, 0.0]], [np.array([[1.0, 0.0], [2.0, 0.0]])], 0.1, CFG)
    assert grid_at(grid, [[1.05, 0.05]])[0] == pytest.approx(CFG.log_odds_hit)
    assert grid_at(grid, [[0.55, 0.05]])[0] == pytest.approx(-CFG.log_odds_miss)  # once, not twice


def test_beam_beyond_max_range_is_free_up_to_max_range_without_hit():
    cfg = MapConfig(max_range_m=3.0)
    grid = build_occupancy_grid([[0.05, 0.05, 0.0]], [np.array([[10.0, 0.0]])], 0.1, cfg)
    assert grid.log_odds.max() == 0.0
    assert grid_at(grid, [[2.95, 0.05]])[0] < 0
    assert grid.origin_xy[0] + grid.size_m[0] < 4.0   # bounds from the clipped end point


def test_empty_input_gives_small_unknown_grid():
    grid = build_occupancy_grid(np.zeros((0, 3)), [], 0.05, CFG)
    assert 0 < grid.shape[0] <= 100 and 0 < grid.shape[1] <= 100
    assert np.all(grid.probability() == 0.5)
    grid = build_occupancy_grid([[3.0, 4.0, 0.0]], [np.zeros((0, 2))], 0.05, CFG)
    assert grid.contains(grid.world_to_cell([[3.0, 4.0]])).all()
    assert np.all(grid.log_odds == 0)
    assert occupancy_from_snapshot(Snapshot.empty(), 0.05, CFG).log_odds.max() == 0


def test_snapshot_uses_base2laser():
    # Laser 0.5 m ahead of the base, looking left; a return 1 m ahead of the laser
    snapshot = Snapshot(version=1, stamps=np.array([0.0]), poses=np.array([[1.0, 2.0, 0.0]]),
                        covariances=None, keyframe_index=np.array([0]),
                        keyframe_points=(np.array([[1.0, 0.0]]),), base2laser=np.array([0.5, 0.0, np.pi / 2]))
    grid = occupancy_from_snapshot(snapshot, 0.05, CFG)
    rc = grid.world_to_cell([[1.5, 3.0]])[0]
    assert np.unravel_index(np.argmax(grid.log_odds), grid.shape) == tuple(rc)


def test_world_to_cell_and_back():
    grid = OccupancyGrid.unknown([-1.0, 2.0], (40, 30), 0.1)
    xy = np.array([[-0.95, 2.05], [1.93, 5.91]])
    rc = grid.world_to_cell(xy)
    np.testing.assert_array_equal(rc, [[0, 0], [39, 29]])
    np.testing.assert_allclose(grid.cell_to_world(rc), [[-0.95, 2.05], [1.95, 5.95]])
    assert grid.shape == (40, 30)


def test_bad_input_is_refused():
    with pytest.raises(OccupancyError, match="2 laser poses but 1"):
        build_occupancy_grid(np.zeros((2, 3)), [np.zeros((1, 2))], 0.05, CFG)
    with pytest.raises(OccupancyError, match="too large"):
        build_occupancy_grid([[0, 0, 0], [1e6, 0, 0]], [np.zeros((0, 2))] * 2, 0.01, CFG)
