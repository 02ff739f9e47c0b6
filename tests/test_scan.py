"""Scan preprocessing: LaserScan geometry, scan-order normals, voxel thinning."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.bench.sim import simulate_scan, square_room
from cairn.frontends.errors import FrontendError
from cairn.frontends.pose2d import rotation, transform_points
from cairn.frontends.scan import LaserScan, scan_normals, voxel_downsample, voxel_indices

ROOM = square_room(8.0)                       # walls on x = 0, 8 and y = 0, 8


def laser_poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.column_stack([rng.uniform(2.0, 6.0, (n, 2)), rng.uniform(-np.pi, np.pi, n)])


def test_laser_scan_points_and_validity():
    ranges = np.array([1.0, np.inf, 2.0, 0.01, 31.0, np.nan])
    scan = LaserScan(stamp=0.0, angle_min=0.0, angle_increment=np.pi / 2, range_min=0.05,
                     range_max=30.0, ranges=ranges)
    np.testing.assert_array_equal(scan.valid, [True, False, True, False, False, False])
    np.testing.assert_allclose(scan.points(), [[1.0, 0.0], [-2.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(scan.points(max_range_m=1.5), [[1.0, 0.0]], atol=1e-12)
    assert scan.field_of_view == pytest.approx(2.5 * np.pi)
    with pytest.raises(FrontendError):
        LaserScan(0.0, 0.0, 0.1, 0.05, 30.0, np.array([1.0]))


def wall_labels(world: np.ndarray) -> np.ndarray:
    """Index (n,) of the room wall each map-frame point lies on (0 y=0, 1 x=8, 2 y=8, 3 x=0), -1 if none."""
    d = np.column_stack([np.abs(world[:, 1]), np.abs(world[:, 0] - 8.0),
                         np.abs(world[:, 1] - 8.0), np.abs(world[:, 0])])
    return np.where(d.min(axis=1) < 0.03, d.argmin(axis=1), -1)


@pytest.mark.parametrize("laser2map", laser_poses(6))
def test_normals_on_walls_are_perpendicular_and_line_like(laser2map):
    rng = np.random.default_rng(0)
    # a precise laser (2 mm): the normal error is about range noise / window span
    scan = simulate_scan(ROOM.walls, laser2map, 0.0, rng, n_beams=360, fov_rad=2 * np.pi, range_sigma_m=0.002)
    pts = scan.points()
    normals, planar = scan_normals(pts, scan.angle_increment)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    normals_map = normals @ rotation(laser2map[2]).T
    labels = wall_labels(transform_points(laser2map, pts))
    # wall points whose 5 beam-neighbours each side lie on the same wall (a corner can
    # be further than span_m along the scan when the beams graze a wall)
    k = 5
    interior = np.zeros(labels.size, bool)
    for i in range(k, labels.size - k):
        interior[i] = labels[i] >= 0 and np.all(labels[i - k:i + k + 1] == labels[i])
    assert interior.sum() > 150
    along_wall = np.where(labels % 2 == 0, 0, 1)                       # wall direction: x or y
    off_deg = np.degrees(np.arcsin(np.abs(normals_map[np.arange(labels.size), along_wall])))
    assert off_deg[interior].max() < 2.0
    assert planar[interior].all()
    # each normal on the side of its wall the laser saw: towards the laser, inside the room
    assert np.all(np.einsum("ij,ij->i", normals[interior], pts[interior]) < 0)


@pytest.mark.parametrize("laser2map", laser_poses(6))
def test_corner_points_are_not_line_like(laser2map):
    rng = np.random.default_rng(0)
    scan = simulate_scan(ROOM.walls, laser2map, 0.0, rng, n_beams=360, fov_rad=2 * np.pi)
    pts = scan.points()
    _, planar = scan_normals(pts, scan.angle_increment)
    labels = wall_labels(transform_points(laser2map, pts))
    # the two beams straddling each corner: last on one wall, first on the next
    straddle = np.flatnonzero((labels[:-1] >= 0) & (labels[1:] >= 0) & (labels[:-1] != labels[1:]))
    assert straddle.size == 4
    for i in straddle:
        assert not (planar[i] and planar[i + 1]), f"corner between beams {i} and {i + 1} called line-like"


def test_normals_do_not_bridge_a_range_jump():
    # Two parallel walls at 2 m and 4 m ahead, split at the beam straight ahead
    angles = np.radians(np.arange(-30.0, 30.0, 0.5))
    r = np.where(angles < 0, 2.0 / np.cos(angles), 4.0 / np.cos(angles))
    pts = np.column_stack([r * np.cos(angles), r * np.sin(angles)])
    normals, planar = scan_normals(pts, np.radians(0.5))
    # every point, even at the jump, sees only its own wall: normal along x
    np.testing.assert_allclose(np.abs(normals[:, 0]), 1.0, atol=1e-6)
    assert planar.all()


def test_short_scans_have_no_normals():
    normals, planar = scan_normals(np.array([[1.0, 0.0], [1.0, 0.1]]), 0.1)
    assert normals.shape == (2, 2) and not planar.any()


def test_voxel_downsample_keeps_one_point_per_voxel_in_order():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3.0, 3.0, (2000, 2))
    voxel = 0.5
    idx = voxel_indices(pts, voxel)
    kept = voxel_downsample(pts, voxel)
    np.testing.assert_array_equal(kept, pts[idx])
    assert np.all(np.diff(idx) > 0)                                   # input order preserved
    cells = [tuple(c) for c in np.floor(pts / voxel).astype(int)]
    kept_cells = [cells[i] for i in idx]
    assert len(set(kept_cells)) == len(kept_cells)                    # one point per voxel
    assert set(kept_cells) == set(cells)                              # every occupied voxel kept
    first_seen = {}
    for i, c in enumerate(cells):
        first_seen.setdefault(c, i)
    assert sorted(first_seen.values()) == idx.tolist()                # the first point met wins


def test_voxel_downsample_edge_cases():
    pts = np.array([[0.01, 0.01], [0.02, 0.02], [-0.01, 0.0]])
    np.testing.assert_array_equal(voxel_downsample(pts, 0.1), pts[[0, 2]])   # -0.01 is another voxel
    np.testing.assert_array_equal(voxel_downsample(pts, 0.0), pts)            # no voxel: keep all
    assert voxel_downsample(np.zeros((0, 2)), 0.1).shape == (0, 2)
