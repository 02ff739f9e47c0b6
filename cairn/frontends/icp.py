"""Point-to-line and point-to-point ICP with kd-tree association and Censi covariance.

The matcher aligns *source* points (the new scan) to a *reference* point set
(the previous scan or a local map) carrying normals. Both are 2D, in metres.
The point-to-line loop runs compiled (numba): a scan match is a few hundred
microseconds, so a session keeps up with a lidar's full rate.
The estimated transform ``ref2src`` maps source points into the reference frame:
``p_ref = R(theta) q_src + t``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import Enum
from functools import cached_property

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from cairn.frontends.errors import DegenerateMatch
from cairn.frontends.point_grid import PointGrid, nearest
from cairn.frontends.pose2d import rotation

log = logging.getLogger(__name__)


class IcpMetric(str, Enum):
    point_to_line = "point_to_line"
    point_to_point = "point_to_point"


@dataclass(frozen=True)
class ReferenceCloud:
    """Points (m, 2) with unit normals (m, 2), a normal-quality mask, and a grid for nearest-neighbour search."""

    points: np.ndarray
    normals: np.ndarray
    planar: np.ndarray   # (m,) bool: the neighbourhood is line-like, the normal is trustworthy
    grid: PointGrid = field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "grid", PointGrid.build(self.points))

    @property
    def size(self) -> int:
        return int(self.points.shape[0])

    @cached_property
    def lines(self) -> np.ndarray:
        """(m + 1, 3) rows (n_x, n_y, n·p) of each point's line, plus a zero row for a kd-tree miss."""
        rows = np.zeros((self.size + 1, 3))
        rows[:-1, :2] = self.normals
        rows[:-1, 2] = np.einsum("ij,ij->i", self.normals, self.points)
        return rows


def build_reference(points: np.ndarray, neighbours: int = 6, max_radius_m: float = 0.5,
                    radius_per_range: float = 0.06) -> ReferenceCloud:
    """Reference cloud with PCA normals from the ``neighbours`` nearest points.

    points : ndarray (m, 2), reference frame (a sensor pose at its origin), m
    The neighbourhood radius grows with the distance from the origin, since
    beams fan out: ``max(max_radius_m, radius_per_range * range)``.
    """
    points = np.ascontiguousarray(points, dtype=float)
    tree = cKDTree(points)
    m = points.shape[0]
    k = min(neighbours, m)
    if k < 3:
        return ReferenceCloud(points, np.zeros_like(points), np.zeros(m, bool))
    radius = np.maximum(max_radius_m, radius_per_range * np.hypot(points[:, 0], points[:, 1]))
    dist, idx = tree.query(points, k=k, distance_upper_bound=float(radius.max()))
    valid = dist <= radius[:, None]
    idx = np.where(valid, idx, np.arange(m)[:, None])
    nb = points[idx]                                         # (m, k, 2)
    w = valid.astype(float)
    count = np.maximum(w.sum(axis=1), 1.0)                   # (m,)
    mean = (nb * w[..., None]).sum(axis=1) / count[:, None]
    d = (nb - mean[:, None, :]) * w[..., None]
    # 2x2 scatter per point, eigen-decomposed in closed form
    sxx = (d[..., 0] ** 2).sum(axis=1) / count
    syy = (d[..., 1] ** 2).sum(axis=1) / count
    sxy = (d[..., 0] * d[..., 1]).sum(axis=1) / count
    half_tr = 0.5 * (sxx + syy)
    root = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy ** 2, 0.0))
    lam_min, lam_max = half_tr - root, half_tr + root
    phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)            # direction of the largest spread
    normals = np.column_stack([-np.sin(phi), np.cos(phi)])
    # line-like when the spread across is small against the spread along
    planar = (count >= 3) & (lam_min <= 0.1 * np.maximum(lam_max, 1e-12))
    return ReferenceCloud(points, normals, planar)


def reference_from_oriented(points: np.ndarray, normals: np.ndarray, planar: np.ndarray) -> ReferenceCloud:
    """Reference cloud from points (m, 2) whose normals (m, 2) and line mask (m,) are already known."""
    points = np.ascontiguousarray(points, dtype=float)
    return ReferenceCloud(points, np.ascontiguousarray(normals, dtype=float), np.ascontiguousarray(planar, bool))


