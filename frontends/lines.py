"""Line segments from a laser scan: clustering, IEPF splitting, fitting, merging.

A line is kept in the normal form of seed 001 eq. (4.5),
``x cos α + y sin α = ρ`` with ρ ≥ 0 and α in [-π, π), so α is the direction of
the normal from the frame's origin to the line. Steps (seed 001 ch. 4, seed 000 §3.1):

1. adaptive clustering: consecutive points further apart than a gap that grows
   with range start a new cluster (seed 001 §4.1.1);
2. recursive splitting at the point farthest from the chord of a cluster (IEPF,
   seed 001 §4.1.2, seed 000 §3.1);
3. a fit per piece: total least squares by default, or seed 001's y(x) / x(y)
   regression chosen by the spread of the points (eqs. 4.1-4.4, 4.6-4.7);
4. endpoints: the extreme points projected onto the fitted line (seed 001 §4.2.2);
5. a (ρ, α) covariance propagated from the range noise (see :func:`line_covariance`);
6. collinear neighbours merged and short pieces dropped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from frontends.errors import FrontendError
from frontends.pose2d import wrap_angle


class LineFit(str, Enum):
    """How a piece's points become a line."""

    total_least_squares = "total_least_squares"   # orthogonal regression
    regression = "regression"                     # seed 001 eqs. (4.1)-(4.4): y(x) or x(y) by spread


@dataclass(frozen=True)
class LineSegment:
    """A fitted wall segment in one frame.

    rho         distance of the line from the frame's origin, m, ≥ 0
    alpha       direction of the line's normal, rad, in [-π, π)
    endpoints   (2, 2) start and end points on the line, m
    covariance  (2, 2) of (ρ, α), m² / m·rad / rad²
    n_points    points the fit used
    """

    rho: float
    alpha: float
    endpoints: np.ndarray = field(repr=False)
    covariance: np.ndarray = field(repr=False)
    n_points: int

    @property
    def normal(self) -> np.ndarray:
        """Unit normal (2,), pointing from the origin towards the line."""
        return np.array([math.cos(self.alpha), math.sin(self.alpha)])

    @property
    def direction(self) -> np.ndarray:
        """Unit tangent (2,), the normal turned +90°."""
        return np.array([-math.sin(self.alpha), math.cos(self.alpha)])

    @property
    def length_m(self) -> float:
        return float(np.hypot(*(self.endpoints[1] - self.endpoints[0])))

    @property
    def midpoint(self) -> np.ndarray:
        return self.endpoints.mean(axis=0)


@dataclass(frozen=True)
class ExtractionParams:
    """Thresholds of :func:`extract_segments`; lengths in m, angles in rad.

    The clustering gap after a point at range r, with angular step Δφ to the next
    point, is ``cluster_min_gap_m + r sin Δφ / sin(λ - Δφ)`` (λ =
    ``cluster_incidence_rad``): the step along a wall seen at grazing incidence λ,
    so it grows with range (seed 001 §4.1.1; Borges & Aldon's adaptive breakpoint).
    """

    range_sigma_m: float = 0.01
    fit: LineFit = LineFit.total_least_squares
    cluster_min_gap_m: float = 0.05
    cluster_incidence_rad: float = math.radians(10.0)
    split_distance_m: float = 0.05
    min_points: int = 6
    min_length_m: float = 0.3
    merge_rho_m: float = 0.05
    merge_alpha_rad: float = math.radians(2.0)
    merge_gap_m: float = 0.5
    # Two pieces merge when their (ρ, α) difference passes a 99 % χ² gate on the sum of their
    # covariances plus diag(merge_rho_m², merge_alpha_rad²), their extents are at most
    # merge_gap_m apart along the line, and the joint refit stays within the split threshold
    # (split_distance_m, or 4 range_sigma_m when larger).


