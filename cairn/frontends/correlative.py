"""Correlative scan matching: exhaustive search of a pose window on a likelihood grid.

Used where ICP's basin is too small -- verifying loop closures after a long
drift. The reference points are rasterised into a grid whose cells hold
``exp(-d^2 / 2 sigma^2)`` of the distance d to the nearest reference point;
a candidate pose scores the mean likelihood under the transformed source
points. The search is coarse-to-fine: a max-pooled coarse grid picks the
best few (theta, x, y) cells, the fine grid refines them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

# The likelihood is cut to 0 beyond this many sigmas (exp(-0.5 * 4.5**2) = 4e-5)
TRUNCATION_SIGMAS = 4.5
# A grid holds at most this many cells (a byte each); a wider map gets coarser cells
MAX_CELLS = 2 ** 21
# The likelihood is kept in a byte: this many steps over [0, 1]
LEVELS = 255


@dataclass(frozen=True)
class LikelihoodGrid:
    values: np.ndarray      # (H, W) uint8: the likelihood in [0, 1] in LEVELS steps, row = y
    origin_xy: np.ndarray   # (2,) position of cell (0, 0)'s corner, m
    resolution_m: float

    def lookup(self, cells: np.ndarray) -> np.ndarray:
        """Likelihood at integer cells (..., 2) as (col, row); 0 outside."""
        h, w = self.values.shape
        cx, cy = cells[..., 0], cells[..., 1]
        inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        out = np.zeros(cells.shape[:-1], dtype=np.float32)
        out[inside] = self.values[cy[inside], cx[inside]] / np.float32(LEVELS)
        return out


def build_likelihood_grid(points: np.ndarray, resolution_m: float = 0.05, sigma_m: float = 0.1,
                          margin_m: float = 2.0, max_cells: int = MAX_CELLS) -> LikelihoodGrid:
    """Likelihood field of reference points (m, 2), m: each cell holds exp(-d² / 2σ²) of its
    distance d to the nearest cell holding a point (0 beyond TRUNCATION_SIGMAS σ, and on the border).

    A map spread so wide that the grid would pass ``max_cells`` gets coarser cells (and σ at
    least one cell) instead: the grid's memory is bounded whatever the map."""
    lo = points.min(axis=0) - margin_m
    hi = points.max(axis=0) + margin_m
    area = float(np.prod((hi - lo) / resolution_m + 1.0))
    if area > max_cells:
        resolution_m *= math.sqrt(area / max_cells) * 1.01
        sigma_m = max(sigma_m, resolution_m)
    shape = np.ceil((hi - lo) / resolution_m).astype(int) + 1
    values = np.zeros((shape[1], shape[0]), dtype=np.uint8)
    cells = np.floor((points - lo) / resolution_m).astype(np.int64)
    reach = int(math.ceil(TRUNCATION_SIGMAS * sigma_m / resolution_m))
    offsets = np.arange(-reach, reach + 1)
    d2 = (offsets[:, None] ** 2 + offsets[None, :] ** 2) * resolution_m ** 2
    kernel = np.round(LEVELS * np.exp(-0.5 * d2 / sigma_m ** 2)).astype(np.uint8)
    kernel[d2 > (TRUNCATION_SIGMAS * sigma_m) ** 2] = 0
    _stamp_max(values, np.unique(cells[:, 1] * shape[0] + cells[:, 0]), shape[0], kernel)
    values[0, :] = values[-1, :] = values[:, 0] = values[:, -1] = 0
    return LikelihoodGrid(values, lo, resolution_m)


@njit(cache=True, nogil=True)
def _stamp_max(values, flat_cells, width, kernel):
    """values[cell + offset] = max(values[...], kernel[offset]) around each occupied cell."""
    h, w = values.shape
    reach = kernel.shape[0] // 2
    for c in flat_cells:
        cy, cx = c // width, c % width
        for dy in range(-reach, reach + 1):
            y = cy + dy
            if y < 0 or y >= h:
                continue
            for dx in range(-reach, reach + 1):
                x = cx + dx
                if 0 <= x < w:
                    v = kernel[dy + reach, dx + reach]
                    if v > values[y, x]:
                        values[y, x] = v