@dataclass(frozen=True)
class IcpResult:
    """ref2src (3,) transform, its covariance (3, 3) in (x, y, theta), and match figures."""

    pose: np.ndarray
    covariance: np.ndarray
    information: np.ndarray
    rmse_m: float            # RMS of inlier residuals
    quality: float           # seed 003 eq. 9: mean squared inlier residual, m^2 (lower is better)
    inlier_ratio: float      # inliers / source points
    inliers: int
    iterations: int
    converged: bool
    degenerate: bool         # the information has a near-null direction (corridor, single wall)


@dataclass(frozen=True)
class IcpParams:
    max_iterations: int = 40
    max_correspondence_m: float = 0.5
    min_correspondence_m: float = 0.1
    range_sigma_m: float = 0.02
    metric: IcpMetric = IcpMetric.point_to_line
    huber_m: float = 0.05
    tolerance_m: float = 5e-4
    tolerance_rad: float = 1e-4
    min_inliers: int = 20
    degenerate_ratio: float = 1e-3
    min_support: float = 0.0      # pairs needed along a direction for full information (0: off)
    # point-to-line only: pair a source point with a reference point only when their normals, both
    # towards the sensor that saw them (``scan_normals``), face the same way -- the same side of a
    # surface; the front of a thin structure never pairs with its back (``match``'s source_normals)
    oriented: bool = False


def _gate_schedule(params: IcpParams, it: int) -> float:
    """Association gate shrinking geometrically from max to min (seed 003: decreasing thresholds)."""
    frac = min(1.0, it / 8.0)
    return params.max_correspondence_m * (params.min_correspondence_m / params.max_correspondence_m) ** frac


def match(source: np.ndarray, reference: ReferenceCloud, initial_guess, params: IcpParams = IcpParams(),
          source_normals: np.ndarray | None = None) -> IcpResult:
    """Align source points (n, 2) to the reference cloud starting from ``initial_guess`` (3,).

    Gauss-Newton on robust (Huber) point-to-line or point-to-point residuals,
    with nearest-neighbour association through the reference's point grid.
    ``source_normals`` (n, 2), towards the sensor, are needed with ``params.oriented``.
    Raises DegenerateMatch when fewer than ``params.min_inliers`` pairs remain.
    """
    source = np.ascontiguousarray(source, dtype=float)
    x = np.array(initial_guess, dtype=float)
    if params.metric is IcpMetric.point_to_line:
        g = reference.grid
        normals = _source_normals(source, source_normals, params)
        status, count, it, converged = _icp_point_to_line(
            source, normals, params.oriented, g.points, reference.lines, reference.planar, g.origin[0], g.origin[1],
            g.cell_m, g.width, g.height, g.starts, g.order, x, params.max_iterations, params.max_correspondence_m,
            params.min_correspondence_m, params.huber_m, params.tolerance_m, params.tolerance_rad, params.min_inliers)
        if status == _TOO_FEW:
            raise DegenerateMatch(f"only {count} correspondences within "
                                  f"{_gate_schedule(params, it - 1):.2f} m")
        if status == _SINGULAR:
            raise DegenerateMatch("singular normal equations")
        return _finish_point_to_line(source, normals, reference, x, params, it, converged)
    converged = False
    it = 0
    for it in range(1, params.max_iterations + 1):
        gate = _gate_schedule(params, it - 1)
        # Associate
        c, s = np.cos(x[2]), np.sin(x[2])
        q = source @ np.array([[c, s], [-s, c]]) + x[:2]
        _, idx = reference.grid.query(q, gate)
        ok = idx >= 0
        n_ok = int(np.count_nonzero(ok))
        if n_ok < params.min_inliers:
            raise DegenerateMatch(f"only {n_ok} correspondences within {gate:.2f} m")
        # Linearise
        J, r = _point_residuals(q[ok], reference.points[idx[ok]], source[ok], x[2])
        w = _huber_weights(r, params.huber_m)
        # Solve the weighted normal equations
        Jw = J * w[:, None]
        step = -_solve_normal_equations(Jw.T @ J, Jw.T @ r)
        x += step
        x[2] = (x[2] + np.pi) % (2.0 * np.pi) - np.pi
        if (gate <= params.min_correspondence_m * 1.0001 and abs(step[2]) < params.tolerance_rad
                and step[0] * step[0] + step[1] * step[1] < params.tolerance_m ** 2):
            converged = True
            break
    return _finish_point_to_point(source, reference, x, params, it, converged)


