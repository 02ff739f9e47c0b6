"""Map-scans: virtual laser scans ray-cast into a stored map from any pose (seed 004 Def. IV).

Two map representations share one call, ``cast(poses, angles_rad, max_range_m)``:

* :class:`SegmentMap` — a line map, segments (s, 2, 2) in the map frame, m. Each
  segment is tested only against the beams inside the angle it spans as seen from
  the sensor (found by binary search in the sorted beam angles), so the work is
  beams + segments + (beam, segment) pairs that can meet, not beams × segments.
* :class:`GridMap` — an occupancy grid (boolean occupied mask, or occupancy
  probabilities and a threshold). Rays are sphere-traced through a distance
  transform of the occupied cells: every step jumps the free distance known to be
  empty around the current cell (a compiled loop over the rays), and the hit is placed
  where the ray enters the first occupied cell.

Beams that meet nothing within the sensor's maximum range report ``max_range_m``
and are flagged ``hit = False``; a map-scan thereby carries the real sensor's upper
range limit, as seed 004 §7.2 does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.ndimage import distance_transform_edt

from cairn.frontends.errors import FrontendError

TWO_PI = 2.0 * math.pi
_ANGLE_MARGIN_RAD = 1e-9        # widens segment spans so beams through shared vertices are not lost


@dataclass(frozen=True)
class MapScans:
    """Map-scans from k poses with n beams each.

    ranges (k, n) m; ``max_range_m`` where the beam met nothing within range
    hit    (k, n) bool; the beam met the map within range
    """

    ranges: np.ndarray
    hit: np.ndarray


def _poses_array(poses) -> tuple[np.ndarray, bool]:
    """(k, 3) float poses and whether a single (3,) pose was given."""
    p = np.asarray(poses, dtype=float)
    if p.shape == (3,):
        return p[None], True
    if p.ndim != 2 or p.shape[1] != 3:
        raise FrontendError(f"poses must be (3,) or (k, 3) as (x m, y m, theta rad), got shape {p.shape}")
    return p, False


def _finish(t: np.ndarray, max_range_m: float, shape: tuple[int, int], single: bool):
    hit = t <= max_range_m
    ranges = np.where(hit, t, max_range_m).reshape(shape)
    hit = hit.reshape(shape)
    return MapScans(ranges[0], hit[0]) if single else MapScans(ranges, hit)


def polygon_segments(vertices, closed: bool = True) -> np.ndarray:
    """Segments (m, 2, 2) joining consecutive vertices (m, 2), m; with ``closed`` the last joins the first."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 2:
        raise FrontendError(f"vertices must be (m >= 2, 2), got shape {v.shape}")
    nxt = np.roll(v, -1, axis=0) if closed else v[1:]
    return np.stack([v if closed else v[:-1], nxt], axis=1)


