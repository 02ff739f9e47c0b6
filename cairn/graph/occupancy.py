"""Log-odds occupancy grid from laser scans at known poses (seed 002 §3.4).

Every beam is traced from the laser origin to its end point: the cells it
crosses are observed free (log-odds -= log_odds_miss), the end cell occupied
(+= log_odds_hit), each cell at most once per scan, hit taking precedence over
free; after each scan the touched cells are clamped to [log_odds_min,
log_odds_max] (seed 002 §3.4.2) and the probability is the logistic sigmoid of
the log-odds (§3.4.1, uniform prior: λ₀ = 0).

Tracing is vectorised per scan: each ray is sampled once per cell along its
major axis (a DDA walk, the same 8-connected cells Bresenham's algorithm
visits), all rays of a scan at once.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cairn.frontends.pose2d import compose
from cairn.graph.config import MapConfig
from cairn.graph.errors import GraphError
from cairn.graph.snapshot import Snapshot

log = logging.getLogger(__name__)

MARGIN_CELLS = 5            # unknown border around everything observed
EMPTY_HALF_SIZE_CELLS = 10  # half side of the grid built from no observation
MAX_CELLS = 200_000_000     # refuse larger grids (800 MB of float32); keeps int32 indices safe


class OccupancyError(GraphError):
    """An occupancy grid cannot be built from what was given."""


@dataclass(frozen=True)
class OccupancyGrid:
    """A log-odds occupancy grid in the map frame.

    log_odds     (H, W) float32; row 0 holds the lowest y, column 0 the lowest x;
                 0 means unknown (p = 0.5), > 0 occupied, < 0 free
    origin_xy    (2,) map-frame position of the lower-left corner of cell (0, 0), m
    resolution_m side of a square cell, m
    """

    log_odds: np.ndarray
    origin_xy: np.ndarray
    resolution_m: float

    def __post_init__(self):
        lo = np.asarray(self.log_odds, dtype=np.float32)
        if lo.ndim != 2 or min(lo.shape) < 1:
            raise OccupancyError(f"log_odds must be a non-empty (H, W) array, got shape {lo.shape}")
        origin = np.asarray(self.origin_xy, dtype=float).reshape(-1)
        if origin.shape != (2,) or not np.all(np.isfinite(origin)):
            raise OccupancyError(f"origin_xy must be 2 finite numbers, got {self.origin_xy!r}")
        if not (np.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise OccupancyError(f"resolution_m must be > 0, got {self.resolution_m!r}")
        object.__setattr__(self, "log_odds", lo)
        # a multiple of the resolution; rounding keeps 0.05 * k from printing as -20.200000000000003
        object.__setattr__(self, "origin_xy", np.round(origin, 9))
        object.__setattr__(self, "resolution_m", float(self.resolution_m))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) cells: rows along y, columns along x."""
        return self.log_odds.shape

    @property
    def size_m(self) -> np.ndarray:
        """(2,) extent along x and y, m."""
        return np.array([self.shape[1], self.shape[0]]) * self.resolution_m

    def probability(self) -> np.ndarray:
        """(H, W) float32 occupancy probability, the sigmoid of the log-odds (seed 002 §3.4.2)."""
        return (1.0 / (1.0 + np.exp(-self.log_odds))).astype(np.float32)

    def world_to_cell(self, xy) -> np.ndarray:
        """Cells (n, 2) int as (row, col) of map-frame points xy (n, 2) m; may lie outside the grid."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        col_row = np.floor((xy - self.origin_xy) / self.resolution_m).astype(np.int64)
        return col_row[:, ::-1]

    def cell_to_world(self, cells) -> np.ndarray:
        """Map-frame centres (n, 2) m of cells (n, 2) given as (row, col)."""
        cells = np.asarray(cells, dtype=float).reshape(-1, 2)
        return self.origin_xy + (cells[:, ::-1] + 0.5) * self.resolution_m

    def contains(self, cells) -> np.ndarray:
        """Mask (n,) of (row, col) cells inside the grid."""
        cells = np.asarray(cells).reshape(-1, 2)
        h, w = self.shape
        return (cells[:, 0] >= 0) & (cells[:, 0] < h) & (cells[:, 1] >= 0) & (cells[:, 1] < w)

    @staticmethod
    def unknown(origin_xy, shape: tuple[int, int], resolution_m: float) -> "OccupancyGrid":
        """An all-unknown grid of ``shape`` (H, W) cells."""
        return OccupancyGrid(np.zeros(shape, np.float32), np.asarray(origin_xy, float), resolution_m)


def build_occupancy_grid(laser_poses_map, points_laser: Sequence[np.ndarray],
                         resolution_m: float, cfg: MapConfig) -> OccupancyGrid:
    """Occupancy grid from k scans at known laser poses.

    laser_poses_map (k, 3) laser poses in the map frame (x m, y m, theta rad)
    points_laser    k arrays (m_i, 2), beam end points in each laser frame, m
    resolution_m    cell side, m
    Beams longer than ``cfg.max_range_m`` are traced free up to that range, with no hit.
    The grid spans every origin and (clipped) end point plus a margin of unknown cells.
    """
    poses = np.asarray(laser_poses_map, dtype=float).reshape(-1, 3)
    if len(points_laser) != poses.shape[0]:
        raise OccupancyError(f"{poses.shape[0]} laser poses but {len(points_laser)} point sets")
    if not (np.isfinite(resolution_m) and resolution_m > 0):
        raise OccupancyError(f"resolution_m must be > 0, got {resolution_m!r}")

    # Beam end points in the map frame; over-long beams clipped to max range
    origins, ends, hits = [], [], []
    for pose, pts in zip(poses, points_laser):
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        range_m = np.hypot(pts[:, 0], pts[:, 1])
        hit = range_m <= cfg.max_range_m
        scale = np.where(hit, 1.0, cfg.max_range_m / np.maximum(range_m, 1e-12))
        pts = pts * scale[:, None]
        c, s = np.cos(pose[2]), np.sin(pose[2])
        ends.append(np.column_stack([pose[0] + c * pts[:, 0] - s * pts[:, 1],
                                     pose[1] + s * pts[:, 0] + c * pts[:, 1]]))
        origins.append(pose[:2])
        hits.append(hit)

    grid = _empty_grid_around(origins, ends, resolution_m)
    h, w = grid.shape
    log_odds = grid.log_odds.reshape(-1)  # a view: updates land in the grid
    steps = np.arange(1, dtype=np.float32)
    n_beams = 0
    for origin, end, hit in zip(origins, ends, hits):
        if end.shape[0] == 0:
            continue
        # Continuous cell coordinates (col, row); all >= MARGIN_CELLS by construction
        o = ((origin - grid.origin_xy) / resolution_m).astype(np.float32)
        e = ((end - grid.origin_xy) / resolution_m).astype(np.float32)
        free, hit_cells, steps = _trace_scan(o, e, hit, w, steps)
        _apply_scan(log_odds, free, hit_cells, cfg)
        n_beams += end.shape[0]
    log.debug("occupancy grid %dx%d at %.3f m from %d scans, %d beams", h, w, resolution_m,
              len(ends), n_beams)
    return grid


def occupancy_from_snapshot(snapshot: Snapshot, resolution_m: float, cfg: MapConfig) -> OccupancyGrid:
    """Occupancy grid of a snapshot's keyframes: laser pose = keyframe base pose ∘ base2laser."""
    base_poses = np.asarray(snapshot.keyframe_poses, dtype=float).reshape(-1, 3)
    laser_poses = compose(base_poses, np.broadcast_to(snapshot.base2laser, base_poses.shape))
    return build_occupancy_grid(laser_poses.reshape(-1, 3), snapshot.keyframe_points, resolution_m, cfg)