_OK, _TOO_FEW, _SINGULAR = 0, 1, 2


_NO_NORMALS = np.zeros((1, 2))     # what the kernels get without ``oriented``: never read


def _source_normals(source: np.ndarray, normals: np.ndarray | None, params: IcpParams) -> np.ndarray:
    """The source normals the kernels read: the given ones with ``params.oriented``, else an unread stand-in."""
    if not params.oriented:
        return _NO_NORMALS
    if normals is None:
        raise ValueError("IcpParams.oriented needs the source normals")
    normals = np.ascontiguousarray(normals, dtype=float)
    if normals.shape != source.shape:
        raise ValueError(f"source normals {normals.shape} do not match the source points {source.shape}")
    return normals


@njit(cache=True, nogil=True)
def _same_side(src_normals, i, c, s, nx, ny) -> bool:
    """Source point i's normal, rotated by (c, s), faces the same way as the reference normal (nx, ny)."""
    mx = c * src_normals[i, 0] - s * src_normals[i, 1]
    my = s * src_normals[i, 0] + c * src_normals[i, 1]
    return mx * nx + my * ny > 0.0


@njit(cache=True, nogil=True)
def _icp_point_to_line(src, src_normals, oriented, points, lines, usable, ox, oy, cell_m, width, height, starts,
                       order, x, max_iterations, max_corr, min_corr, huber_m, tol_m, tol_rad, min_inliers):
    """Point-to-line Gauss-Newton from ``x`` (updated in place): per iteration associate every source
    point with its nearest line-like reference point within the shrinking gate (with ``oriented``,
    only if their normals face the same way), Huber-weight the residuals, solve the 3x3 normal
    equations. Returns (status, pairs, iterations, converged)."""
    n = src.shape[0]
    it = 0
    for it in range(1, max_iterations + 1):
        frac = min(1.0, (it - 1) / 8.0)
        gate = max_corr * (min_corr / max_corr) ** frac
        c, s = math.cos(x[2]), math.sin(x[2])
        h00 = h01 = h02 = h11 = h12 = h22 = g0 = g1 = g2 = 0.0
        pairs = 0
        for i in range(n):
            qx = c * src[i, 0] - s * src[i, 1] + x[0]
            qy = s * src[i, 0] + c * src[i, 1] + x[1]
            j, _ = nearest(qx, qy, points, ox, oy, cell_m, width, height, starts, order, gate)
            if j < 0 or not usable[j]:
                continue
            nx, ny = lines[j, 0], lines[j, 1]
            if oriented and not _same_side(src_normals, i, c, s, nx, ny):
                continue
            r = nx * qx + ny * qy - lines[j, 2]
            j2 = ny * (qx - x[0]) - nx * (qy - x[1])
            w = min(1.0, huber_m / max(abs(r), 1e-12))
            h00 += w * nx * nx
            h01 += w * nx * ny
            h02 += w * nx * j2
            h11 += w * ny * ny
            h12 += w * ny * j2
            h22 += w * j2 * j2
            g0 += w * nx * r
            g1 += w * ny * r
            g2 += w * j2 * r
            pairs += 1
        if pairs < min_inliers:
            return _TOO_FEW, pairs, it, False
        # Cofactor solve of the symmetric 3x3 system (a general solver costs more than the sums)
        a, b, cc, d, e, f = h00 + 1e-9, h01, h02, h11 + 1e-9, h12, h22 + 1e-9
        ca, cb, c3 = d * f - e * e, cc * e - b * f, b * e - cc * d
        det = a * ca + b * cb + cc * c3
        if not (det > 0.0) or not math.isfinite(det):
            return _SINGULAR, pairs, it, False
        cd, ce, cf = a * f - cc * cc, b * cc - a * e, a * d - b * b
        s0 = -(ca * g0 + cb * g1 + c3 * g2) / det
        s1 = -(cb * g0 + cd * g1 + ce * g2) / det
        s2 = -(c3 * g0 + ce * g1 + cf * g2) / det
        x[0] += s0
        x[1] += s1
        x[2] = (x[2] + s2 + math.pi) % (2.0 * math.pi) - math.pi
        if gate <= min_corr * 1.0001 and abs(s2) < tol_rad and s0 * s0 + s1 * s1 < tol_m * tol_m:
            return _OK, pairs, it, True
    return _OK, 0, it, False


