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

from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.optimize import minimize_scalar

from frontends.pose2d import wrap_angle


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
    a, b = np.asarray(a, float), np.asarray(b, float)
    ia, ib = np.asarray(info_a, float), np.asarray(info_b, float)

    def cost(w: float) -> float:
        izz = w * ia + (1.0 - w) * ib
        evals = np.linalg.eigvalsh(izz)
        if evals[0] <= 1e-12 * max(evals[-1], 1e-300):
            return np.inf
        if criterion is CiCriterion.trace:
            return float(np.sum(1.0 / evals))          # trace(Pzz)
        return float(-np.sum(np.log(evals)))           # log det(Pzz)

    res = minimize_scalar(cost, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-4})
    w = float(res.x)
    # the ends of the interval are not probed by the bounded search
    for end in (0.0, 1.0):
        if cost(end) < cost(w):
            w = end
    izz = w * ia + (1.0 - w) * ib
    pzz = np.linalg.inv(izz)
    d = a - b
    d[2] = float(wrap_angle(d[2]))
    z = b + pzz @ (w * ia @ d)          # eq. (4) written about b
    z[2] = float(wrap_angle(z[2]))
    return FusedEstimate(mean=z, covariance=0.5 * (pzz + pzz.T), information=izz, omega=w)
