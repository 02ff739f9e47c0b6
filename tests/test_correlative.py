"""Correlative scan matching: likelihood grid and windowed exhaustive search."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.frontends.correlative import build_likelihood_grid, search
from cairn.frontends.pose2d import wrap_angle
from worlds import ROOM_LASER, ROOM_WALLS, scan_pair, scan_points

RESOLUTION_M = 0.05
# 1.2 m and 10 degrees in assorted directions, off the grid lattice
OFFSETS = [np.array([1.2 * np.cos(a), 1.2 * np.sin(a), np.radians(s * 10.0)])
           for a, s in ((0.7, 1), (2.3, -1), (-1.9, 1), (-0.4, -1))]


def room_grid(ref_pts):
    return build_likelihood_grid(ref_pts, resolution_m=RESOLUTION_M, sigma_m=0.05, margin_m=3.0)


@pytest.mark.parametrize("k", range(len(OFFSETS)))
def test_search_recovers_a_large_offset(k):
    truth = OFFSETS[k]
    ref_pts, src_pts = scan_pair(ROOM_WALLS, ROOM_LASER, truth, np.random.default_rng(k),
                                 n_beams=360, fov_rad=2 * np.pi)
    result = search(src_pts, room_grid(ref_pts), np.zeros(3), window_xy_m=1.5,
                    window_theta_rad=np.radians(15.0))
    assert np.all(np.abs(result.pose[:2] - truth[:2]) <= RESOLUTION_M + 1e-9)
    assert abs(np.degrees(wrap_angle(result.pose[2] - truth[2]))) <= 1.0
    assert result.score > 0.5
    assert result.runner_up < result.score


def test_search_from_a_guess_near_the_answer():
    truth = OFFSETS[0]
    ref_pts, src_pts = scan_pair(ROOM_WALLS, ROOM_LASER, truth, np.random.default_rng(0),
                                 n_beams=360, fov_rad=2 * np.pi)
    guess = truth + np.array([0.2, -0.15, np.radians(-3.0)])
    result = search(src_pts, room_grid(ref_pts), guess, window_xy_m=0.4, window_theta_rad=np.radians(5.0))
    assert np.all(np.abs(result.pose[:2] - truth[:2]) <= RESOLUTION_M + 1e-9)
    assert abs(np.degrees(wrap_angle(result.pose[2] - truth[2]))) <= 1.0


def test_offset_outside_the_window_is_not_found():
    truth = OFFSETS[0]
    ref_pts, src_pts = scan_pair(ROOM_WALLS, ROOM_LASER, truth, np.random.default_rng(0),
                                 n_beams=360, fov_rad=2 * np.pi)
    grid = room_grid(ref_pts)
    inside = search(src_pts, grid, np.zeros(3), 1.5, np.radians(15.0))
    outside = search(src_pts, grid, np.zeros(3), 0.5, np.radians(15.0))
    assert np.hypot(*(outside.pose[:2] - truth[:2])) > 0.4
    assert outside.score < 0.8 * inside.score


def test_likelihood_grid_peaks_on_the_points():
    ref_pts = scan_points(ROOM_WALLS, ROOM_LASER, np.random.default_rng(0))
    grid = room_grid(ref_pts)
    cells = np.floor((ref_pts - grid.origin_xy) / grid.resolution_m).astype(int)
    np.testing.assert_allclose(grid.lookup(cells), 1.0)
    far = np.floor((ref_pts.mean(axis=0) + np.array([100.0, 0.0]) - grid.origin_xy) / grid.resolution_m)
    assert grid.lookup(far.astype(int)[None])[0] == 0.0
    assert grid.values.dtype == np.uint8 and grid.values.max() == 255        # 1.0, in byte steps


def _wall(y: float, x0: float = -20.0, x1: float = 20.0, step: float = 0.05) -> np.ndarray:
    x = np.arange(x0, x1, step)
    return np.column_stack([x, np.full_like(x, y)])


CORRIDOR_SCAN = np.vstack([_wall(-1.0, -8.0, 8.0, 0.1), _wall(1.0, -8.0, 8.0, 0.1)])   # seen from (0, 0, 0)
GUESS = np.array([3.0, 0.6, 0.05])       # 3 m along the corridor, 0.6 m across, 3° off


def _corridor_search(reference: np.ndarray, heading_only: bool):
    grid = build_likelihood_grid(reference, resolution_m=0.1, sigma_m=0.1, margin_m=1.0)
    return search(CORRIDOR_SCAN, grid, GUESS, 6.0, 0.3, step_theta_rad=np.radians(2.0), heading_only=heading_only)


def test_in_a_bare_corridor_only_the_heading_is_unambiguous():
    """Every position along a bare corridor scores the same: a full search calls its winner ambiguous
    (the runner-up is the same corridor further along); its heading has no rival."""
    corridor = np.vstack([_wall(-1.0), _wall(1.0)])
    full = _corridor_search(corridor, False)
    heading = _corridor_search(corridor, True)
    assert full.runner_up > 0.95 * full.score
    assert abs(heading.pose[2]) < np.radians(1.5) and heading.runner_up < 0.6 * heading.score


def test_a_parallel_corridor_leaves_the_heading_unambiguous():
    """Two corridors 5 m apart both in the window: across, either explains the scan; in heading, the same."""
    two = np.vstack([_wall(-1.0), _wall(1.0), _wall(4.0), _wall(6.0)])
    heading = _corridor_search(two, True)
    assert abs(heading.pose[2]) < np.radians(1.5) and heading.runner_up < 0.6 * heading.score