@njit(cache=True, nogil=True)
def _final_point_to_line(src, src_normals, oriented, points, lines, planar, ox, oy, cell_m, width, height, starts,
                         order, x, gate, jtj, ata):
    """Pairs at the tightest gate: fills J^T J (3, 3) and A^T A (3, 3) of Censi's closed form (see
    :func:`censi_information`), returns (pairs, sum of squared residuals)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    pairs = 0
    sq = 0.0
    for i in range(src.shape[0]):
        sx, sy = src[i, 0], src[i, 1]
        qx = c * sx - s * sy + x[0]
        qy = s * sx + c * sy + x[1]
        j, _ = nearest(qx, qy, points, ox, oy, cell_m, width, height, starts, order, gate)
        if j < 0 or not planar[j]:
            continue
        nx, ny = lines[j, 0], lines[j, 1]
        if oriented and not _same_side(src_normals, i, c, s, nx, ny):
            continue
        r = nx * qx + ny * qy - lines[j, 2]
        jac = (nx, ny, ny * (qx - x[0]) - nx * (qy - x[1]))
        # sensitivity to the source range (along the beam) and to the reference point (along n)
        norm = max(math.sqrt(sx * sx + sy * sy), 1e-9)
        along = nx * (c * sx - s * sy) / norm + ny * (s * sx + c * sy) / norm
        a2 = along * along + 1.0
        for u in range(3):
            for v in range(3):
                jtj[u, v] += jac[u] * jac[v]
                ata[u, v] += a2 * jac[u] * jac[v]
        sq += r * r
        pairs += 1
    return pairs, sq


def _finish_point_to_line(source, normals, reference, x, params, iterations, converged) -> IcpResult:
    """Final association at the tightest gate; quality figures and Censi covariance."""
    g = reference.grid
    jtj, ata = np.zeros((3, 3)), np.zeros((3, 3))
    n_in, sq = _final_point_to_line(source, normals, params.oriented, g.points, reference.lines, reference.planar,
                                    g.origin[0], g.origin[1], g.cell_m, g.width, g.height, g.starts, g.order, x,
                                    params.min_correspondence_m, jtj, ata)
    if n_in < params.min_inliers:
        raise DegenerateMatch(f"only {n_in} inliers after convergence")
    info, cov = np.empty((3, 3)), np.empty((3, 3))
    degenerate = _censi_kernel(jtj, ata, params.range_sigma_m, params.min_support, params.degenerate_ratio, info, cov)
    return IcpResult(pose=x.copy(), covariance=cov, information=info,
                     rmse_m=math.sqrt(sq / n_in), quality=sq / n_in, inlier_ratio=n_in / max(1, source.shape[0]),
                     inliers=n_in, iterations=iterations, converged=converged, degenerate=degenerate)


@njit(cache=True, nogil=True)
def _safe_inverse_kernel(m, out):
    """``_safe_inverse`` compiled: out = m^-1 with near-null directions given a huge variance."""
    evals, evecs = np.linalg.eigh(0.5 * (m + m.T))
    floor = max(evals[-1], 1e-12) * 1e-9
    inv = 1.0 / np.maximum(evals, floor)
    out[:, :] = (evecs * inv) @ evecs.T


@njit(cache=True, nogil=True)
def _censi_kernel(jtj, ata, range_sigma_m, min_support, degenerate_ratio, info, cov):
    """``_censi_from_sums`` for point-to-line, compiled: fills information and covariance (3, 3),
    returns whether H has a near-null direction."""
    H = 2.0 * jtj
    minv = np.empty((3, 3))
    _safe_inverse_kernel(4.0 * range_sigma_m ** 2 * ata, minv)
    full = H @ minv @ H
    full = 0.5 * (full + full.T)
    if min_support > 0:
        evals, evecs = np.linalg.eigh(0.5 * (jtj[:2, :2] + jtj[:2, :2].T))
        t = np.eye(3)
        for a in range(2):
            for b in range(2):
                acc = 0.0
                for k in range(2):
                    f = math.sqrt(min(max(evals[k] / min_support, 0.0), 1.0))
                    acc += evecs[a, k] * f * evecs[b, k]
                t[a, b] = acc
        full = t @ full @ t
    info[:, :] = full
    _safe_inverse_kernel(full, cov)
    h_evals = np.linalg.eigvalsh(H)
    return h_evals[0] <= degenerate_ratio * max(h_evals[-1], 1e-12)


def _point_residuals(q, p, src, theta):
    """Point-to-point residuals (two rows per pair, stacked) and their Jacobians w.r.t. (tx, ty, theta)."""
    c, s = np.cos(theta), np.sin(theta)
    sx, sy = src[:, 0], src[:, 1]
    r = (q - p).reshape(-1)
    J = np.zeros((src.shape[0] * 2, 3))
    J[0::2, 0] = 1.0
    J[1::2, 1] = 1.0
    J[0::2, 2] = -s * sx - c * sy          # dR/dθ q
    J[1::2, 2] = c * sx - s * sy
    return J, r


def _solve_normal_equations(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solution of the symmetric 3x3 system H s = g by cofactors; DegenerateMatch when H is not
    positive definite."""
    (a, b, c), (_, d, e), (_, _, f) = H.tolist()
    a, d, f = a + 1e-9, d + 1e-9, f + 1e-9
    g0, g1, g2 = g.tolist()
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * ca + b * cb + c * cc
    if not det > 0.0 or not np.isfinite(det):
        raise DegenerateMatch("singular normal equations")
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    return np.array([ca * g0 + cb * g1 + cc * g2, cb * g0 + cd * g1 + ce * g2,
                     cc * g0 + ce * g1 + cf * g2]) / det