@dataclass(frozen=True)
class CorrelativeResult:
    pose: np.ndarray   # (3,) best ref2src
    score: float       # mean likelihood of the source points at the best pose, in [0, 1]
    runner_up: float   # best score at a pose away from the best (ambiguity)


def coarse_grid(grid: LikelihoodGrid, coarse_factor: int) -> np.ndarray:
    """Max-pooled likelihood values (same lattice), an upper bound of any pose within the pooling:
    each cell the largest value in the ``coarse_factor`` square centred on it (for an even size,
    the extra row and column on the lower side, as scipy.ndimage.maximum_filter places them), 0
    beyond the grid."""
    out = np.empty_like(grid.values)
    _max_pool(grid.values, int(coarse_factor), out)
    return out


@njit(cache=True, nogil=True)
def _max_pool(values, size, out):
    """Separable running maximum over a size x size window, rows then columns; outside counts 0."""
    h, w = values.shape
    lo = size // 2                      # cells before the centre (scipy's origin 0)
    hi = size - 1 - lo                  # cells after it
    rows = np.empty_like(values)
    for y in range(h):
        for x in range(w):
            m = values[y, x]
            for k in range(max(x - lo, 0), min(x + hi, w - 1) + 1):
                m = max(m, values[y, k])
            rows[y, x] = m
    for y in range(h):
        for x in range(w):
            m = rows[y, x]
            for k in range(max(y - lo, 0), min(y + hi, h - 1) + 1):
                m = max(m, rows[k, x])
            out[y, x] = m


def search(source: np.ndarray, grid: LikelihoodGrid, guess, window_xy_m: float, window_theta_rad: float,
           step_theta_rad: float = np.radians(1.0), coarse_factor: int = 4, max_points: int = 100,
           coarse: np.ndarray | None = None, top_k: int = 8,
           ambiguity_m: float = 1.0, ambiguity_rad: float = np.radians(10.0),
           heading_only: bool = False) -> CorrelativeResult:
    """Best pose of source points (n, 2) within guess ± window, on the grid's lattice.

    All rotations and coarse translations are scored in one vectorised gather.
    ``coarse`` may pass a precomputed ``coarse_grid(grid, coarse_factor)``.
    The runner-up is the best refined candidate at least ``ambiguity_m`` or
    ``ambiguity_rad`` away from the winner: a second, distinct explanation.

    ``heading_only``: only the winner's heading counts (a bare corridor, where every position
    along it -- and in a parallel corridor -- scores about the same). The coarse candidates are
    then the best per rotation, since otherwise the ridge of equal positions fills them, and the
    runner-up is the best candidate ``ambiguity_rad`` away in heading.
    """
    guess = np.asarray(guess, float)
    src = source[:: max(1, int(np.ceil(source.shape[0] / max_points)))]
    res = grid.resolution_m
    thetas = guess[2] + np.arange(-window_theta_rad, window_theta_rad + 1e-9, step_theta_rad)
    half = int(np.ceil(window_xy_m / res))
    # Coarse: max-pooled likelihood, so no fine optimum is missed
    if coarse is None:
        coarse = coarse_grid(grid, coarse_factor)
    steps = np.arange(-half, half + 1, coarse_factor)
    dx, dy = (a.ravel() for a in np.meshgrid(steps, steps, indexing="xy"))
    cx, cy = _cells(src, thetas, guess[:2], grid)                          # (T, n)
    scores = _window_scores(coarse, cx, cy, dx, dy)                        # (T, K)
    if heading_only:
        # The best offset of each rotation, best rotations first
        best_offset = scores.argmax(axis=1)
        rotations = np.argsort(scores[np.arange(scores.shape[0]), best_offset])[::-1][:top_k]
        order = np.ravel_multi_index((rotations, best_offset[rotations]), scores.shape)
    else:
        order = np.argsort(scores, axis=None)[::-1][:top_k]
    # Fine: full-resolution lattice around the best coarse cells, half-step rotations; all the
    # candidates in one gather: (candidate, rotation, offset)
    r = coarse_factor // 2
    fo = np.arange(-r, r + 1)
    fdx, fdy = (a.ravel() for a in np.meshgrid(fo, fo, indexing="xy"))
    t_i, k_i = np.unravel_index(order, scores.shape)
    ths = thetas[t_i][:, None] + np.array([-0.5, 0.0, 0.5]) * step_theta_rad          # (C, 3)
    fcx, fcy = _cells(src, ths.ravel(), guess[:2], grid)                              # (3C, n)
    ox, oy = dx[k_i][:, None] + fdx, dy[k_i][:, None] + fdy                            # (C, F)
    fine = _window_scores(grid.values, fcx, fcy, np.repeat(ox, 3, axis=0), np.repeat(oy, 3, axis=0))
    fine = fine.reshape(len(order), 3, -1)                                             # (C, 3, F)
    rows = np.arange(len(order))
    best = fine.reshape(len(order), -1).argmax(axis=1)
    a, b = np.unravel_index(best, fine.shape[1:])
    poses = np.column_stack([guess[0] + ox[rows, b] * res, guess[1] + oy[rows, b] * res, ths[rows, a]])
    results = sorted(zip(fine[rows, a, b].astype(float).tolist(), poses), key=lambda item: -item[0])
    top_score, top_pose = results[0]
    # Ambiguity: the best refined candidate clearly away from the winner
    runner = 0.0
    for s_, p_ in results[1:]:
        apart = not heading_only and np.hypot(*(p_[:2] - top_pose[:2])) > ambiguity_m
        if apart or abs(p_[2] - top_pose[2]) > ambiguity_rad:
            runner = s_
            break
    return CorrelativeResult(top_pose, top_score, runner)


