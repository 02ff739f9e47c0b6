"""Covariance Intersection of two estimates of the same increment (seed 000 eqs. 1-8).

CI fuses estimates whose cross-correlation is unknown -- here the wheel
odometry increment and the scan-matching increment, which share the robot's
motion -- without becoming over-confident:

    Pzz^-1 = w Paa^-1 + (1 - w) Pbb^-1
    z      = Pzz (w Paa^-1 a + (1 - w) Pbb^-1 b)

with w in [0, 1] minimising trace(Pzz) or det(Pzz). Worked in information
form so a degenerate scan match (a corridor: no information along it) fuses
cleanly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numba import njit


class CiCriterion(str, Enum):
    trace = "trace"
    determinant = "determinant"


@dataclass(frozen=True)
class FusedEstimate:
    mean: np.ndarray          # (3,) x, y (m), theta (rad)
    covariance: np.ndarray    # (3, 3)
    information: np.ndarray   # (3, 3)
    omega: float              # weight of estimate a


def covariance_intersection(a, info_a, b, info_b, criterion: CiCriterion = CiCriterion.trace) -> FusedEstimate:
    """CI of (a, info_a) and (b, info_b); a and b (3,) poses, infos (3, 3) information matrices.

    The heading is fused as a difference about b, so wrapping cannot bite.
    """
    a, b = np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float)
    ia, ib = np.ascontiguousarray(info_a, dtype=float), np.ascontiguousarray(info_b, dtype=float)
    z, pzz, izz = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    w = _fuse(a, ia, b, ib, criterion is CiCriterion.trace, z, pzz, izz)
    return FusedEstimate(mean=z, covariance=pzz, information=izz, omega=w)


@njit(cache=True, nogil=True)
def _criterion(w, ia, ib, trace):
    """trace(Pzz) or log det(Pzz) at weight w, from Izz's determinant and adjugate (Pzz = Izz⁻¹);
    inf where Izz is singular: its smallest eigenvalue at most 1e-12 of its largest."""
    m = w * ia + (1.0 - w) * ib
    a, b, c, d, e, f = m[0, 0], 0.5 * (m[0, 1] + m[1, 0]), 0.5 * (m[0, 2] + m[2, 0]), m[1, 1], \
        0.5 * (m[1, 2] + m[2, 1]), m[2, 2]
    minors = (d * f - e * e) + (a * f - c * c) + (a * d - b * b)
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    # det / minors is at most the smallest eigenvalue and the trace at least the largest, so only
    # when their ratio is small can Izz be singular: then the eigenvalues decide
    if not det > 1e-6 * (a + d + f) * minors:
        evals = np.linalg.eigvalsh(0.5 * (m + m.T))
        if evals[0] <= 1e-12 * max(evals[-1], 1e-300):
            return np.inf
        if trace:
            return 1.0 / max(evals[0], 1e-300) + 1.0 / max(evals[1], 1e-300) + 1.0 / max(evals[2], 1e-300)
        return -(math.log(max(evals[0], 1e-300)) + math.log(max(evals[1], 1e-300)) + math.log(max(evals[2], 1e-300)))
    return minors / det if trace else -math.log(det)


@njit(cache=True, nogil=True)
def _fuse(a, ia, b, ib, trace, z, pzz, izz):
    """CI's weight on a grid of 41, refined by a parabola through the best three; fills the fused
    mean z (3,), covariance and information (3, 3); returns the weight of a."""
    n = 41
    costs = np.empty(n)
    for k in range(n):
        costs[k] = _criterion(k / (n - 1.0), ia, ib, trace)
    k = int(np.argmin(costs))
    step = 1.0 / (n - 1.0)
    w = k * step
    if 0 < k < n - 1 and math.isfinite(costs[k - 1]) and math.isfinite(costs[k]) and math.isfinite(costs[k + 1]):
        c0, c1, c2 = costs[k - 1], costs[k], costs[k + 1]
        denom = c0 - 2.0 * c1 + c2
        if denom > 0:
            w = min(max(w + 0.5 * step * (c0 - c2) / denom, (k - 1) * step), (k + 1) * step)
    izz[:, :] = w * ia + (1.0 - w) * ib
    p = np.linalg.inv(izz)
    d = a - b
    d[2] = (d[2] + math.pi) % (2.0 * math.pi) - math.pi
    # eq. (4) written about b
    z[:] = b + p @ (w * (ia @ d))
    z[2] = (z[2] + math.pi) % (2.0 * math.pi) - math.pi
    pzz[:, :] = 0.5 * (p + p.T)
    return w
