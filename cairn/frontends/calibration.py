"""Online calibration of systematic odometry error from scan matching.

Wheel odometry is biased in ways a zero-mean noise model cannot describe: a
wheel diameter off by 1 % stretches every corridor by 1 %, a wheelbase error
scales every turn, unequal wheels add heading drift per metre (Borenstein's
UMBmark error classes). Where scan matching constrains the motion well, its
increments reveal these biases; a recursive least-squares fit with
forgetting tracks

    d_true  = s * d_odom                      (translation scale)
    dθ_true = a * dθ_odom + b * |d_odom|      (turn scale, drift rad/m)

and the corrected odometry is what gets fused with scan matching -- so in
a corridor, where scan matching says nothing along the walls, the distance
travelled comes from calibrated wheels.

The fit regresses the *odometry* on the *match* (odometry = f(match) + noise)
and inverts it, not the other way round: the random error of a keyframe's
odometry is several per cent of the motion, a well-conditioned match's a
fraction of that, and least squares is only unbiased when the regressor is
the precise one. Regressing match on odometry attenuates the slope by
1 / (1 + var(odometry noise) / d^2) -- a 1-2 % short map at high odometry
noise, every corridor shrunk by the calibration meant to fix it. The odometry
distance enters as its projection on the matched direction, so the sideways
noise does not lengthen it either.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CalibrationLimits:
    min_samples: int = 20
    forgetting: float = 0.995
    scale_range: tuple[float, float] = (0.85, 1.15)
    max_drift_rad_per_m: float = 0.05
    min_conditioning: float = 0.2


class OdometryCalibrator:
    """Tracks (s, a, b) from pairs of odometry and well-conditioned scan-matching increments."""

    def __init__(self, limits: CalibrationLimits = CalibrationLimits()):
        self.limits = limits
        lam = 1e-3
        # Regularised normal equations, prior: no bias
        self._t = np.array([lam, lam])          # sum d_match^2, sum d_match d_odom   (d_odom = k d_match)
        self._r_A = lam * np.eye(2)              # of [dθ_match, |d_match|] -> dθ_odom  (dθ_odom = α dθ + β |d|)
        self._r_b = np.array([lam, 0.0])
        self.samples = 0

    @property
    def scale(self) -> float:
        """s in d_true = s d_odom: the inverse of the fitted odometry metres per metre k."""
        lo, hi = self.limits.scale_range
        return min(max(float(self._t[0] / self._t[1]), lo), hi)

    @property
    def turn(self) -> tuple[float, float]:
        """(a, b) in dθ_true = a dθ_odom + b |d_odom|, from the fitted dθ_odom = α dθ + β |d|."""
        (p, q), (r, t) = self._r_A.tolist()
        u, v = self._r_b.tolist()
        det = p * t - q * r                     # the regularised normal equations are positive definite
        alpha, beta = (t * u - q * v) / det, (p * v - r * u) / det
        lo, hi = self.limits.scale_range
        m = self.limits.max_drift_rad_per_m
        a = min(max(1.0 / alpha if alpha > 0 else 1.0, lo), hi)
        return a, min(max(-beta * self.scale * a, -m), m)

    @property
    def active(self) -> bool:
        return self.samples >= self.limits.min_samples

    def update(self, delta_odom, delta_match, information) -> bool:
        """Learn from one pair; information (3, 3) of the match decides whether it is trustworthy."""
        ev = np.linalg.eigvalsh(0.5 * (information[:2, :2] + information[:2, :2].T))
        if ev[0] <= self.limits.min_conditioning * ev[-1]:
            return False                         # a corridor: the match does not see the distance
        f = self.limits.forgetting
        d_m = float(np.hypot(delta_match[0], delta_match[1]))
        # odometry distance along the matched direction (unbiased by sideways noise)
        d_o = float(delta_odom[0] * delta_match[0] + delta_odom[1] * delta_match[1]) / d_m if d_m > 0 else 0.0
        self._t = f * self._t + np.array([d_m * d_m, d_m * d_o])
        x = np.array([float(delta_match[2]), d_m])
        self._r_A = f * self._r_A + np.outer(x, x)
        self._r_b = f * self._r_b + x * float(delta_odom[2])
        self.samples += 1
        return True

    def correct(self, delta_odom) -> np.ndarray:
        """The odometry increment (3,) with the learnt systematic error removed (identity until active)."""
        d = np.asarray(delta_odom, float)
        if not self.active:
            return d.copy()
        s = self.scale
        a, b = self.turn
        x, y, th = d.tolist()
        return np.array([s * x, s * y, (a * th + b * math.hypot(x, y) + math.pi) % (2.0 * math.pi) - math.pi])

    def summary(self) -> dict:
        a, b = self.turn
        return {"samples": self.samples, "active": self.active, "scale": round(self.scale, 5),
                "turn_scale": round(a, 5), "drift_rad_per_m": round(b, 6)}