def _cells(source: np.ndarray, thetas: np.ndarray, t: np.ndarray, grid: LikelihoodGrid):
    """Integer cells (T, n) of the source rotated by each theta and shifted by t."""
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    px = c * source[:, 0] - s * source[:, 1] + t[0]
    py = s * source[:, 0] + c * source[:, 1] + t[1]
    # clipped far outside the grid: such a cell scores 0 under every offset either way
    limit = 4.0 * max(grid.values.shape) + 1e6
    cx = np.floor(np.clip((px - grid.origin_xy[0]) / grid.resolution_m, -limit, limit)).astype(np.int64)
    cy = np.floor(np.clip((py - grid.origin_xy[1]) / grid.resolution_m, -limit, limit)).astype(np.int64)
    return cx, cy


def _window_scores(values: np.ndarray, cx: np.ndarray, cy: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Mean likelihood (R, K) of point cells (R, n) shifted by each offset; cells outside the grid count 0.

    dx, dy: offsets in cells, (K,) for every row or (R, K) one set per row.
    """
    rows = cx.shape[0]
    dx = np.ascontiguousarray(np.broadcast_to(dx, (rows, np.shape(dx)[-1])), dtype=np.int64)
    dy = np.ascontiguousarray(np.broadcast_to(dy, dx.shape), dtype=np.int64)
    out = np.empty(dx.shape, dtype=np.float32)
    _scores_kernel(values, np.ascontiguousarray(cx, dtype=np.int64), np.ascontiguousarray(cy, dtype=np.int64),
                   dx, dy, out)
    return out


@njit(cache=True, nogil=True)
def _scores_kernel(values, cx, cy, dx, dy, out):
    h, w = values.shape
    n = cx.shape[1]
    for r in range(cx.shape[0]):
        for k in range(dx.shape[1]):
            ox, oy = dx[r, k], dy[r, k]
            acc = 0
            for p in range(n):
                x, y = cx[r, p] + ox, cy[r, p] + oy
                if 0 <= x < w and 0 <= y < h:
                    acc += values[y, x]
            out[r, k] = acc / (n * LEVELS)