def _empty_grid_around(origins, ends, resolution_m: float) -> OccupancyGrid:
    """All-unknown grid covering all points plus a margin, its origin on a multiple of the resolution."""
    pts = [np.asarray(o, float).reshape(-1, 2) for o in origins] + list(ends)
    pts = np.concatenate(pts) if pts else np.zeros((0, 2))
    if pts.shape[0] == 0:
        half = EMPTY_HALF_SIZE_CELLS
        return OccupancyGrid.unknown(np.full(2, -half * resolution_m), (2 * half, 2 * half), resolution_m)
    lo = np.floor(pts.min(axis=0) / resolution_m) - MARGIN_CELLS
    hi = np.floor(pts.max(axis=0) / resolution_m) + MARGIN_CELLS + 1
    w, h = (hi - lo).astype(np.int64)
    if h * w > MAX_CELLS:
        raise OccupancyError(f"grid of {h}x{w} cells at {resolution_m} m is too large "
                             f"(points span {pts.min(axis=0)} to {pts.max(axis=0)} m)")
    return OccupancyGrid.unknown(lo * resolution_m, (int(h), int(w)), resolution_m)


def _trace_scan(origin_cr, ends_cr, hit, width: int, steps: np.ndarray):
    """Linear cell indices of one scan's rays.

    origin_cr (2,) and ends_cr (m, 2): continuous (col, row) cell coordinates, float32
    hit       (m,) bool: the beam returned (its end cell is occupied, else free)
    Returns free (n,) and hit (h,) int32 linear indices (row * width + col), duplicates
    allowed, and the (possibly grown) cache of step numbers 0, 1, 2, ...
    """
    delta = ends_cr - origin_cr
    # One sample per cell along each ray's major axis (DDA): n_i samples k = 0..n_i-1
    n = np.maximum(np.ceil(np.abs(delta).max(axis=1)), 1.0).astype(np.int64)
    k_max = int(n.max())
    if steps.size < k_max:
        steps = np.arange(max(k_max, 2 * steps.size), dtype=np.float32)
    k = steps[:k_max]
    step = delta / n[:, None].astype(np.float32)
    # Rays padded to the longest one, longest first so each step's live rays are a prefix
    order = np.argsort(-n, kind="stable")
    n_sorted, step = n[order], step[order]
    # Split rays into chunks of similar length to bound the padding waste
    free_parts = []
    for lo_i, hi_i in _length_chunks(n_sorted):
        kk = k[: n_sorted[lo_i]]
        col = (origin_cr[0] + step[lo_i:hi_i, 0:1] * kk).astype(np.int32)
        row = (origin_cr[1] + step[lo_i:hi_i, 1:2] * kk).astype(np.int32)
        lin = row * np.int32(width) + col
        live = kk < n_sorted[lo_i:hi_i, None]
        free_parts.append(lin[live])
    end_lin = ends_cr[:, 1].astype(np.int32) * np.int32(width) + ends_cr[:, 0].astype(np.int32)
    free_parts.append(end_lin[~hit])  # no return within max range: the last cell is free too
    return np.concatenate(free_parts), end_lin[hit], steps


