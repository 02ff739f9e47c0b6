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

The steps run compiled (numba): a keyframe's segments cost tens of microseconds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numba import njit

from cairn.frontends.errors import FrontendError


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
    pts = np.ascontiguousarray(points, dtype=float)
    r = np.ascontiguousarray(ranges, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise FrontendError(f"points must be (n, 2), got shape {pts.shape}")
    if r.shape != (pts.shape[0],):
        raise FrontendError(f"ranges must be ({pts.shape[0]},) like points, got shape {r.shape}")
    if pts.shape[0] < params.min_points:
        return []
    p = params
    rows = _extract(pts, r, abs(float(angle_increment)), p.fit is LineFit.regression, p.range_sigma_m,
                    p.cluster_min_gap_m, p.cluster_incidence_rad, _split_threshold(p), p.min_points, p.min_length_m,
                    p.merge_rho_m, p.merge_alpha_rad, p.merge_gap_m)
    return [LineSegment(float(row[0]), float(row[1]), row[2:6].reshape(2, 2).copy(), row[6:10].reshape(2, 2).copy(),
                        int(row[10])) for row in rows]


def fit_line(points: np.ndarray, fit: LineFit = LineFit.total_least_squares) -> tuple[float, float]:
    """(ρ m, α rad) of the line through points (n, 2), normal form with ρ ≥ 0."""
    pts = np.ascontiguousarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[0] < 2:
        raise FrontendError(f"a line needs at least 2 points, got {pts.shape[0] if pts.ndim == 2 else pts.shape}")
    rho, alpha = _fit(pts, fit is LineFit.regression)
    return float(rho), float(alpha)


def normalise_line(rho: float, alpha: float) -> tuple[float, float]:
    """The same line with ρ ≥ 0 and α wrapped to [-π, π)."""
    rho, alpha = _normalise(float(rho), float(alpha))
    return float(rho), float(alpha)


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
    out = np.empty((2, 2))
    _covariance(np.ascontiguousarray(points, dtype=float), float(alpha), float(range_sigma_m), out)
    return out


def segment_from_points(points: np.ndarray, params: ExtractionParams = ExtractionParams()) -> LineSegment:
    """A segment fitted to points (n, 2), sensor frame, m; endpoints are the extreme points projected."""
    pts = np.ascontiguousarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[0] < 2:
        raise FrontendError(f"a line needs at least 2 points, got {pts.shape[0] if pts.ndim == 2 else pts.shape}")
    row = np.empty(11)
    _segment(pts, params.fit is LineFit.regression, params.range_sigma_m, row)
    return LineSegment(float(row[0]), float(row[1]), row[2:6].reshape(2, 2).copy(), row[6:10].reshape(2, 2).copy(),
                       int(row[10]))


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


# Steps, compiled. A segment travels as a row: ρ, α, endpoints (4), covariance (4), points.

_CHI2_2DOF_99 = 9.21
_TWO_PI = 2.0 * math.pi


def _split_threshold(params: ExtractionParams) -> float:
    """IEPF's straightness threshold, never below 4 σ of the range noise."""
    return max(params.split_distance_m, 4.0 * params.range_sigma_m)


@njit(cache=True, nogil=True)
def _normalise(rho, alpha):
    if rho < 0.0:
        rho, alpha = -rho, alpha + math.pi
    return rho, (alpha + math.pi) % _TWO_PI - math.pi


@njit(cache=True, nogil=True)
def _fit(pts, regression):
    """(ρ, α) of the points' line: orthogonal regression (the scatter's minor eigenvector), or
    seed 001's y(x) / x(y) regression chosen by the spread, eqs. (4.1)-(4.4), (4.6)-(4.7)."""
    n = pts.shape[0]
    if regression:
        sx = sy = sxx = syy = sxy = 0.0
        for i in range(n):
            x, y = pts[i, 0], pts[i, 1]
            sx += x
            sy += y
            sxx += x * x
            syy += y * y
            sxy += x * y
        t1, t2, t = sxx * n - sx * sx, syy * n - sy * sy, sxy * n - sx * sy
        if t1 >= t2:
            # y = m x + q, eq. (4.3): -m x + y = q, so ρ = q / sqrt(m² + 1) (eq. 4.6)
            m = t / t1
            q = (sy - m * sx) / n
            norm = math.hypot(m, 1.0)
            return _normalise(q / norm, math.atan2(1.0 / norm, -m / norm))
        # x = s y + t, eq. (4.4): x - s y = t, so ρ = t / sqrt(s² + 1)
        sl = t / t2
        t0 = (sx - sl * sy) / n
        norm = math.hypot(sl, 1.0)
        return _normalise(t0 / norm, math.atan2(-sl / norm, 1.0 / norm))
    cx = cy = 0.0
    for i in range(n):
        cx += pts[i, 0]
        cy += pts[i, 1]
    cx, cy = cx / n, cy / n
    sxx = sxy = syy = 0.0
    for i in range(n):
        dx, dy = pts[i, 0] - cx, pts[i, 1] - cy
        sxx += dx * dx
        sxy += dx * dy
        syy += dy * dy
    alpha = 0.5 * math.atan2(-2.0 * sxy, syy - sxx)
    return _normalise(cx * math.cos(alpha) + cy * math.sin(alpha), alpha)


@njit(cache=True, nogil=True)
def _covariance(pts, alpha, range_sigma_m, out):
    """line_covariance's Σ_ρα into out (2, 2)."""
    c, sn = math.cos(alpha), math.sin(alpha)
    m = float(pts.shape[0])
    s1 = s2 = v0 = v1 = v2 = 0.0
    for i in range(pts.shape[0]):
        x, y = pts[i, 0], pts[i, 1]
        across, s = x * c + y * sn, -x * sn + y * c
        var_e = range_sigma_m ** 2 * across * across / max(x * x + y * y, 1e-24)
        s1 += s
        s2 += s * s
        v0 += var_e
        v1 += var_e * s
        v2 += var_e * s * s
    det = m * s2 - s1 * s1
    inv = np.empty((2, 2))
    if det > 1e-12 * max(m * s2, 1e-300):
        inv[0, 0], inv[0, 1], inv[1, 0], inv[1, 1] = s2 / det, s1 / det, s1 / det, m / det
    else:
        inv[:, :] = np.linalg.pinv(np.array([[m, -s1], [-s1, s2]]))
    mid = np.empty((2, 2))
    mid[0, 0], mid[0, 1], mid[1, 0], mid[1, 1] = v0, -v1, -v1, v2
    out[:, :] = inv @ mid @ inv


@njit(cache=True, nogil=True)
def _segment(pts, regression, range_sigma_m, row):
    """The segment of points (n, 2) into row: its line, the extreme points projected on it (first
    beam's end first), its covariance, n."""
    rho, alpha = _fit(pts, regression)
    c, sn = math.cos(alpha), math.sin(alpha)
    lo = hi = 0
    s_lo, s_hi = math.inf, -math.inf
    for i in range(pts.shape[0]):
        s = -pts[i, 0] * sn + pts[i, 1] * c
        if s < s_lo:
            s_lo, lo = s, i
        if s > s_hi:
            s_hi, hi = s, i
    first, last = (s_lo, s_hi) if lo <= hi else (s_hi, s_lo)
    row[0], row[1] = rho, alpha
    row[2], row[3] = rho * c - first * sn, rho * sn + first * c
    row[4], row[5] = rho * c - last * sn, rho * sn + last * c
    cov = np.empty((2, 2))
    _covariance(pts, alpha, range_sigma_m, cov)
    row[6], row[7], row[8], row[9] = cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1]
    row[10] = pts.shape[0]


