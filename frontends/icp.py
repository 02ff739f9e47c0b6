"""Point-to-line and point-to-point ICP with kd-tree association and Censi covariance.

The matcher aligns *source* points (the new scan) to a *reference* point set
(the previous scan or a local map) carrying normals. Both are 2D, in metres.
The estimated transform ``ref2src`` maps source points into the reference frame:
``p_ref = R(theta) q_src + t``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from frontends.errors import DegenerateMatch
from frontends.pose2d import rotation

log = logging.getLogger(__name__)


class IcpMetric(str, Enum):
    point_to_line = "point_to_line"
    point_to_point = "point_to_point"


@dataclass(frozen=True)
class ReferenceCloud:
    """Points (m, 2) with unit normals (m, 2), a kd-tree over them, and a normal-quality mask."""

    points: np.ndarray
    normals: np.ndarray
    planar: np.ndarray   # (m,) bool: the neighbourhood is line-like, the normal is trustworthy
    tree: cKDTree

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
        return ReferenceCloud(points, np.zeros_like(points), np.zeros(m, bool), tree)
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
    return ReferenceCloud(points, normals, planar, tree)


def reference_from_oriented(points: np.ndarray, normals: np.ndarray, planar: np.ndarray) -> ReferenceCloud:
    """Reference cloud from points (m, 2) whose normals (m, 2) and line mask (m,) are already known."""
    points = np.ascontiguousarray(points, dtype=float)
    return ReferenceCloud(points, np.ascontiguousarray(normals, dtype=float), np.asarray(planar, bool), cKDTree(points))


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


def _gate_schedule(params: IcpParams, it: int) -> float:
    """Association gate shrinking geometrically from max to min (seed 003: decreasing thresholds)."""
    frac = min(1.0, it / 8.0)
    return params.max_correspondence_m * (params.min_correspondence_m / params.max_correspondence_m) ** frac


def match(source: np.ndarray, reference: ReferenceCloud, initial_guess, params: IcpParams = IcpParams()) -> IcpResult:
    """Align source points (n, 2) to the reference cloud starting from ``initial_guess`` (3,).

    Gauss-Newton on robust (Huber) point-to-line or point-to-point residuals,
    with nearest-neighbour association through the reference kd-tree.
    Raises DegenerateMatch when fewer than ``params.min_inliers`` pairs remain.
    """
    source = np.ascontiguousarray(source, dtype=float)
    x = np.array(initial_guess, dtype=float)
    point_to_line = params.metric is IcpMetric.point_to_line
    # a kd-tree miss returns index == size: give it a sentinel "not usable" slot
    usable = np.append(reference.planar if point_to_line else np.ones(reference.size, bool), False)
    converged = False
    it = 0
    for it in range(1, params.max_iterations + 1):
        gate = _gate_schedule(params, it - 1)
        # Associate
        c, s = np.cos(x[2]), np.sin(x[2])
        q = source @ np.array([[c, s], [-s, c]]) + x[:2]
        _, idx = reference.tree.query(q, k=1, distance_upper_bound=gate)
        ok = usable[idx]
        n_ok = int(np.count_nonzero(ok))
        if n_ok < params.min_inliers:
            raise DegenerateMatch(f"only {n_ok} correspondences within {gate:.2f} m")
        # Linearise
        if point_to_line:
            J, r = _line_residuals(q[ok], reference.lines[idx[ok]], x)
        else:
            J, r = _residuals(source[ok], q[ok], reference, idx[ok], x[2], params.metric)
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
    return _finish(source, reference, x, params, it, converged)


def _residuals(src, q, reference, tgt_idx, theta, metric):
    """Residuals and their Jacobians w.r.t. (tx, ty, theta)."""
    c, s = np.cos(theta), np.sin(theta)
    sx, sy = src[:, 0], src[:, 1]
    dqx, dqy = -s * sx - c * sy, c * sx - s * sy          # dR/dθ q
    p = reference.points[tgt_idx]
    if metric is IcpMetric.point_to_line:
        n = reference.normals[tgt_idx]
        nx, ny = n[:, 0], n[:, 1]
        r = nx * (q[:, 0] - p[:, 0]) + ny * (q[:, 1] - p[:, 1])
        J = np.empty((src.shape[0], 3))
        J[:, 0], J[:, 1], J[:, 2] = nx, ny, nx * dqx + ny * dqy
        return J, r
    dq = np.column_stack([dqx, dqy])
    diff = q - p
    # point-to-point: two residual rows per pair, stacked
    r = diff.reshape(-1)
    J = np.zeros((src.shape[0] * 2, 3))
    J[0::2, 0] = 1.0
    J[1::2, 1] = 1.0
    J[0::2, 2] = dq[:, 0]
    J[1::2, 2] = dq[:, 1]
    return J, r


def _line_residuals(q, lines, x):
    """Point-to-line residuals of transformed source points q (n, 2) against their lines (n, 3), and
    the Jacobians w.r.t. (tx, ty, theta): dq/dθ is q − t turned by 90°."""
    nx, ny = lines[:, 0], lines[:, 1]
    qx, qy = q[:, 0], q[:, 1]
    J = np.empty((q.shape[0], 3))
    J[:, 0], J[:, 1] = nx, ny
    J[:, 2] = ny * (qx - x[0]) - nx * (qy - x[1])
    return J, nx * qx + ny * qy - lines[:, 2]


def _solve_normal_equations(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solution of the symmetric 3x3 system H s = g by cofactors (a general solver's overhead is
    most of an ICP iteration); DegenerateMatch when H is not positive definite."""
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


