"""2D laser scans (sensor_msgs/LaserScan semantics) and their preprocessing."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from cairn.frontends.errors import FrontendError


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


def voxel_indices(points: np.ndarray, voxel_m: float, first: np.ndarray | None = None) -> np.ndarray:
    """Indices, increasing, of the first point met in each occupied voxel.

    ``first`` (n,) bool, optional: these points are met before the others (they win their voxel),
    the indices still increasing.
    """
    n = points.shape[0]
    if n == 0 or voxel_m <= 0:
        return np.arange(n)
    pts = np.ascontiguousarray(points, dtype=float)
    preferred = np.zeros(0, np.bool_) if first is None else np.ascontiguousarray(first, dtype=np.bool_)
    keep = first_in_voxel(pts, float(voxel_m), preferred)
    return np.arange(n) if keep is None else keep


@njit(cache=True, nogil=True)
def first_in_voxel(points, voxel_m, preferred):
    """Increasing indices of the first point in each voxel (cells anchored at the origin), points
    marked ``preferred`` (when given) met first; None when the voxels cannot be keyed in 62 bits."""
    n = points.shape[0]
    cx = np.empty(n, np.float64)
    cy = np.empty(n, np.float64)
    for i in range(n):
        cx[i] = math.floor(points[i, 0] / voxel_m)
        cy[i] = math.floor(points[i, 1] / voxel_m)
    lo_x, hi_x, lo_y, hi_y = cx.min(), cx.max(), cy.min(), cy.max()
    ex, ey = hi_x - lo_x + 1.0, hi_y - lo_y + 1.0
    if not (math.isfinite(ex) and math.isfinite(ey)) or ex * ey >= 2.0 ** 62:
        return None                          # voxels finer than the points can be told apart: keep all
    extent_y = np.int64(ey)
    keys = np.empty(n, np.int64)
    for i in range(n):
        keys[i] = (np.int64(cx[i] - lo_x) * extent_y + np.int64(cy[i] - lo_y)) * 2
        if preferred.shape[0] and not preferred[i]:
            keys[i] += 1                     # same voxel, met after the preferred points
    order = np.argsort(keys, kind="mergesort")
    keep = np.zeros(n, np.bool_)
    for k in range(n):
        if k == 0 or keys[order[k]] // 2 != keys[order[k - 1]] // 2:
            keep[order[k]] = True
    return np.flatnonzero(keep)


def scan_normals(points: np.ndarray, angle_increment_rad: float, span_m: float = 0.25,
                 planarity: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (n, 2), each on the side of its surface the sensor saw (towards the sensor), and a
    line-likeness mask (n,) of beam-ordered points (n, 2), sensor frame, m.

    Each point's normal is the PCA of the consecutive points within about
    ``span_m`` along the scan, never across a range discontinuity (adaptive
    break threshold growing with range, seed 001 §4.1.1). Window sums come
    from prefix sums, so the cost is O(n) whatever the window.
    """
    pts = np.ascontiguousarray(points, dtype=float)
    n = pts.shape[0]
    if n < 3:
        return np.zeros((n, 2)), np.zeros(n, bool)
    normals, planar = np.empty((n, 2)), np.empty(n, np.bool_)
    _normals_kernel(pts, abs(float(angle_increment_rad)), span_m, planarity, normals, planar)
    return normals, planar


@njit(cache=True, nogil=True)
def _normals_kernel(points, increment, span_m, planarity, normals, planar):
    n = points.shape[0]
    x, y = points[:, 0], points[:, 1]
    r = np.sqrt(x * x + y * y)
    # Segments: consecutive points closer than the adaptive break threshold
    seg_start = np.empty(n, np.int64)
    seg_end = np.empty(n, np.int64)
    start = 0
    for i in range(1, n + 1):
        if i == n or math.hypot(x[i] - x[i - 1], y[i] - y[i - 1]) > 0.15 + 0.05 * r[i - 1]:
            seg_start[start:i] = start
            seg_end[start:i] = i - 1
            start = i
    # Prefix sums of the window moments
    sx, sy = np.zeros(n + 1), np.zeros(n + 1)
    sxx, syy, sxy = np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1)
    for i in range(n):
        sx[i + 1] = sx[i] + x[i]
        sy[i + 1] = sy[i] + y[i]
        sxx[i + 1] = sxx[i] + x[i] * x[i]
        syy[i + 1] = syy[i] + y[i] * y[i]
        sxy[i + 1] = sxy[i] + x[i] * y[i]
    for i in range(n):
        spacing = max(r[i] * increment, 1e-3)
        half = min(max(int(math.ceil(0.5 * span_m / spacing)), 2), 15)
        lo, hi = max(i - half, seg_start[i]), min(i + half, seg_end[i])
        count = float(hi - lo + 1)
        mx, my = (sx[hi + 1] - sx[lo]) / count, (sy[hi + 1] - sy[lo]) / count
        cxx = (sxx[hi + 1] - sxx[lo]) / count - mx * mx
        cyy = (syy[hi + 1] - syy[lo]) / count - my * my
        cxy = (sxy[hi + 1] - sxy[lo]) / count - mx * my
        half_tr = 0.5 * (cxx + cyy)
        root = math.sqrt(max(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0.0))
        lam_min, lam_max = half_tr - root, half_tr + root
        phi = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
        nx, ny = -math.sin(phi), math.cos(phi)
        if nx * x[i] + ny * y[i] > 0.0:       # towards the sensor: the side of the surface it saw
            nx, ny = -nx, -ny
        normals[i, 0], normals[i, 1] = nx, ny
        planar[i] = count >= 3 and lam_min <= planarity * max(lam_max, 1e-12) and lam_max > 0
