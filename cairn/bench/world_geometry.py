"""The exact geometry of a simulated world: wall segments (some of them glass) and circles.

A world's geometry is its truth: scans are ray-cast against it (:func:`cast_rays`) and maps are
scored by how far their returns lie from it (:func:`nearest_primitive`). Pure numpy; no state.

    geometry = Geometry.build(segments=[[0, 0, 10, 0]], circles=[[5, 3, 0.3]])
    ranges = cast_rays(geometry, laser2map=[5, 1, 0.0], angles_rad=np.array([0.0, np.pi / 2]), max_range_m=30.0)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cairn.frontends.errors import CairnError


class GeometryError(CairnError):
    """A world's geometry cannot be built as given."""


@dataclass(frozen=True)
class GlassModel:
    """How a laser sees a glass pane: a return near normal incidence (the specular reflection off
    the pane), beyond it the beam goes through with probability ``pass_probability`` and returns
    from the pane otherwise."""

    specular_rad: float = math.radians(10.0)
    pass_probability: float = 0.85


@dataclass(frozen=True)
class Geometry:
    """Wall segments and circles in the map frame.

    segments (s, 4) x0, y0, x1, y1, m
    glass    (s,)   bool: the segment is a glass pane (see :class:`GlassModel`)
    circles  (c, 3) centre x, y and radius, m (pillars, trees, table legs)
    """

    segments: np.ndarray = field(repr=False)
    glass: np.ndarray = field(repr=False)
    circles: np.ndarray = field(repr=False)

    @staticmethod
    def build(segments=(), circles=(), glass_segments=()) -> Geometry:
        """Geometry from lists of opaque segments, circles and glass segments (each a 4- or 3-list)."""
        opaque = np.asarray(segments, float).reshape(-1, 4)
        glass = np.asarray(glass_segments, float).reshape(-1, 4)
        circles = np.asarray(circles, float).reshape(-1, 3)
        segs = np.concatenate([opaque, glass])
        if np.any(np.hypot(segs[:, 2] - segs[:, 0], segs[:, 3] - segs[:, 1]) < 1e-9):
            raise GeometryError("a segment has zero length")
        if np.any(circles[:, 2] <= 0):
            raise GeometryError(f"circle radii must be positive, got min {circles[:, 2].min()}")
        flags = np.concatenate([np.zeros(len(opaque), bool), np.ones(len(glass), bool)])
        return Geometry(segs, flags, circles)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 2) lower-left and upper-right corners of everything, m."""
        pts = [self.segments.reshape(-1, 2), self.circles[:, :2] - self.circles[:, 2:3],
               self.circles[:, :2] + self.circles[:, 2:3]]
        pts = np.concatenate(pts)
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    def outlines(self, circle_sides: int = 12) -> np.ndarray:
        """(n, 2, 2) segments drawing everything, circles as polygons: for map overlays."""
        segs = [self.segments.reshape(-1, 2, 2)]
        if len(self.circles):
            a = np.linspace(0.0, 2 * np.pi, circle_sides + 1)
            ring = np.stack([np.cos(a), np.sin(a)], axis=1)                          # (k + 1, 2)
            pts = self.circles[:, None, :2] + self.circles[:, None, 2:3] * ring[None]  # (c, k + 1, 2)
            segs.append(np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 2))
        return np.concatenate(segs)


# -- ray casting ------------------------------------------------------------------

def cast_rays(geometry: Geometry, laser2map, angles_rad: np.ndarray, max_range_m: float,
              rng: np.random.Generator | None = None, glass: GlassModel = GlassModel()) -> np.ndarray:
    """Distance (n,) m from the laser to the first surface along each beam; inf if none within max range.

    laser2map (3,) laser pose in the map frame; angles_rad (n,) beams, laser frame. Glass panes are
    opaque without ``rng``; with it, each beam crossing a pane away from normal incidence goes
    through with ``glass.pass_probability`` (then meets what lies behind).
    """
    px, py, th = (float(v) for v in laser2map)
    angles_rad = np.asarray(angles_rad, float)
    d = np.stack([np.cos(th + angles_rad), np.sin(th + angles_rad)], axis=1)       # (n, 2)
    best = np.full(angles_rad.shape[0], np.inf)
    segs = geometry.segments
    if len(segs):
        a, e = segs[:, :2], segs[:, 2:] - segs[:, :2]                               # (s, 2)
        # Solve p + t d = a + u e for every beam/segment pair with 2D cross products
        w = a - np.array([px, py])
        denom = d[:, 0:1] * e[:, 1] - d[:, 1:2] * e[:, 0]                           # (n, s)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / denom
            u = (w[:, 0] * d[:, 1:2] - w[:, 1] * d[:, 0:1]) / denom
        ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
        if rng is not None and geometry.glass.any():
            g = np.flatnonzero(geometry.glass)
            # |d × e| / |e| is the cosine of the incidence angle (beam against the pane's normal)
            cos_incidence = np.abs(denom[:, g]) / np.hypot(e[g, 0], e[g, 1])
            through = (cos_incidence < math.cos(glass.specular_rad)) & \
                      (rng.random((angles_rad.shape[0], g.size)) < glass.pass_probability)
            ok[:, g] &= ~through
        best = np.where(ok, t, np.inf).min(axis=1)
    circles = geometry.circles
    if len(circles):
        # |p + t d - c|² = r²  ->  t² + 2 b t + (|w|² - r²) = 0 with w = p - c, b = d·w (d unit)
        w = np.array([px, py]) - circles[:, :2]                                     # (c, 2)
        b = d @ w.T                                                                 # (n, c)
        cc = (w * w).sum(axis=1) - circles[:, 2] ** 2
        disc = b * b - cc
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(disc)
        t = np.where((disc >= 0.0) & (t > 1e-9), t, np.inf)
        best = np.minimum(best, t.min(axis=1))
    return np.where(best <= max_range_m, best, np.inf)


# -- distance to the truth ---------------------------------------------------------

def _segment_distance(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distance (..., ) from points (..., 2) to segments (..., 4), broadcast together."""
    a, e = segs[..., :2], segs[..., 2:] - segs[..., :2]
    rel = points - a
    u = np.clip((rel * e).sum(-1) / np.maximum((e * e).sum(-1), 1e-18), 0.0, 1.0)
    return np.linalg.norm(rel - u[..., None] * e, axis=-1)