def _finish(source, reference, x, params, iterations, converged) -> IcpResult:
    """Final association at the tightest gate; quality figures and Censi covariance."""
    R = rotation(x[2])
    q = source @ R.T + x[:2]
    gate = params.min_correspondence_m
    dist, idx = reference.tree.query(q, k=1, distance_upper_bound=gate)
    ok = np.isfinite(dist)
    if params.metric is IcpMetric.point_to_line:
        ok &= reference.planar[np.minimum(idx, reference.size - 1)]
    n_in = int(ok.sum())
    if n_in < params.min_inliers:
        raise DegenerateMatch(f"only {n_in} inliers after convergence")
    src, tgt_idx = source[ok], idx[ok]
    J, r = _residuals(src, q[ok], reference, tgt_idx, x[2], params.metric)
    info, degenerate = censi_information(J, src, reference, tgt_idx, x[2], params)
    cov = _safe_inverse(info)
    per_pair = r.reshape(n_in, -1)
    sq = (per_pair ** 2).sum(axis=1)
    return IcpResult(
        pose=x.copy(),
        covariance=cov,
        information=info,
        rmse_m=float(np.sqrt(sq.mean())),
        quality=float(sq.mean()),
        inlier_ratio=n_in / max(1, source.shape[0]),
        inliers=n_in,
        iterations=iterations,
        converged=converged,
        degenerate=degenerate,
    )


def censi_information(J, src, reference, tgt_idx, theta, params: IcpParams):
    """Information (3, 3) of the ICP estimate, closed form (seed 000 eq. 14, Censi 2007).

    cov(x) = H^-1 (d2I/dZdX) cov(Z) (d2I/dZdX)^T H^-1 with I = sum r_i^2 and Z
    the ranges of source and reference points, each with sigma ``range_sigma_m``.
    Dropping the residual-times-curvature term (r ~ 0 at the optimum),
    d2I/dXdz_i = 2 J_i^T dr_i/dz_i, so cov = H^-1 (4 sum a_i^2 s^2 J_i^T J_i) H^-1
    with a_i^2 the squared sensitivity of r_i to the two ranges involved.
    Returned as information H M^-1 H, which stays finite along a corridor.
    """
    sigma2 = params.range_sigma_m ** 2
    R = rotation(theta)
    u_src = src / np.maximum(np.linalg.norm(src, axis=1, keepdims=True), 1e-9)      # source beam directions
    if params.metric is IcpMetric.point_to_line:
        n = reference.normals[tgt_idx]
        a2 = np.einsum("ij,ij->i", n, u_src @ R.T) ** 2 + 1.0  # source range + reference point noise along n
        A = J * np.sqrt(a2)[:, None]
    else:
        A = J * np.sqrt(2.0)
    H = 2.0 * J.T @ J
    M = 4.0 * sigma2 * (A.T @ A)
    Minv = _safe_inverse(M)
    info = H @ Minv @ H
    info = 0.5 * (info + info.T)
    if params.min_support > 0 and params.metric is IcpMetric.point_to_line:
        info = _limit_by_support(info, J, params.min_support)
    evals = np.linalg.eigvalsh(H)
    degenerate = bool(evals[0] <= params.degenerate_ratio * max(evals[-1], 1e-12))
    return info, degenerate


def _limit_by_support(info: np.ndarray, J: np.ndarray, min_support: float) -> np.ndarray:
    """Scale down the information along translation directions few points support.

    For point-to-line rows the translational block of J^T J is sum n n^T, whose
    eigenvalues count the pairs (in squared-cosine units) that pin each direction.
    A direction held by a handful of pairs -- door frames along a corridor -- is
    one mis-association away from a wrong answer, which the independent-noise
    closed form cannot know: its information is scaled by support / min_support.
    """
    evals, evecs = np.linalg.eigh(J[:, :2].T @ J[:, :2])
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
                               quality_threshold_m2: float, offset_m: float, offset_rad: float):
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
            cand = match(source, reference, base + np.asarray(d), params)
        except DegenerateMatch:
            continue
        if score_match(cand) < score_match(best):
            best = cand
    return best


def score_match(r: IcpResult) -> float:
    """Lower is better: mean squared residual, penalised by the unmatched share."""
    return r.quality / max(r.inlier_ratio, 1e-3) ** 2
