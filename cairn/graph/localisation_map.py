"""A stored map made ready for localisation: ICP reference, map-scan ray caster, free space.

A map is an occupancy grid in the map frame (uploaded as ROS map_server PGM + YAML, or
built from another session's estimate) and, when that session had line landmarks, the
wall segments. From it:

* the ICP reference: the centres of the occupied cells with PCA normals (point-to-line
  ICP against them, Censi covariance);
* the map-scan caster of seed 004 Def. IV: :class:`~frontends.raycast.SegmentMap` over
  the segments when there are any, else :class:`~frontends.raycast.GridMap` over the
  occupied cells;
* free space: the cells observed free, for ``inside`` checks and global-localisation
  hypotheses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from scipy.spatial import cKDTree

from cairn.frontends.icp import ReferenceCloud, reference_from_oriented
from cairn.frontends.raycast import GridMap, SegmentMap
from cairn.graph.errors import GraphError
from cairn.graph.occupancy import OccupancyGrid

NORMAL_NEIGHBOURS = 12     # PCA neighbourhood of an occupied cell's normal: cells ...
NORMAL_RADIUS_M = 0.3      # ... within this
LINE_LIKE_RATIO = 0.3      # spread across / along at most this: a wall, its normal trusted
FREE_THRESHOLD = 0.35      # cells below this occupancy probability are free space


class MapUnusable(GraphError):
    """The map cannot localise anything (no occupied or no free cell)."""


@dataclass(frozen=True)
class LocalisationMap:
    """An occupancy grid (+ optional wall segments (s, 2, 2), map frame, m) with what matching needs."""

    grid: OccupancyGrid
    segments: np.ndarray | None = None
    occupied_threshold: float = 0.65
    reference: ReferenceCloud = field(init=False, repr=False)
    caster: GridMap | SegmentMap = field(init=False, repr=False)
    _free: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        p = self.grid.probability()
        occupied = p > self.occupied_threshold
        free = p < FREE_THRESHOLD
        if occupied.sum() < 10:
            raise MapUnusable(f"the map has {int(occupied.sum())} occupied cells (probability > "
                              f"{self.occupied_threshold}); at least 10 are needed to localise")
        if not free.any():
            raise MapUnusable("the map has no free cell (probability < 0.35): nowhere to localise")
        rows, cols = np.nonzero(occupied)
        points = self.grid.cell_to_world(np.column_stack([rows, cols]))
        object.__setattr__(self, "reference", grid_reference(points))
        segs = None if self.segments is None or len(self.segments) == 0 else np.asarray(self.segments, float)
        object.__setattr__(self, "segments", segs)
        caster = SegmentMap(segs) if segs is not None else GridMap(occupied, self.grid.origin_xy,
                                                                   self.grid.resolution_m)
        object.__setattr__(self, "caster", caster)
        object.__setattr__(self, "_free", free)

    def map_scan_function(self, max_range_m: float):
        """poses (k, 3), angles (n,) -> map-scan ranges (k, n), m (seed 004 Def. IV)."""
        return lambda poses, angles: self.caster.cast(poses, angles, max_range_m).ranges

    def inside(self, pose) -> bool:
        """Whether a map-frame position (x, y, ...) lies on a free cell."""
        cell = self.grid.world_to_cell(np.asarray(pose, float)[:2])
        return bool(self.grid.contains(cell)[0] and self._free[cell[0, 0], cell[0, 1]])

    def hypotheses(self, spacing_m: float, headings: int, clearance_m: float = 0.2) -> np.ndarray:
        """A grid of poses (h, 3) over the free cells at least ``clearance_m`` from walls (seed 004 §8)."""
        from scipy.ndimage import distance_transform_edt

        res = self.grid.resolution_m
        clear = distance_transform_edt(~(self.grid.probability() > self.occupied_threshold)) * res >= clearance_m
        stride = max(1, int(round(spacing_m / res)))
        rows, cols = np.nonzero(self._free & clear)
        keep = (rows % stride == 0) & (cols % stride == 0)
        xy = self.grid.cell_to_world(np.column_stack([rows[keep], cols[keep]]))
        thetas = -math.pi + (2 * math.pi / headings) * np.arange(headings)
        return np.column_stack([np.repeat(xy, headings, axis=0), np.tile(thetas, len(xy))])


def grid_reference(points: np.ndarray) -> ReferenceCloud:
    """ICP reference of occupied-cell centres (m, 2), map frame, m, with PCA normals.

    A mapped wall is one to three cells thick, so the normal comes from a wider
    neighbourhood than a scan's and "line-like" is looser than for scan points.
    """
    tree = cKDTree(points)
    k = min(NORMAL_NEIGHBOURS, len(points))
    dist, idx = tree.query(points, k=k, distance_upper_bound=NORMAL_RADIUS_M)
    valid = np.isfinite(dist)
    nb = points[np.where(valid, idx, np.arange(len(points))[:, None])]
    w = valid.astype(float)
    count = w.sum(axis=1)
    mean = (nb * w[..., None]).sum(axis=1) / count[:, None]
    d = (nb - mean[:, None]) * w[..., None]
    sxx, syy, sxy = ((d[..., 0] ** 2).sum(1) / count, (d[..., 1] ** 2).sum(1) / count,
                     (d[..., 0] * d[..., 1]).sum(1) / count)
    root = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy ** 2)
    lam_min, lam_max = 0.5 * (sxx + syy) - root, 0.5 * (sxx + syy) + root
    phi = 0.5 * np.arctan2(2 * sxy, sxx - syy)                      # along the wall
    normals = np.column_stack([-np.sin(phi), np.cos(phi)])
    planar = (count >= 4) & (lam_min <= LINE_LIKE_RATIO * np.maximum(lam_max, 1e-12))
    return reference_from_oriented(points, normals, planar)