def _circle_distance(points: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Distance (...,) from points (..., 2) to circles' circumferences (..., 3), broadcast together."""
    return np.abs(np.linalg.norm(points - circles[..., :2], axis=-1) - circles[..., 2])


def _primitive_distance(points: np.ndarray, geometry: Geometry, index: np.ndarray) -> np.ndarray:
    """Distance (n, k) from points (n, 2) to primitives ``index`` (n, k): segments first, then
    circles (index - s); index -1 is no primitive (inf)."""
    s = len(geometry.segments)
    segs = geometry.segments if s else np.zeros((1, 4))
    circles = geometry.circles if len(geometry.circles) else np.zeros((1, 3))
    p = points[:, None, :]
    is_seg = (index >= 0) & (index < s)
    d_seg = _segment_distance(p, segs[np.clip(index, 0, len(segs) - 1)])
    d_circ = _circle_distance(p, circles[np.clip(index - s, 0, len(circles) - 1)])
    return np.where(index < 0, np.inf, np.where(is_seg, d_seg, d_circ))


def _all_distances(points: np.ndarray, geometry: Geometry) -> np.ndarray:
    """Distance (n, s + c) from points (n, 2) to every segment, then every circle."""
    p = points[:, None, :]
    return np.concatenate([_segment_distance(p, geometry.segments[None]),
                           _circle_distance(p, geometry.circles[None])], axis=1)


def nearest_primitive(geometry: Geometry, points, cell_m: float = 1.0,
                      chunk: int = 16384) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance (n,) m from each point (n, 2) to the nearest segment or circle, and its index
    (segments 0..s-1, then circles s..s+c-1).

    A grid of ``cell_m`` cells keeps, per cell, the primitives that can be nearest to any point in
    it: with c the cell's centre, h its half-diagonal and D the distance from c to the nearest
    primitive, a point of the cell is within D + h of that primitive, and any primitive further
    than D + 2h from c is further than D + h from every point of the cell.
    """
    pts = np.asarray(points, float).reshape(-1, 2)
    n_prim = len(geometry.segments) + len(geometry.circles)
    if n_prim == 0:
        raise GeometryError("the geometry is empty")
    if not len(pts):
        return np.zeros(0), np.zeros(0, np.int64)
    lo = np.minimum(pts.min(axis=0), geometry.bounds[0]) - cell_m
    hi = np.maximum(pts.max(axis=0), geometry.bounds[1]) + cell_m
    shape = np.ceil((hi - lo) / cell_m).astype(int)
    cx, cy = np.meshgrid(lo[0] + cell_m * (np.arange(shape[0]) + 0.5), lo[1] + cell_m * (np.arange(shape[1]) + 0.5),
                         indexing="ij")
    centres = np.column_stack([cx.ravel(), cy.ravel()])                          # (m, 2), row = ix * ny + iy
    d_centres = np.concatenate([_all_distances(centres[i:i + 1024], geometry) for i in range(0, len(centres), 1024)])
    keep = d_centres <= d_centres.min(axis=1, keepdims=True) + 2 * (math.sqrt(0.5) * cell_m) + 1e-9
    k = int(keep.sum(axis=1).max())
    # Candidate table (m, k): each cell's primitives first, padded with -1
    order = np.argsort(~keep, axis=1, kind="stable")[:, :k]
    candidates = np.where(np.take_along_axis(keep, order, axis=1), order, -1)
    cell = np.floor((pts - lo) / cell_m).astype(int)
    cell_row = np.clip(cell[:, 0], 0, shape[0] - 1) * shape[1] + np.clip(cell[:, 1], 0, shape[1] - 1)
    dist, index = np.empty(len(pts)), np.empty(len(pts), np.int64)
    for i in range(0, len(pts), chunk):
        cand = candidates[cell_row[i:i + chunk]]
        d = _primitive_distance(pts[i:i + chunk], geometry, cand)
        j = d.argmin(axis=1)
        dist[i:i + chunk] = d[np.arange(len(j)), j]
        index[i:i + chunk] = cand[np.arange(len(j)), j]
    return dist, index


def distance_to_geometry(geometry: Geometry, points) -> np.ndarray:
    """Exact distance (n,) m from points (n, 2) to the nearest segment or circle."""
    return nearest_primitive(geometry, points)[0]


__all__ = ["Geometry", "GeometryError", "GlassModel", "cast_rays", "distance_to_geometry", "nearest_primitive"]
