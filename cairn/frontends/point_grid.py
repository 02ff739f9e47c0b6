"""Nearest-neighbour search in a 2D point set by bucketing into square cells.

A local map is queried a few thousand times per scan match (every source point, every ICP
iteration) within a small radius, and rebuilt at every keyframe. A uniform grid of cells in
compressed-row form does both cheaply: the build is one sort, a query looks at the cells
within its radius only. ``nearest`` is compiled (numba), so the matchers that call it per
point stay in compiled code too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

# Cell side, m: about twice a laser's point spacing at a few metres, so the nearest point of a
# query on a wall is found in its own cell or the ring around it
DEFAULT_CELL_M = 0.1
# Largest grid side, in cells: a local map spread over a huge area gets coarser cells instead
MAX_SIDE_CELLS = 512


@dataclass(frozen=True)
class PointGrid:
    """Points (m, 2) bucketed by cell: cell c holds ``order[starts[c]:starts[c + 1]]``.

    origin (2,) corner of cell (0, 0), m; cell_m the side, m; width / height in cells; a cell
    (cx, cy) has the flat index ``cy * width + cx``.
    """

    points: np.ndarray
    origin: np.ndarray
    cell_m: float
    width: int
    height: int
    starts: np.ndarray      # (width * height + 1,) int32
    order: np.ndarray       # (m,) int32, point indices sorted by cell

    @classmethod
    def build(cls, points: np.ndarray, cell_m: float = DEFAULT_CELL_M) -> PointGrid:
        """Grid over points (m, 2), m."""
        pts = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
        if pts.shape[0] == 0:
            return cls(pts, np.zeros(2), cell_m, 1, 1, np.zeros(2, np.int32), np.zeros(0, np.int32))
        lo_x, lo_y, cell_m, width, height, starts, order = _build(pts, float(cell_m), MAX_SIDE_CELLS)
        return cls(pts, np.array([lo_x, lo_y]), cell_m, width, height, starts, order)

    def query(self, queries: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(distance (n,), index (n,)) of each query's nearest point within ``radius_m``; (inf, -1) if none."""
        q = np.ascontiguousarray(queries, dtype=float).reshape(-1, 2)
        dist = np.empty(q.shape[0])
        idx = np.empty(q.shape[0], np.int64)
        _query_all(q, self.points, self.origin[0], self.origin[1], self.cell_m, self.width, self.height,
                   self.starts, self.order, radius_m, dist, idx)
        return dist, idx


@njit(cache=True, nogil=True)
def nearest(qx, qy, points, ox, oy, cell_m, width, height, starts, order, radius_m):
    """Index of the point nearest to (qx, qy) within ``radius_m`` (ties: the lowest index), and
    its squared distance; (-1, inf) when there is none.

    Rings of cells around the query's are searched outwards; once the best distance found is
    no more than the distance every point of the next ring is at least away, the search stops.
    """
    best, best_d2 = -1, math.inf
    if not (math.isfinite(qx) and math.isfinite(qy)):
        return best, best_d2
    fx, fy = (qx - ox) / cell_m, (qy - oy) / cell_m
    rings = int(math.ceil(radius_m / cell_m))
    if fx < -rings - 1 or fy < -rings - 1 or fx > width + rings or fy > height + rings:
        return best, best_d2
    cx, cy = int(math.floor(fx)), int(math.floor(fy))
    r2 = radius_m * radius_m
    for ring in range(rings + 1):
        y0, y1 = cy - ring, cy + ring
        for gy in range(max(y0, 0), min(y1, height - 1) + 1):
            row = gy * width
            edge = gy == y0 or gy == y1
            step = 1 if edge else 2 * ring       # inside rows: only the ring's two end cells
            gx = cx - ring
            while gx <= cx + ring:
                if 0 <= gx < width:
                    c = row + gx
                    for k in range(starts[c], starts[c + 1]):
                        i = order[k]
                        dx, dy = points[i, 0] - qx, points[i, 1] - qy
                        d2 = dx * dx + dy * dy
                        if d2 <= r2 and (d2 < best_d2 or (d2 == best_d2 and i < best)):
                            best, best_d2 = i, d2
                if step == 0:
                    break
                gx += step
        # every point of ring + 1 lies at least ring cells away
        reach = ring * cell_m
        if best >= 0 and best_d2 <= reach * reach:
            break
    return best, best_d2


@njit(cache=True, nogil=True)
def _build(points, cell_m, max_side):
    """The grid of points (m >= 1, 2): (origin x, y, cell side, width, height, starts, order)."""
    lo_x, lo_y, hi_x, hi_y = points[0, 0], points[0, 1], points[0, 0], points[0, 1]
    for i in range(1, points.shape[0]):
        lo_x, hi_x = min(lo_x, points[i, 0]), max(hi_x, points[i, 0])
        lo_y, hi_y = min(lo_y, points[i, 1]), max(hi_y, points[i, 1])
    cell_m = max(cell_m, max(hi_x - lo_x, hi_y - lo_y) / (max_side - 1))
    width = int(math.floor((hi_x - lo_x) / cell_m)) + 1
    height = int(math.floor((hi_y - lo_y) / cell_m)) + 1
    starts = np.zeros(width * height + 1, np.int32)
    order = np.empty(points.shape[0], np.int32)
    _bucket(points, lo_x, lo_y, cell_m, width, height, starts, order)
    return lo_x, lo_y, cell_m, width, height, starts, order


@njit(cache=True, nogil=True)
def _bucket(points, ox, oy, cell_m, width, height, starts, order):
    """Counting sort of the points by cell: fills starts (cells + 1,) and order (m,)."""
    m = points.shape[0]
    keys = np.empty(m, np.int64)
    for i in range(m):
        cx = min(int(math.floor((points[i, 0] - ox) / cell_m)), width - 1)
        cy = min(int(math.floor((points[i, 1] - oy) / cell_m)), height - 1)
        keys[i] = cy * width + cx
        starts[keys[i] + 1] += 1
    for c in range(width * height):
        starts[c + 1] += starts[c]
    fill = starts[:-1].copy()
    for i in range(m):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1


@njit(cache=True, nogil=True)
def _query_all(q, points, ox, oy, cell_m, width, height, starts, order, radius_m, dist, idx):
    for n in range(q.shape[0]):
        i, d2 = nearest(q[n, 0], q[n, 1], points, ox, oy, cell_m, width, height, starts, order, radius_m)
        idx[n] = i
        dist[n] = math.sqrt(d2) if i >= 0 else math.inf
