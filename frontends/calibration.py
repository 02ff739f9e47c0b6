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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.pose2d import wrap_angle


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
        self._t = np.array([lam, lam])          # sum w d_odom^2, sum w d_odom d_true (scale prior: 1)
        self._r_A = lam * np.eye(2)              # normal equations of [dθ_odom, |d|] -> dθ_true
        self._r_b = np.array([lam, 0.0])
        self.samples = 0

    @property
    def scale(self) -> float:
        return float(np.clip(self._t[1] / self._t[0], *self.limits.scale_range))

    @property
    def turn(self) -> tuple[float, float]:
        a, b = np.linalg.solve(self._r_A, self._r_b)
        lo, hi = self.limits.scale_range
        m = self.limits.max_drift_rad_per_m
        return float(np.clip(a, lo, hi)), float(np.clip(b, -m, m))

    @property
    def active(self) -> bool:
        return self.samples >= self.limits.min_samples

    def update(self, delta_odom, delta_match, information) -> bool:
        """Learn from one pair; information (3, 3) of the match decides whether it is trustworthy."""
        ev = np.linalg.eigvalsh(0.5 * (information[:2, :2] + information[:2, :2].T))
        if ev[0] <= self.limits.min_conditioning * ev[-1]:
            return False                         # a corridor: the match does not see the distance
        f = self.limits.forgetting
        d_o = float(np.hypot(delta_odom[0], delta_odom[1]))
        d_m = float(np.hypot(delta_match[0], delta_match[1]))
        self._t = f * self._t + np.array([d_o * d_o, d_o * d_m])
        x = np.array([float(delta_odom[2]), d_o])
        self._r_A = f * self._r_A + np.outer(x, x)
        self._r_b = f * self._r_b + x * float(delta_match[2])
        self.samples += 1
        return True

    def correct(self, delta_odom) -> np.ndarray:
        """The odometry increment (3,) with the learnt systematic error removed (identity until active)."""
        d = np.asarray(delta_odom, float)
        if not self.active:
            return d.copy()
        s = self.scale
        a, b = self.turn
        dist = float(np.hypot(d[0], d[1]))
        return np.array([s * d[0], s * d[1], float(wrap_angle(a * d[2] + b * dist))])

    def summary(self) -> dict:
        a, b = self.turn
        return {"samples": self.samples, "active": self.active, "scale": round(self.scale, 5),
                "turn_scale": round(a, 5), "drift_rad_per_m": round(b, 6)}