@njit(cache=True, nogil=True)
def _line_residual_max(pts, idx, rho, alpha):
    c, sn = math.cos(alpha), math.sin(alpha)
    worst = 0.0
    for i in idx:
        worst = max(worst, abs(pts[i, 0] * c + pts[i, 1] * sn - rho))
    return worst


@njit(cache=True, nogil=True)
def _split(pts, start, end, split_m, pieces):
    """IEPF on beams start..end (inclusive): split at the point farthest from the first-last chord
    until every piece is straight; pieces appended as (start, end), the corner point in both halves
    (seed 000 §3.1: s1 = p0..pj, s2 = pj..pn)."""
    stack = [(start, end)]
    while len(stack) > 0:
        a, b = stack.pop()
        if b - a + 1 < 3:
            pieces.append((a, b))
            continue
        cx, cy = pts[b, 0] - pts[a, 0], pts[b, 1] - pts[a, 1]
        length = math.hypot(cx, cy)
        j, far = 0, -1.0
        for k in range(b - a + 1):
            rx, ry = pts[a + k, 0] - pts[a, 0], pts[a + k, 1] - pts[a, 1]
            d = math.hypot(rx, ry) if length < 1e-9 else abs(rx * cy / length - ry * cx / length)
            if d > far:
                far, j = d, k
        if far <= split_m or j == 0 or j == b - a:
            pieces.append((a, b))
            continue
        stack.append((a + j, b))
        stack.append((a, a + j))