def _length_chunks(n_sorted: np.ndarray, waste: float = 0.5):
    """(start, stop) chunks of rays sorted by decreasing length, each at most ``1/waste`` padded."""
    chunks, start, m = [], 0, n_sorted.size
    while start < m:
        # Rays in this chunk are at least waste * the chunk's longest
        stop = int(np.searchsorted(-n_sorted, -waste * n_sorted[start], side="right"))
        stop = max(stop, start + 1)
        chunks.append((start, stop))
        start = stop
    return chunks


def _apply_scan(log_odds: np.ndarray, free: np.ndarray, hit: np.ndarray, cfg: MapConfig) -> None:
    """One scan's inverse-sensor-model update, in place on the flat grid (seed 002 §3.4.2).

    Gather, update, scatter: a cell listed twice gets the same new value twice, so each
    touched cell changes once per scan. Hit cells are updated from their value before
    the free pass, so a cell both crossed and hit in this scan counts as hit only.
    """
    before_hit = log_odds[hit]
    log_odds[free] = np.maximum(log_odds[free] - np.float32(cfg.log_odds_miss),
                                np.float32(cfg.log_odds_min))
    log_odds[hit] = np.minimum(before_hit + np.float32(cfg.log_odds_hit), np.float32(cfg.log_odds_max))
