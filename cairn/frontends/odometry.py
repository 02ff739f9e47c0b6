"""Odometry: interpolation at scan stamps, motion-dependent increment noise, compounding.

Poses are the robot's cumulative pose in its odom frame, ``odom2base`` (x, y, theta).
Increment covariances are expressed in the frame of the increment's *start*
pose, in the (x, y, theta) parametrisation of seed 000 eqs. (9)-(11).
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from cairn.frontends.errors import FrontendError
from cairn.frontends.pose2d import between, compose, compose_jacobians, wrap_angle


@dataclass(frozen=True)
class AlphaNoise:
    """sigma_trans = a1 |d| + a2 |dθ| + floor_t;  sigma_rot = a3 |dθ| + a4 |d| + floor_r."""

    alpha1: float = 0.10
    alpha2: float = 0.02
    alpha3: float = 0.10
    alpha4: float = 0.05
    floor_trans_m: float = 0.005
    floor_rot_rad: float = 0.002

    def covariance(self, delta) -> np.ndarray:
        """Covariance (3, 3) of an increment ``delta`` (3,), start frame."""
        dist = float(np.hypot(delta[0], delta[1]))
        rot = abs(float(delta[2]))
        sig_t = self.alpha1 * dist + self.alpha2 * rot + self.floor_trans_m
        sig_r = self.alpha3 * rot + self.alpha4 * dist + self.floor_rot_rad
        return np.diag([sig_t ** 2, sig_t ** 2, sig_r ** 2])


def compound(a2b, cov_ab, b2c, cov_bc) -> tuple[np.ndarray, np.ndarray]:
    """a2c and its covariance from two independent increments (seed 000 eqs. 9-11)."""
    j1, j2 = compose_jacobians(a2b, b2c)
    a2c = compose(a2b, b2c)
    return a2c, j1 @ cov_ab @ j1.T + j2 @ cov_bc @ j2.T


def start_to_end_frame(delta, cov_start) -> np.ndarray:
    """Covariance of an increment re-expressed in its end frame (GTSAM's Pose2 tangent)."""
    c, s = np.cos(delta[2]), np.sin(delta[2])
    a = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return a @ cov_start @ a.T


class PoseUncertainty(NamedTuple):
    """Uncertainty of an odometry pose: covariance (3, 3) in the odom frame, and, when an
    integrator produced it, the cumulative transition Jacobian d pose / d pose_0 (3, 3).

    With the transition, the noise added between two poses a and b is exact to
    first order: Q_ab = P_b - Phi P_a Phi^T with Phi = T_b T_a^-1, whereas the
    bare difference P_b - P_a is not even positive definite once heading
    uncertainty has been turned into position uncertainty.
    """

    covariance: np.ndarray
    transition: np.ndarray | None = None


class OdometryBuffer:
    """Time-ordered odometry poses, interpolated at arbitrary stamps.

    Odometry must arrive in increasing stamp order (the server guarantees it).
    """

    def __init__(self, keep_s: float = 120.0):
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._covs: list[PoseUncertainty | None] = []
        self._keep_s = keep_s

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def latest_stamp(self) -> float | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp: float, pose, covariance=None, transition=None) -> None:
        """odom2base (3,) at ``stamp``; covariance (3, 3) odom frame and transition (3, 3), both optional."""
        if self._stamps and stamp <= self._stamps[-1]:
            raise FrontendError(f"odometry stamp {stamp} not after {self._stamps[-1]}")
        self._stamps.append(float(stamp))
        self._poses.append(np.asarray(pose, dtype=float))
        unc = None
        if covariance is not None:
            unc = PoseUncertainty(np.asarray(covariance, dtype=float),
                                  None if transition is None else np.asarray(transition, dtype=float))
        self._covs.append(unc)

    def covers(self, stamp: float) -> bool:
        return bool(self._stamps) and self._stamps[-1] >= stamp

    def interpolate(self, stamp: float) -> tuple[np.ndarray, PoseUncertainty | None]:
        """odom2base (3,) at ``stamp`` and the pose uncertainty there if the robot reported one.

        Linear in x, y and in the wrapped heading difference between the
        bracketing messages; held constant outside the buffered span.
        """
        if not self._stamps:
            raise FrontendError("no odometry yet")
        i = bisect.bisect_left(self._stamps, stamp)
        if i < len(self._stamps) and self._stamps[i] == stamp:
            return self._poses[i].copy(), self._covs[i]
        if i == 0:
            return self._poses[0].copy(), self._covs[0]
        if i == len(self._stamps):
            return self._poses[-1].copy(), self._covs[-1]
        t0, t1 = self._stamps[i - 1], self._stamps[i]
        p0, p1 = self._poses[i - 1], self._poses[i]
        f = (stamp - t0) / (t1 - t0)
        pose = np.array([p0[0] + f * (p1[0] - p0[0]),
                         p0[1] + f * (p1[1] - p0[1]),
                         float(wrap_angle(p0[2] + f * wrap_angle(p1[2] - p0[2])))])
        c0, c1 = self._covs[i - 1], self._covs[i]
        if c0 is None or c1 is None:
            return pose, None
        cov = c0.covariance + f * (c1.covariance - c0.covariance)
        tr = None
        if c0.transition is not None and c1.transition is not None:
            tr = c0.transition + f * (c1.transition - c0.transition)
        return pose, PoseUncertainty(cov, tr)

    def prune(self, before_stamp: float) -> None:
        """Drop messages older than needed to interpolate at ``before_stamp``."""
        cut = bisect.bisect_left(self._stamps, before_stamp - self._keep_s) - 1
        if cut > 0:
            del self._stamps[:cut], self._poses[:cut], self._covs[:cut]


def increment_with_covariance(odom_a, unc_a, odom_b, unc_b, noise: AlphaNoise) -> tuple[np.ndarray, np.ndarray]:
    """Increment a2b (3,) between two odometry poses and its start-frame covariance.

    unc_a, unc_b : PoseUncertainty, a (3, 3) covariance, or None.
    When both poses carry uncertainty, the increment's covariance is the noise
    added between them (exact with the integrator's transition Jacobians,
    the bare covariance growth otherwise), rotated into the start frame and
    kept only if positive definite; otherwise the motion-dependent alpha model.
    """
    delta = between(odom_a, odom_b)
    if unc_a is not None and unc_b is not None:
        unc_a, unc_b = (u if isinstance(u, PoseUncertainty) else PoseUncertainty(np.asarray(u, float))
                        for u in (unc_a, unc_b))
        if unc_a.transition is not None and unc_b.transition is not None:
            phi = unc_b.transition @ np.linalg.inv(unc_a.transition)
            added = unc_b.covariance - phi @ unc_a.covariance @ phi.T
        else:
            added = unc_b.covariance - unc_a.covariance
        c, s = np.cos(odom_a[2]), np.sin(odom_a[2])
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        grown = rot @ added @ rot.T
        grown = 0.5 * (grown + grown.T)
        if np.all(np.linalg.eigvalsh(grown) > 0):
            return delta, grown
    return delta, noise.covariance(delta)