@njit(cache=True, nogil=True)
def _sse_prefix(pts, idx, rho, alpha):
    c, sn = math.cos(alpha), math.sin(alpha)
    out = np.empty(idx.shape[0])
    for k in range(idx.shape[0]):
        i = idx[k]
        out[k] = (pts[i, 0] * c + pts[i, 1] * sn - rho) ** 2
    return out


@njit(cache=True, nogil=True)
def _refine_breaks(pts, pieces, min_points):
    """Move each split point to where the two neighbouring lines explain the points best.

    IEPF's farthest point from a chord is near a corner, not always on it, and at an obtuse
    corner the other wall's first points sit close to the line and bias the fit. Each pair
    of pieces sharing a split point is refitted on its cores (the 25 % of points nearest the
    split left out), and the break goes where the summed squared residuals are smallest.
    """
    for i in range(len(pieces) - 1):
        a0, a1 = pieces[i]
        b0, b1 = pieces[i + 1]
        na, nb = a1 - a0 + 1, b1 - b0 + 1
        if a1 != b0 or na < min_points or nb < min_points:
            continue
        cut_a, cut_b = max(2, na // 4), max(2, nb // 4)
        rho_a, al_a = _fit(pts[a0:a1 + 1 - cut_a], False)
        rho_b, al_b = _fit(pts[b0 + cut_b:b1 + 1], False)
        window = np.arange(a1 + 1 - cut_a, b0 + cut_b + 1)     # a's last cut_a points, then b's next cut_b
        res_a = _sse_prefix(pts, window, rho_a, al_a)
        res_b = _sse_prefix(pts, window, rho_b, al_b)
        w = window.shape[0]
        # cost[k]: window[:k] go to a, window[k:] to b
        tails = np.zeros(w + 1)
        for k in range(w - 1, -1, -1):
            tails[k] = tails[k + 1] + res_b[k]
        best_k, best = 0, math.inf
        head = 0.0
        for k in range(w + 1):
            cost = head + tails[k]
            if cost < best:
                best, best_k = cost, k
            if k < w:
                head += res_a[k]
        pieces[i] = (a0, window[0] + best_k - 1)
        pieces[i + 1] = (window[0] + best_k, b1)


@njit(cache=True, nogil=True)
def _trim_corner(pts, a, b):
    """Drop end points whose residual to the piece's own fit is an outlier (a corner's other wall)."""
    for _ in range(3):
        n = b - a + 1
        if n < 4:
            return a, b
        rho, alpha = _fit(pts[a:b + 1], False)
        res = np.abs(pts[a:b + 1, 0] * math.cos(alpha) + pts[a:b + 1, 1] * math.sin(alpha) - rho)
        spread = 3.0 * max(np.median(res) * 1.4826, 1e-4)
        lo, hi = 0, n
        while lo < hi - 2 and res[lo] > spread:
            lo += 1
        while hi - 2 > lo and res[hi - 1] > spread:
            hi -= 1
        if lo == 0 and hi == n:
            return a, b
        a, b = a + lo, a + hi - 1
    return a, b


@njit(cache=True, nogil=True)
def _collinear(sa, sb, merge_rho_m, merge_alpha_rad, merge_gap_m):
    """Same line within the two fits' uncertainty plus the merge tolerances, extents close along it."""
    d_alpha = sa[1] - sb[1]
    d_alpha -= _TWO_PI * np.round(d_alpha / _TWO_PI)
    d_rho = sa[0] - sb[0]
    sign = 1.0
    if abs(d_alpha) > math.pi / 2:   # the same line seen with the normal flipped (ρ near 0)
        d_alpha += math.pi
        d_alpha -= _TWO_PI * np.round(d_alpha / _TWO_PI)
        d_rho = sa[0] + sb[0]
        sign = -1.0
    # Mahalanobis distance of (d_rho, d_alpha) under the summed 2x2 covariance, in closed form
    c_rr = sa[6] + sb[6] + merge_rho_m ** 2
    c_ra = sa[7] + sign * sb[7]
    c_aa = sa[9] + sb[9] + merge_alpha_rad ** 2
    det = c_rr * c_aa - c_ra * c_ra
    if (c_aa * d_rho * d_rho - 2.0 * c_ra * d_rho * d_alpha + c_rr * d_alpha * d_alpha) > _CHI2_2DOF_99 * det:
        return False
    # Gap between the two extents measured along a's line
    tx, ty = -math.sin(sa[1]), math.cos(sa[1])
    a0, a1 = sa[2] * tx + sa[3] * ty, sa[4] * tx + sa[5] * ty
    b0, b1 = sb[2] * tx + sb[3] * ty, sb[4] * tx + sb[5] * ty
    gap = max(min(a0, a1), min(b0, b1)) - min(max(a0, a1), max(b0, b1))
    return gap <= merge_gap_m


@njit(cache=True, nogil=True)
def _extract(pts, r, increment, regression, range_sigma_m, min_gap_m, incidence_rad, split_m, min_points,
             min_length_m, merge_rho_m, merge_alpha_rad, merge_gap_m):
    """extract_segments' steps; one row per segment (see the comment above)."""
    n = pts.shape[0]
    step = min(max(increment, 1e-6), 0.5 * incidence_rad)
    gain = math.sin(step) / math.sin(incidence_rad - step)
    pieces = [(0, 0)]
    pieces.clear()
    # Adaptive clustering, seed 001 §4.1.1: the beam-to-beam step along a wall at incidence λ
    start = 0
    for i in range(1, n + 1):
        if i < n and math.hypot(pts[i, 0] - pts[i - 1, 0], pts[i, 1] - pts[i - 1, 1]) <= \
                min_gap_m + min(r[i - 1], r[i]) * gain:
            continue
        if i - start >= min_points:
            # IEPF splitting of the cluster, pieces in beam order, breaks refined, corners trimmed
            found = [(0, 0)]
            found.clear()
            _split(pts, start, i - 1, split_m, found)
            found.sort()
            _refine_breaks(pts, found, min_points)
            for a, b in found:
                if b - a + 1 >= min_points:
                    a, b = _trim_corner(pts, a, b)
                    if b - a + 1 >= min_points:
                        pieces.append((a, b))
        start = i
    # Fit each piece, then merge collinear neighbours by refitting
    members = []
    rows = []
    for a, b in pieces:
        idx = np.arange(a, b + 1)
        row = np.empty(11)
        _segment(pts[idx], regression, range_sigma_m, row)
        members.append(idx)
        rows.append(row)
    merged = True
    while merged and len(rows) > 1:
        merged = False
        for i in range(len(rows)):
            for j in range(i + 1, len(rows)):
                if not _collinear(rows[i], rows[j], merge_rho_m, merge_alpha_rad, merge_gap_m):
                    continue
                idx = np.union1d(members[i], members[j])
                row = np.empty(11)
                _segment(pts[idx], regression, range_sigma_m, row)
                # A merge must still be one straight wall: the refit may not bend
                if _line_residual_max(pts, idx, row[0], row[1]) > split_m:
                    continue
                rows[i], members[i] = row, idx
                rows.pop(j)
                members.pop(j)
                merged = True
                break
            if merged:
                break
    firsts = np.array([m[0] for m in members]) if len(members) else np.zeros(0, np.int64)
    out = np.zeros((0, 11))
    keep = []
    for k in np.argsort(firsts, kind="mergesort"):
        row = rows[k]
        length = math.hypot(row[4] - row[2], row[5] - row[3])
        if row[10] >= min_points and length >= min_length_m:
            keep.append(row)
    if len(keep):
        out = np.empty((len(keep), 11))
        for k in range(len(keep)):
            out[k] = keep[k]
    return out


__all__ = ["ExtractionParams", "LineFit", "LineSegment", "extract_segments", "fit_line",
           "line_covariance", "line_pose_jacobian", "normalise_line", "segment_from_points",
           "transform_segment"]
