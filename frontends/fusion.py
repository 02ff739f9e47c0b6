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

    # Evaluate the criterion on a grid of w at once, then refine by a parabola
    grid = np.linspace(0.0, 1.0, 41)
    costs = _criterion(grid, ia, ib, criterion)
    k = int(np.argmin(costs))
    w = float(grid[k])
    if 0 < k < grid.size - 1 and np.all(np.isfinite(costs[k - 1:k + 2])):
        c0, c1, c2 = costs[k - 1:k + 2]
        denom = c0 - 2.0 * c1 + c2
        if denom > 0:
            w = float(np.clip(w + 0.5 * (grid[1] - grid[0]) * (c0 - c2) / denom, grid[k - 1], grid[k + 1]))
    izz = w * ia + (1.0 - w) * ib
    pzz = np.linalg.inv(izz)
    d = a - b
    d[2] = float(wrap_angle(d[2]))
    z = b + pzz @ (w * ia @ d)          # eq. (4) written about b
    z[2] = float(wrap_angle(z[2]))
    return FusedEstimate(mean=z, covariance=0.5 * (pzz + pzz.T), information=izz, omega=w)


def _criterion(ws: np.ndarray, ia: np.ndarray, ib: np.ndarray, criterion: CiCriterion) -> np.ndarray:
    """trace(Pzz) or log det(Pzz) for each w in ``ws``; inf where Izz is singular."""
    izz = ws[:, None, None] * ia + (1.0 - ws)[:, None, None] * ib
    evals = np.linalg.eigvalsh(izz)
    bad = evals[:, 0] <= 1e-12 * np.maximum(evals[:, -1], 1e-300)
    evals = np.maximum(evals, 1e-300)
    out = np.sum(1.0 / evals, axis=1) if criterion is CiCriterion.trace else -np.sum(np.log(evals), axis=1)
    return np.where(bad, np.inf, out)