def _huber_weights(r: np.ndarray, k: float) -> np.ndarray:
    return np.minimum(1.0, k / np.maximum(np.abs(r), 1e-12))


def _finish_point_to_point(source, reference, x, params, iterations, converged) -> IcpResult:
    """Final association at the tightest gate; quality figures and Censi covariance (point-to-point)."""
    R = rotation(x[2])
    q = source @ R.T + x[:2]
    _, idx = reference.grid.query(q, params.min_correspondence_m)
    ok = idx >= 0
    n_in = int(ok.sum())
    if n_in < params.min_inliers:
        raise DegenerateMatch(f"only {n_in} inliers after convergence")
    src = source[ok]
    J, r = _point_residuals(q[ok], reference.points[idx[ok]], src, x[2])
    info, degenerate = _censi_from_sums(J.T @ J, 2.0 * J.T @ J, params, point_to_line=False)
    sq = (r.reshape(n_in, -1) ** 2).sum(axis=1)
    return IcpResult(pose=x.copy(), covariance=_safe_inverse(info), information=info,
                     rmse_m=float(np.sqrt(sq.mean())), quality=float(sq.mean()),
                     inlier_ratio=n_in / max(1, source.shape[0]), inliers=n_in, iterations=iterations,
                     converged=converged, degenerate=degenerate)


