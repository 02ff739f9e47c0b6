"""The compiled kernels against scipy's versions of the same operation."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import maximum_filter
from scipy.spatial import cKDTree

from cairn.frontends.correlative import LikelihoodGrid, build_likelihood_grid, coarse_grid
from cairn.frontends.point_grid import PointGrid


@pytest.mark.parametrize("radius_m", [0.05, 0.3, 2.0])
def test_the_cell_grid_finds_the_kd_trees_nearest_point_within_the_radius(radius_m):
    rng = np.random.default_rng(4)
    # a wall-like cloud (dense along lines) plus scattered clutter, and queries around it
    t = rng.uniform(0, 8, 3000)
    walls = np.column_stack([t, 0.02 * rng.standard_normal(t.size) + np.where(t > 4, 3.0, 0.0)])
    points = np.vstack([walls, rng.uniform(-1, 9, (300, 2))])
    queries = rng.uniform(-2, 10, (2000, 2))
    dist, idx = PointGrid.build(points).query(queries, radius_m)
    want_dist, want_idx = cKDTree(points).query(queries, distance_upper_bound=radius_m)
    found = np.isfinite(want_dist)
    assert found.any() and (radius_m > 1 or (~found).any())   # small radii leave some queries without
    np.testing.assert_array_equal(np.isfinite(dist), found)
    np.testing.assert_allclose(dist[found], want_dist[found], rtol=0, atol=1e-12)
    assert np.all(idx[~found] == -1)


@pytest.mark.parametrize("factor", [2, 3, 4, 8])
def test_the_coarse_grid_is_scipys_maximum_filter(factor):
    rng = np.random.default_rng(factor)
    grid = build_likelihood_grid(rng.uniform(0, 6, (400, 2)), 0.05, 0.1)
    want = maximum_filter(grid.values, size=factor, mode="constant", cval=0)
    np.testing.assert_array_equal(coarse_grid(grid, factor), want)
    odd = LikelihoodGrid(rng.integers(0, 256, (37, 53)).astype(np.uint8), np.zeros(2), 0.05)
    np.testing.assert_array_equal(coarse_grid(odd, factor),
                                  maximum_filter(odd.values, size=factor, mode="constant", cval=0))
