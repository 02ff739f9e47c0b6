"""2D laser scans (sensor_msgs/LaserScan semantics) and their preprocessing."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from frontends.errors import FrontendError


@dataclass(frozen=True)
class LaserScan:
    """One sweep. ``ranges`` (n,) in m; beam i at ``angle_min + i * angle_increment`` rad.

    Ranges outside [range_min, range_max) or not finite mean "no return".
    """

    stamp: float
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray = field(repr=False)

    def __post_init__(self):
        r = np.asarray(self.ranges, dtype=float)
        if r.ndim != 1 or r.size < 2:
            raise FrontendError(f"ranges must be a 1-D array of at least 2 beams, got shape {r.shape}")
        object.__setattr__(self, "ranges", r)

    @property
    def angles(self) -> np.ndarray:
        """Beam angles (n,), laser frame, rad."""
        return self.angle_min + self.angle_increment * np.arange(self.ranges.size)

    @property
    def valid(self) -> np.ndarray:
        """Mask (n,) of beams that returned."""
        r = self.ranges
        return np.isfinite(r) & (r >= self.range_min) & (r < self.range_max)

    @property
    def field_of_view(self) -> float:
        """Angular span, rad."""
        return abs(self.angle_increment) * (self.ranges.size - 1)

    def points(self, max_range_m: float | None = None) -> np.ndarray:
        """Returned beams as points (m, 2), laser frame, m."""
        mask = self.valid
        if max_range_m is not None:
            mask &= self.ranges <= max_range_m
        r, a = self.ranges[mask], self.angles[mask]
        return np.column_stack([r * np.cos(a), r * np.sin(a)])


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel (the first one met), order preserved. points (n, 2), m."""
    return points[voxel_indices(points, voxel_m)]


def voxel_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices, increasing, of the first point met in each occupied voxel."""
    if points.shape[0] == 0 or voxel_m <= 0:
        return np.arange(points.shape[0])
    with np.errstate(over="ignore", invalid="ignore"):
        cells = np.floor(points / voxel_m)               # the grid is anchored at the origin
        cells -= cells.min(axis=0)
        extent = cells.max(axis=0) + 1.0
    if not np.all(np.isfinite(extent)) or extent[0] * extent[1] >= 2.0 ** 62:
        return np.arange(points.shape[0])    # voxels finer than the points can be told apart: keep all
    cells = cells.astype(np.int64)
    keys = cells[:, 0] * int(extent[1]) + cells[:, 1]
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def scan_normals(points: np.ndarray, angle_increment_rad: float, span_m: float = 0.25,
                 planarity: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (n, 2) and a line-likeness mask (n,) of beam-ordered points (n, 2), sensor frame, m.

    Each point's normal is the PCA of the consecutive points within about
    ``span_m`` along the scan, never across a range discontinuity (adaptive
    break threshold growing with range, seed 001 §4.1.1). Window sums come
    from prefix sums, so the cost is O(n) whatever the window.
    """
    n = points.shape[0]
    if n < 3:
        return np.zeros((n, 2)), np.zeros(n, bool)
    r = np.hypot(points[:, 0], points[:, 1])
    step = np.hypot(*np.diff(points, axis=0).T)
    breaks = step > 0.15 + 0.05 * r[:-1]
    seg = np.concatenate([[0], np.cumsum(breaks)])
    starts = np.flatnonzero(np.concatenate([[True], seg[1:] != seg[:-1]]))
    ends = np.concatenate([starts[1:] - 1, [n - 1]])
    seg_start, seg_end = starts[seg], ends[seg]
    spacing = np.maximum(r * abs(angle_increment_rad), 1e-3)
    half = np.clip(np.ceil(0.5 * span_m / spacing), 2, 15).astype(int)
    idx = np.arange(n)
    lo = np.maximum(idx - half, seg_start)
    hi = np.minimum(idx + half, seg_end)
    count = (hi - lo + 1).astype(float)
    x, y = points[:, 0], points[:, 1]
    # Window moments from prefix sums
    sums = [np.concatenate([[0.0], np.cumsum(v)]) for v in (x, y, x * x, y * y, x * y)]
    sx, sy, sxx, syy, sxy = ((s[hi + 1] - s[lo]) / count for s in sums)
    cxx, cyy, cxy = sxx - sx * sx, syy - sy * sy, sxy - sx * sy
    half_tr = 0.5 * (cxx + cyy)
    root = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy ** 2, 0.0))
    lam_min, lam_max = half_tr - root, half_tr + root
    phi = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    normals = np.column_stack([-np.sin(phi), np.cos(phi)])
    planar = (count >= 3) & (lam_min <= planarity * np.maximum(lam_max, 1e-12)) & (lam_max > 0)
    return normals, planar