def extract_segments(points: np.ndarray, ranges: np.ndarray, angle_increment: float,
                     params: ExtractionParams = ExtractionParams()) -> list[LineSegment]:
    """Line segments of one scan, in the sensor frame, ordered by their first beam.

    points  (n, 2) returned beams in beam order, sensor frame, m
    ranges  (n,) their ranges, m
    angle_increment  the scan's angular step, rad (the smallest step the gap test assumes)
    """
    pts = np.asarray(points, float)
    r = np.asarray(ranges, float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise FrontendError(f"points must be (n, 2), got shape {pts.shape}")
    if r.shape != (pts.shape[0],):
        raise FrontendError(f"ranges must be ({pts.shape[0]},) like points, got shape {r.shape}")
    if pts.shape[0] < params.min_points:
        return []
    pieces: list[np.ndarray] = []
    # Adaptive clustering, then IEPF splitting of each cluster
    for cluster in _clusters(pts, r, abs(float(angle_increment)), params):
        if cluster.size >= params.min_points:
            pieces += _split(pts, cluster, _split_threshold(params), params.min_points)
    pieces = [idx for idx in pieces if idx.size >= params.min_points]
    # Fit each piece, then merge collinear neighbours
    merged = _merge([(segment_from_points(pts[idx], params), idx) for idx in pieces], pts, params)
    return [seg for seg, _ in merged
            if seg.n_points >= params.min_points and seg.length_m >= params.min_length_m]


def fit_line(points: np.ndarray, fit: LineFit = LineFit.total_least_squares) -> tuple[float, float]:
    """(ρ m, α rad) of the line through points (n, 2), normal form with ρ ≥ 0."""
    pts = np.asarray(points, float)
    if pts.shape[0] < 2:
        raise FrontendError(f"a line needs at least 2 points, got {pts.shape[0]}")
    if fit is LineFit.regression:
        return _fit_regression(pts)
    # Orthogonal regression: the normal is the scatter matrix's minor eigenvector
    # (called some fifty times per scan: one centring and one product, not numpy's mean and three dots)
    cx, cy = pts.sum(axis=0) / pts.shape[0]
    d = pts - (cx, cy)
    (sxx, sxy), (_, syy) = (d.T @ d).tolist()
    alpha = 0.5 * math.atan2(-2.0 * sxy, syy - sxx)
    return normalise_line(cx * math.cos(alpha) + cy * math.sin(alpha), alpha)


def _fit_regression(pts: np.ndarray) -> tuple[float, float]:
    # Regression sums, seed 001 eq. (4.1); spreads T1, T2 and T, eq. (4.2)
    n = pts.shape[0]
    sx, sy = pts[:, 0].sum(), pts[:, 1].sum()
    sxx, syy, sxy = (pts[:, 0] ** 2).sum(), (pts[:, 1] ** 2).sum(), (pts[:, 0] * pts[:, 1]).sum()
    t1, t2, t = sxx * n - sx ** 2, syy * n - sy ** 2, sxy * n - sx * sy
    if t1 >= t2:
        # y = m x + q, eq. (4.3): -m x + y = q, so ρ = q / sqrt(m² + 1) (eq. 4.6)
        m = t / t1
        q = (sy - m * sx) / n
        norm = math.hypot(m, 1.0)
        return normalise_line(q / norm, math.atan2(1.0 / norm, -m / norm))
    # x = s y + t, eq. (4.4): x - s y = t, so ρ = t / sqrt(s² + 1)
    s = t / t2
    t0 = (sx - s * sy) / n
    norm = math.hypot(s, 1.0)
    return normalise_line(t0 / norm, math.atan2(-s / norm, 1.0 / norm))


def normalise_line(rho: float, alpha: float) -> tuple[float, float]:
    """The same line with ρ ≥ 0 and α wrapped to [-π, π)."""
    if rho < 0.0:
        rho, alpha = -rho, alpha + math.pi
    return float(rho), float((alpha + math.pi) % (2.0 * math.pi) - math.pi)


def line_covariance(points: np.ndarray, rho: float, alpha: float, range_sigma_m: float) -> np.ndarray:
    """(2, 2) covariance of the fitted (ρ, α) from independent range noise, sensor frame.

    Write each point as p_i = ρ n + s_i t + e_i n (n the normal, t = n turned +90°, s_i = t·p_i).
    A range error of σ along the beam b_i = p_i / |p_i| moves the point off the line by
    e_i with σ_i = σ |b_i · n| (grazing beams hurt less across the line than along it).
    To first order the orthogonal residual of the perturbed line is e_i + s_i δα - δρ,
    so the least-squares fit gives (δρ, δα) = (AᵀA)⁻¹ Aᵀ e with rows a_i = (1, -s_i), and

        Σ_ρα = (AᵀA)⁻¹ (Σ_i σ_i² a_i a_iᵀ) (AᵀA)⁻¹.

    With equal σ_i this is σ² (AᵀA)⁻¹: var α = σ² / Σ(s_i - s̄)², var ρ = σ² (1/n + s̄² / Σ(s_i - s̄)²).
    The regression fit shares this first-order covariance where its residual axis is near the normal.
    """
    pts = np.asarray(points, float)
    return _line_covariance(pts, _projections(pts, alpha), range_sigma_m)


def _projections(pts: np.ndarray, alpha: float) -> np.ndarray:
    """(n, 2): each point's n·p and t·p, n = (cos α, sin α), t = n turned +90°."""
    c, sn = math.cos(alpha), math.sin(alpha)
    return pts @ np.array([[c, -sn], [sn, c]])


def _line_covariance(pts: np.ndarray, proj: np.ndarray, range_sigma_m: float) -> np.ndarray:
    """line_covariance with the points' projections (``_projections``) already made."""
    s = proj[:, 1]
    var_e = range_sigma_m ** 2 * proj[:, 0] ** 2 / np.maximum(np.einsum("ij,ij->i", pts, pts), 1e-24)
    # AᵀA and Σ σ_i² a_i a_iᵀ for rows a_i = (1, -s_i), summed directly
    m, s1, s2 = float(s.size), float(s.sum()), float(s @ s)
    v0, v1, v2 = float(var_e.sum()), float(var_e @ s), float(var_e @ (s * s))
    det = m * s2 - s1 * s1
    info_inv = (np.array([[s2, s1], [s1, m]]) / det if det > 1e-12 * max(m * s2, 1e-300)
                else np.linalg.pinv(np.array([[m, -s1], [-s1, s2]])))
    return info_inv @ np.array([[v0, -v1], [-v1, v2]]) @ info_inv


def segment_from_points(points: np.ndarray, params: ExtractionParams = ExtractionParams()) -> LineSegment:
    """A segment fitted to points (n, 2), sensor frame, m; endpoints are the extreme points projected."""
    pts = np.asarray(points, float)
    rho, alpha = fit_line(pts, params.fit)
    proj = _projections(pts, alpha)
    s = proj[:, 1]
    # Start and end: the first and last point along the line, projected onto it (seed 001 §4.2.2)
    lo, hi = int(s.argmin()), int(s.argmax())
    c, sn = math.cos(alpha), math.sin(alpha)
    ends = np.array([[rho * c - s[lo] * sn, rho * sn + s[lo] * c], [rho * c - s[hi] * sn, rho * sn + s[hi] * c]])
    if lo > hi:   # keep beam order: the first beam's end first
        ends = ends[::-1]
    cov = _line_covariance(pts, proj, params.range_sigma_m)
    return LineSegment(rho, alpha, ends, cov, int(pts.shape[0]))


def transform_segment(seg: LineSegment, a2b, pose_cov: np.ndarray | None = None) -> LineSegment:
    """A segment given in frame b, expressed in frame a; a2b (3,) is b's pose in a (x m, y m, θ rad).

    n_a = R(θ) n_b, so α_a = α_b + θ and ρ_a = ρ_b + n_a · t_ab; the (ρ, α) covariance goes through
    J = ∂(ρ_a, α_a)/∂(ρ_b, α_b) = [[1, t_ab · t_a], [0, 1]] (sign-flipped row if ρ_a < 0). With
    ``pose_cov`` (3, 3) the uncertainty of a2b is added through :func:`line_pose_jacobian`.
    """
    x, y, th = (float(v) for v in np.asarray(a2b, float))
    alpha_a = seg.alpha + th
    n_a = np.array([math.cos(alpha_a), math.sin(alpha_a)])
    t_a = np.array([-n_a[1], n_a[0]])
    trans = np.array([x, y])
    rho_a = seg.rho + float(n_a @ trans)
    jac = np.array([[1.0, float(trans @ t_a)], [0.0, 1.0]])
    cov = jac @ seg.covariance @ jac.T
    if pose_cov is not None:
        jp = line_pose_jacobian(rho_a, alpha_a, a2b)
        cov = cov + jp @ np.asarray(pose_cov, float) @ jp.T
    if rho_a < 0.0:
        flip = np.diag([-1.0, 1.0])
        cov = flip @ cov @ flip
    rho_a, alpha_a = normalise_line(rho_a, alpha_a)
    c, s = math.cos(th), math.sin(th)
    ends = seg.endpoints @ np.array([[c, s], [-s, c]]) + trans
    return LineSegment(rho_a, alpha_a, ends, cov, seg.n_points)


def line_pose_jacobian(rho: float, alpha: float, a2b) -> np.ndarray:
    """(2, 3) ∂(ρ_a, α_a)/∂(x, y, θ) of a line carried from frame b to a by the pose a2b.

    ρ_a = ρ_b + n(α_b + θ) · (x, y): ∂ρ/∂(x, y) = n_a, ∂ρ/∂θ = t_a · (x, y); α_a = α_b + θ.
    """
    x, y = float(a2b[0]), float(a2b[1])
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([[ca, sa, -sa * x + ca * y], [0.0, 0.0, 1.0]])


# Steps

def _clusters(pts: np.ndarray, r: np.ndarray, increment: float, params: ExtractionParams) -> list[np.ndarray]:
    """Index runs of consecutive points, broken where the gap exceeds the adaptive threshold.

    Missing returns between two points make their gap long, so they break the run; pieces of
    one wall either side are joined again by the merge step.
    """
    if pts.shape[0] < 2:
        return [np.arange(pts.shape[0])]
    gaps = np.hypot(*np.diff(pts, axis=0).T)
    lam = params.cluster_incidence_rad
    step = min(max(increment, 1e-6), 0.5 * lam)
    # Adaptive threshold, seed 001 §4.1.1: the beam-to-beam step along a wall at incidence λ
    threshold = params.cluster_min_gap_m + np.minimum(r[:-1], r[1:]) * math.sin(step) / math.sin(lam - step)
    cuts = np.flatnonzero(gaps > threshold) + 1
    return np.split(np.arange(pts.shape[0]), cuts)


def _split(pts: np.ndarray, idx: np.ndarray, split_m: float, min_points: int) -> list[np.ndarray]:
    """IEPF: split at the point farthest from the first-last chord until every piece is straight."""
    out, stack = [], [idx]
    while stack:
        cur = stack.pop()
        if cur.size < 3:
            out.append(cur)
            continue
        # Pieces of a cluster are runs of consecutive beams: a slice, not a gather
        rel = pts[cur[0]:cur[-1] + 1] - pts[cur[0]]
        cx, cy = rel[-1]
        length = math.hypot(cx, cy)
        if length < 1e-9:
            dist = np.hypot(rel[:, 0], rel[:, 1])
        else:
            dist = np.abs(rel @ (cy / length, -cx / length))
        j = int(dist.argmax())
        if dist[j] <= split_m or j == 0 or j == cur.size - 1:
            out.append(cur)
            continue
        # The corner point belongs to both halves (seed 000 §3.1: s1 = p0..pj, s2 = pj..pn)
        stack += [cur[j:], cur[: j + 1]]
    out.sort(key=lambda piece: int(piece[0]))
    out = _refine_breaks(pts, out, min_points)
    return [_trim_corner(pts, piece) if piece.size >= min_points else piece for piece in out]


def _refine_breaks(pts: np.ndarray, pieces: list[np.ndarray], min_points: int) -> list[np.ndarray]:
    """Move each split point to where the two neighbouring lines explain the points best.

    IEPF's farthest point from a chord is near a corner, not always on it, and at an obtuse
    corner the other wall's first points sit close to the line and bias the fit. Each pair
    of pieces sharing a split point is refitted on its cores (the 25 % of points nearest the
    split left out), and the break goes where the summed squared residuals are smallest.
    """
    out = list(pieces)
    for i in range(len(out) - 1):
        a, b = out[i], out[i + 1]
        if a[-1] != b[0] or a.size < min_points or b.size < min_points:
            continue
        cut_a, cut_b = max(2, a.size // 4), max(2, b.size // 4)
        line_a, line_b = fit_line(pts[a[:-cut_a]]), fit_line(pts[b[cut_b:]])
        window = np.concatenate([a[-cut_a:], b[1:cut_b + 1]])
        res_a = (pts[window] @ np.array([math.cos(line_a[1]), math.sin(line_a[1])]) - line_a[0]) ** 2
        res_b = (pts[window] @ np.array([math.cos(line_b[1]), math.sin(line_b[1])]) - line_b[0]) ** 2
        # cost[k]: window[:k] go to a, window[k:] to b
        cost = np.concatenate([[0.0], np.cumsum(res_a)]) + np.concatenate([np.cumsum(res_b[::-1])[::-1], [0.0]])
        k = int(cost.argmin())
        out[i] = np.concatenate([a[:-cut_a], window[:k]])
        out[i + 1] = np.concatenate([window[k:], b[cut_b + 1:]])
    return out


def _trim_corner(pts: np.ndarray, piece: np.ndarray) -> np.ndarray:
    """Drop end points whose residual to the piece's own fit is an outlier (a corner's other wall)."""
    for _ in range(3):
        if piece.size < 4:
            return piece
        rho, alpha = fit_line(pts[piece])
        res = np.abs(pts[piece] @ np.array([math.cos(alpha), math.sin(alpha)]) - rho)
        spread = 3.0 * max(float(np.median(res)) * 1.4826, 1e-4)
        keep_lo, keep_hi = 0, piece.size
        while keep_lo < keep_hi - 2 and res[keep_lo] > spread:
            keep_lo += 1
        while keep_hi - 2 > keep_lo and res[keep_hi - 1] > spread:
            keep_hi -= 1
        if keep_lo == 0 and keep_hi == piece.size:
            return piece
        piece = piece[keep_lo:keep_hi]
    return piece


def _merge(items: list[tuple[LineSegment, np.ndarray]], pts: np.ndarray,
           params: ExtractionParams) -> list[tuple[LineSegment, np.ndarray]]:
    """Merge collinear segments (ρ, α within tolerance, gap along the line small) by refitting."""
    items = list(items)
    merged = True
    while merged and len(items) > 1:
        merged = False
        for i in range(len(items)):
            for j in range(i + 1, len(items)):
                if _collinear(items[i][0], items[j][0], params):
                    idx = np.union1d(items[i][1], items[j][1])
                    seg = segment_from_points(pts[idx], params)
                    # A merge must still be one straight wall: the refit may not bend
                    res = np.abs(pts[idx] @ seg.normal - seg.rho)
                    if res.max() > _split_threshold(params):
                        continue
                    items[i] = (seg, idx)
                    del items[j]
                    merged = True
                    break
            if merged:
                break
    items.sort(key=lambda item: int(item[1][0]))
    return items


def _collinear(a: LineSegment, b: LineSegment, params: ExtractionParams) -> bool:
    """Same line within the two fits' uncertainty plus the merge tolerances, extents close along it."""
    d_alpha = math.remainder(a.alpha - b.alpha, 2.0 * math.pi)
    d_rho = a.rho - b.rho
    b_cov = b.covariance
    if abs(d_alpha) > math.pi / 2:   # the same line seen with the normal flipped (ρ near 0)
        d_alpha = math.remainder(d_alpha + math.pi, 2.0 * math.pi)
        d_rho = a.rho + b.rho
        b_cov = b_cov * np.array([[1.0, -1.0], [-1.0, 1.0]])
    # Mahalanobis distance of (d_rho, d_alpha) under the summed 2x2 covariance, in closed form
    # (called for every pair of pieces of every scan: numpy's solve costs more than the sum)
    c_rr = float(a.covariance[0, 0] + b_cov[0, 0]) + params.merge_rho_m ** 2
    c_ra = float(a.covariance[0, 1] + b_cov[0, 1])
    c_aa = float(a.covariance[1, 1] + b_cov[1, 1]) + params.merge_alpha_rad ** 2
    det = c_rr * c_aa - c_ra * c_ra
    if (c_aa * d_rho * d_rho - 2.0 * c_ra * d_rho * d_alpha + c_rr * d_alpha * d_alpha) > _CHI2_2DOF_99 * det:
        return False
    # Gap between the two extents measured along a's line
    t = a.direction
    sa, sb = np.sort(a.endpoints @ t), np.sort(b.endpoints @ t)
    gap = max(sa[0], sb[0]) - min(sa[1], sb[1])
    return gap <= params.merge_gap_m


def _split_threshold(params: ExtractionParams) -> float:
    """IEPF's straightness threshold, never below 4 σ of the range noise."""
    return max(params.split_distance_m, 4.0 * params.range_sigma_m)


_CHI2_2DOF_99 = 9.21


__all__ = ["ExtractionParams", "LineFit", "LineSegment", "extract_segments", "fit_line",
           "line_covariance", "line_pose_jacobian", "normalise_line", "segment_from_points",
           "transform_segment"]