class SegmentMap:
    """A line map: segments (s, 2, 2) as (start, end) points in the map frame, m."""

    def __init__(self, segments):
        seg = np.asarray(segments, dtype=float)
        if seg.ndim == 2 and seg.shape[1] == 4:
            seg = seg.reshape(-1, 2, 2)
        if seg.ndim != 3 or seg.shape[1:] != (2, 2) or seg.shape[0] < 1:
            raise FrontendError(f"segments must be (s, 2, 2) or (s, 4), got shape {np.shape(segments)}")
        self.segments = seg
        self._edge = np.ascontiguousarray(seg[:, 1] - seg[:, 0])
        self._start_cross_edge = seg[:, 0, 0] * self._edge[:, 1] - seg[:, 0, 1] * self._edge[:, 0]   # a × e
        # End points shared by segments (a polyline's vertices) are seen under one angle: keep each once
        self._points, inverse = np.unique(seg.reshape(-1, 2), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1, 2)
        self._start_idx, self._end_idx = inverse[:, 0], inverse[:, 1]
        self._angle_cache: tuple | None = None

    def _beam_lookup(self, angles_rad: np.ndarray):
        """How to find the beams inside an angular span: (uniform, a0, step, order3, doubled)."""
        c = self._angle_cache
        if c is not None and c[0].shape == angles_rad.shape and np.array_equal(c[0], angles_rad):
            return c[1]
        n = angles_rad.size
        step = TWO_PI / n
        uniform = n > 1 and np.allclose(np.diff(angles_rad), step, rtol=0, atol=1e-9)
        local = _mod_2pi(angles_rad)
        order = np.arange(n) if uniform else np.argsort(local, kind="stable")   # beams in angle order
        lookup = (uniform, float(angles_rad[0]), step, np.concatenate([order, order, order]),
                  np.concatenate([local[order], local[order] + TWO_PI]), np.cos(angles_rad), np.sin(angles_rad))
        self._angle_cache = (angles_rad.copy(), lookup)
        return lookup

    def cast(self, poses, angles_rad, max_range_m: float) -> MapScans:
        """Map-scans from poses (3,) or (k, 3) (x m, y m, θ rad, map frame), beams at ``angles_rad`` (n,) laser frame."""
        p, single = _poses_array(poses)
        angles = np.asarray(angles_rad, dtype=float).reshape(-1)
        k, n = p.shape[0], angles.size
        uniform, a0, step, order3, doubled, cos_a, sin_a = self._beam_lookup(angles)
        # Angular span of every segment seen from every pose, relative to the first beam
        rel = self._points[None] - p[:, None, :2]                                  # (k, P, 2)
        bearing = np.arctan2(rel[..., 1], rel[..., 0])
        b0, b1 = bearing[:, self._start_idx], bearing[:, self._end_idx]             # (k, s)
        span = b1 - b0
        span -= TWO_PI * np.round(span / TWO_PI)                                     # to [-π, π]
        ref = (a0 if uniform else 0.0) + p[:, 2:3] + _ANGLE_MARGIN_RAD
        lo = _mod_2pi(np.where(span >= 0, b0, b1) - ref).ravel()
        hi = lo + (np.abs(span).ravel() + 2 * _ANGLE_MARGIN_RAD)
        # Beams inside each span: a run of consecutive beams (in angle order)
        if uniform:
            j0 = np.ceil(lo / step).astype(np.int64)
            count = np.floor(hi / step).astype(np.int64) - j0 + 1
        else:
            j0 = np.searchsorted(doubled, lo, side="left")
            count = np.searchsorted(doubled, hi, side="right") - j0
        count = np.clip(count, 0, n)
        total = int(count.sum())
        if total == 0:
            return _finish(np.full(k * n, np.inf), max_range_m, (k, n), single)
        pair = np.repeat(np.arange(count.size), count)                               # flat (pose, segment)
        offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        s = self._edge.shape[0]
        pose_of = pair // s
        flat_beam = pose_of * n + order3[j0[pair] + offset]
        # Solve p + t d = a + u e: t = (w × e) / (d × e), w = a - p, so w × e = a × e - p × e;
        # the span test already put u in [0, 1]
        e = self._edge
        w_cross_e = (self._start_cross_edge[None] - (p[:, 0:1] * e[None, :, 1] - p[:, 1:2] * e[None, :, 0])).ravel()
        # Beam directions d = R(θ) (cos a, sin a), without trigonometry per beam
        c, sn = np.cos(p[:, 2:3]), np.sin(p[:, 2:3])
        dx = (c * cos_a[None] - sn * sin_a[None]).ravel()
        dy = (sn * cos_a[None] + c * sin_a[None]).ravel()
        seg_of = pair - pose_of * s
        denom = dx[flat_beam] * e[seg_of, 1] - dy[flat_beam] * e[seg_of, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = w_cross_e[pair] / denom
        ok = (np.abs(denom) > 1e-12) & (t > 1e-9)
        best = np.full(k * n, np.inf)
        np.minimum.at(best, flat_beam[ok], t[ok])
        return _finish(best, max_range_m, (k, n), single)


def _mod_2pi(x):
    """x mod 2π in [0, 2π) (floor-based: numpy's float mod is several times slower)."""
    return x - TWO_PI * np.floor(x / TWO_PI)


@dataclass(frozen=True)
class GridMap:
    """An occupancy grid to cast into.

    occupied     (H, W) bool; row 0 holds the lowest y, column 0 the lowest x (as graph.occupancy)
    origin_xy    (2,) map-frame position of the lower-left corner of cell (0, 0), m
    resolution_m side of a square cell, m
    min_step     smallest march step, in cells; steps near obstacles, so the most a ray can cut
                 across the corner of an occupied cell unseen
    """

    occupied: np.ndarray
    origin_xy: np.ndarray
    resolution_m: float
    min_step: float = 0.5
    _free_cells: np.ndarray = field(init=False, repr=False)     # empty radius around each cell, in cells

    def __post_init__(self):
        occ = np.asarray(self.occupied, dtype=bool)
        if occ.ndim != 2 or min(occ.shape) < 1:
            raise FrontendError(f"occupied must be a non-empty (H, W) array, got shape {np.shape(self.occupied)}")
        origin = np.asarray(self.origin_xy, dtype=float).reshape(-1)
        if origin.shape != (2,) or not (self.resolution_m > 0):
            raise FrontendError(f"need origin_xy (2,) and resolution_m > 0, got {self.origin_xy!r}, {self.resolution_m!r}")
        if not (0 < self.min_step <= 1):
            raise FrontendError(f"min_step must be in (0, 1] cells, got {self.min_step!r}")
        object.__setattr__(self, "occupied", occ)
        object.__setattr__(self, "origin_xy", origin)
        if occ.any():
            # Empty radius around each cell: from any point of the cell to any occupied square,
            # at least (centre-to-centre distance - sqrt 2) cells
            edt = distance_transform_edt(~occ)
            free = np.maximum(edt - math.sqrt(2.0), 0.0) * self.resolution_m
        else:
            free = np.full(occ.shape, np.inf)
        object.__setattr__(self, "_free_cells", free.astype(np.float32) / self.resolution_m)

    @staticmethod
    def from_probability(probability, origin_xy, resolution_m: float, threshold: float = 0.5,
                         min_step: float = 0.5) -> "GridMap":
        """Cells with occupancy probability above ``threshold`` are obstacles; unknown (0.5) is free by default."""
        return GridMap(np.asarray(probability) > threshold, origin_xy, resolution_m, min_step)

    def cast(self, poses, angles_rad, max_range_m: float) -> MapScans:
        """Map-scans from poses (3,) or (k, 3) (x m, y m, θ rad, map frame), beams at ``angles_rad`` (n,) laser frame."""
        p, single = _poses_array(poses)
        angles = np.asarray(angles_rad, dtype=float).reshape(-1)
        k, n = p.shape[0], angles.size
        res = self.resolution_m
        h, w = self.occupied.shape
        phi = (p[:, 2:3] + angles[None]).ravel()
        dx, dy = np.cos(phi), np.sin(phi)
        # Ray origins in cell units
        ox = np.repeat((p[:, 0] - self.origin_xy[0]) / res, n)
        oy = np.repeat((p[:, 1] - self.origin_xy[1]) / res, n)
        result = np.empty(k * n)
        _cast_rays(ox, oy, dx, dy, float(w), float(h), max_range_m / res, self.occupied, self._free_cells,
                   np.float32(self.min_step), result)
        return _finish(result * res, max_range_m, (k, n), single)


@njit(cache=True, nogil=True)
def _slab_1(ox, oy, dx, dy, x0, x1, y0, y1):
    """Entry and exit distances of the ray o + t d through the box [x0, x1] × [y0, y1] (slab method);
    a ray parallel to a slab is inside it everywhere or nowhere."""
    inv_x = 1.0 / dx if abs(dx) > 1e-15 else np.inf
    inv_y = 1.0 / dy if abs(dy) > 1e-15 else np.inf
    ax, bx = (x0 - ox) * inv_x, (x1 - ox) * inv_x
    ay, by = (y0 - oy) * inv_y, (y1 - oy) * inv_y
    ax = -np.inf if math.isnan(ax) else ax
    bx = np.inf if math.isnan(bx) else bx
    ay = -np.inf if math.isnan(ay) else ay
    by = np.inf if math.isnan(by) else by
    return max(min(ax, bx), min(ay, by)), min(max(ax, bx), max(ay, by))


@njit(cache=True, nogil=True)
def _cast_rays(ox, oy, dx, dy, w, h, reach, occupied, free, min_step, result):
    """Distance (cells) along each ray o + t d to where it enters the first occupied cell, inf if none
    within ``reach``: into ``result``. A ray from outside the grid starts where it enters it; each
    step jumps the empty radius ``free`` around the current cell (at least ``min_step``)."""
    for r in range(ox.shape[0]):
        t_lo, t_hi = _slab_1(ox[r], oy[r], dx[r], dy[r], 0.0, w, 0.0, h)
        t_hi = min(t_hi, reach)
        t = t_lo + 1e-9 if t_lo > 0.0 else 0.0
        t_prev = t
        result[r] = np.inf
        while t <= t_hi:
            cx = math.floor(ox[r] + t * dx[r])
            cy = math.floor(oy[r] + t * dy[r])
            if cx < 0 or cx >= w or cy < 0 or cy >= h:
                break
            i, j = np.int64(cy), np.int64(cx)
            if occupied[i, j]:
                t_in, _ = _slab_1(ox[r], oy[r], dx[r], dy[r], cx, cx + 1.0, cy, cy + 1.0)
                result[r] = min(max(t_in, t_prev), t)     # where the ray enters the struck cell
                break
            t_prev = t
            t += max(free[i, j], min_step)