def censi_information(J, src, reference, tgt_idx, theta, params: IcpParams):
    """Information (3, 3) of the ICP estimate, closed form (seed 000 eq. 14, Censi 2007).

    cov(x) = H^-1 (d2I/dZdX) cov(Z) (d2I/dZdX)^T H^-1 with I = sum r_i^2 and Z
    the ranges of source and reference points, each with sigma ``range_sigma_m``.
    Dropping the residual-times-curvature term (r ~ 0 at the optimum),
    d2I/dXdz_i = 2 J_i^T dr_i/dz_i, so cov = H^-1 (4 sum a_i^2 s^2 J_i^T J_i) H^-1
    with a_i^2 the squared sensitivity of r_i to the two ranges involved.
    Returned as information H M^-1 H, which stays finite along a corridor.
    J (k, 3) residual Jacobians of the pairs; src (k, 2) their source points; tgt_idx (k,) their
    reference points. Returns (information, degenerate).
    """
    point_to_line = params.metric is IcpMetric.point_to_line
    if point_to_line:
        u_src = src / np.maximum(np.linalg.norm(src, axis=1, keepdims=True), 1e-9)   # source beam directions
        n = reference.normals[tgt_idx]
        a2 = np.einsum("ij,ij->i", n, u_src @ rotation(theta).T) ** 2 + 1.0  # source range + reference point along n
        A = J * np.sqrt(a2)[:, None]
    else:
        A = J * np.sqrt(2.0)
    return _censi_from_sums(J.T @ J, A.T @ A, params, point_to_line)


def _censi_from_sums(jtj: np.ndarray, ata: np.ndarray, params: IcpParams, point_to_line: bool = True):
    """Censi's information H M^-1 H from H = 2 J^T J and M = 4 s^2 A^T A (see :func:`censi_information`),
    limited by support (point-to-line); and whether H has a near-null direction."""
    H = 2.0 * jtj
    M = 4.0 * params.range_sigma_m ** 2 * ata
    info = H @ _safe_inverse(M) @ H
    info = 0.5 * (info + info.T)
    if params.min_support > 0 and point_to_line:
        info = _limit_by_support(info, jtj[:2, :2], params.min_support)
    evals = np.linalg.eigvalsh(H)
    degenerate = bool(evals[0] <= params.degenerate_ratio * max(evals[-1], 1e-12))
    return info, degenerate


def _limit_by_support(info: np.ndarray, translation_jtj: np.ndarray, min_support: float) -> np.ndarray:
    """Scale down the information along translation directions few points support.

    For point-to-line rows the translational block of J^T J is sum n n^T, whose
    eigenvalues count the pairs (in squared-cosine units) that pin each direction.
    A direction held by a handful of pairs -- door frames along a corridor -- is
    one mis-association away from a wrong answer, which the independent-noise
    closed form cannot know: its information is scaled by support / min_support.
    """
    evals, evecs = np.linalg.eigh(translation_jtj)
    factors = np.sqrt(np.clip(evals / min_support, 0.0, 1.0))
    t = np.eye(3)
    t[:2, :2] = (evecs * factors) @ evecs.T
    return t @ info @ t


def _safe_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric PSD matrix, with near-null directions given a huge variance."""
    evals, evecs = np.linalg.eigh(0.5 * (m + m.T))
    floor = max(evals[-1], 1e-12) * 1e-9
    inv = 1.0 / np.maximum(evals, floor)
    return (evecs * inv) @ evecs.T


def recover_from_local_minimum(source, reference, result: IcpResult, params: IcpParams,
                               quality_threshold_m2: float, offset_m: float, offset_rad: float,
                               source_normals: np.ndarray | None = None):
    """Seed 003 §III: when the quality is poor, restart ICP from perturbed guesses, keep the best.

    Perturbs x and y by ±offset_m (eqs. 20-21) and theta by ±offset_rad, and
    returns the candidate with the lowest quality index weighted by its inlier share.
    """
    if result.quality <= quality_threshold_m2:
        return result
    best = result
    base = result.pose
    for d in ((offset_m, 0, 0), (-offset_m, 0, 0), (0, offset_m, 0), (0, -offset_m, 0),
              (0, 0, offset_rad), (0, 0, -offset_rad)):
        try:
            cand = match(source, reference, base + np.asarray(d), params, source_normals)
        except DegenerateMatch:
            continue
        if score_match(cand) < score_match(best):
            best = cand
    return best


def score_match(r: IcpResult) -> float:
    """Lower is better: mean squared residual, penalised by the unmatched share."""
    return r.quality / max(r.inlier_ratio, 1e-3) ** 2
