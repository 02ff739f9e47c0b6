"""Odometry: interpolation at scan stamps, motion-dependent increment noise, compounding.

Poses are the robot's cumulative pose in its odom frame, ``odom2base`` (x, y, theta).
Increment covariances are expressed in the frame of the increment's *start*
pose, in the (x, y, theta) parametrisation of seed 000 eqs. (9)-(11).
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from frontends.errors import FrontendError
from frontends.pose2d import between, compose, compose_jacobians, wrap_angle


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


class OdometryBuffer:
    """Time-ordered odometry poses, interpolated at arbitrary stamps.

    Odometry must arrive in increasing stamp order (the server guarantees it).
    """

    def __init__(self, keep_s: float = 120.0):
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._covs: list[np.ndarray | None] = []
        self._keep_s = keep_s

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def latest_stamp(self) -> float | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp: float, pose, covariance=None) -> None:
        if self._stamps and stamp <= self._stamps[-1]:
            raise FrontendError(f"odometry stamp {stamp} not after {self._stamps[-1]}")
        self._stamps.append(float(stamp))
        self._poses.append(np.asarray(pose, dtype=float))
        self._covs.append(None if covariance is None else np.asarray(covariance, dtype=float))

    def covers(self, stamp: float) -> bool:
        return bool(self._stamps) and self._stamps[-1] >= stamp

    def interpolate(self, stamp: float) -> tuple[np.ndarray, np.ndarray | None]:
        """odom2base (3,) at ``stamp`` and the pose covariance there if the robot reported one.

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
        cov = None if c0 is None or c1 is None else c0 + f * (c1 - c0)
        return pose, cov

    def prune(self, before_stamp: float) -> None:
        """Drop messages older than needed to interpolate at ``before_stamp``."""
        cut = bisect.bisect_left(self._stamps, before_stamp - self._keep_s) - 1
        if cut > 0:
            del self._stamps[:cut], self._poses[:cut], self._covs[:cut]


def increment_with_covariance(odom_a, cov_a, odom_b, cov_b, noise: AlphaNoise) -> tuple[np.ndarray, np.ndarray]:
    """Increment a2b (3,) between two odometry poses and its start-frame covariance.

    When the robot reported pose covariances, the increment's covariance is
    their growth rotated into the start frame (kept only if positive
    definite); otherwise the motion-dependent alpha model.
    """
    delta = between(odom_a, odom_b)
    if cov_a is not None and cov_b is not None:
        c, s = np.cos(odom_a[2]), np.sin(odom_a[2])
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        grown = rot @ (cov_b - cov_a) @ rot.T
        grown = 0.5 * (grown + grown.T)
        if np.all(np.linalg.eigvalsh(grown) > 0):
            return delta, grown
    return delta, noise.covariance(delta)
