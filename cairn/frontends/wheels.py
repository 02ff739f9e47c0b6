"""Differential-drive odometry from raw wheel encoder ticks and IMU yaw rate (seed 002 §3.1-3.2).

Wheel messages carry *cumulative* tick counts; each pair of consecutive wheel
messages is one motion step. Its travelled distance comes from the wheels,
its heading change from the IMU yaw rate integrated over the step when the IMU
stream covers it (else from the wheels' difference). The step is integrated
exactly for constant linear and angular velocity (the sinc model), and the
pose covariance is propagated through the model's Jacobians.

Outputs are the robot's cumulative pose in its odom frame, ``odom2base``
(x m, y m, theta rad), starting at zero at the first wheel message, with its
(3, 3) covariance in the odom frame, as nav_msgs/Odometry reports them.

Noise model, per step of duration dt between wheel stamps:

* each wheel's distance d_w has variance sigma_wheel_frac² * |d_w| * 1 m + sigma_wheel_floor_m²,
  the two wheels independent: a random walk in distance (Chong & Kleeman's model), so after
  one metre a wheel's sigma is sigma_wheel_frac of it, and a drive's covariance is the same
  whatever the encoders' message rate. (A sigma proportional to each step's own distance
  would shrink the covariance of a metre as 1/sqrt(rate): at 40 Hz a metre driven in three
  seconds would claim 0.7 % where the wheels err by 5 %.) Systematic error -- a wheel
  diameter off, a track width off -- is what the pipeline's odometry calibration learns;
* sideways slip has variance sigma_slip_frac² * |d| * 1 m, the same random walk;
* the IMU heading change is the integral of a yaw rate with white noise of
  density sigma_yaw_rate_rad_s (rad/s/sqrt(Hz)), so var(dθ) = sigma_yaw_rate² * dt,
  independent of the wheels (gyro bias is not modelled).

Synchronisation is deterministic and data-driven: until the first IMU message
arrives, steps use the wheels alone. Once an IMU stream exists, a step waits
until the IMU covers its end stamp; if the newest wheel message is more than
``max_imu_lag_s`` past a waiting step (the IMU stalled or stopped), that step
is integrated from the wheels alone. A step that starts before the first IMU
sample also uses the wheels alone.

Tick counters that wrap around (e.g. 16-bit encoders) are unwrapped when
``tick_rollover`` gives the counter's modulus; without it, counts must be
monotone cumulative numbers (the driver unwraps them).
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from typing import NamedTuple

import numpy as np

from cairn.frontends.errors import FrontendError
from cairn.frontends.pose2d import wrap_angle

REFERENCE_LENGTH_M = 1.0   # the sigma fractions are a wheel's sigma after this distance
MAX_IMU_SAMPLES = 20_000   # IMU samples kept while no wheel step needs them (about 200 s at 100 Hz)


class OdometryOut(NamedTuple):
    """One emitted odometry pose: stamp s, odom2base (3,), covariance (3, 3) in the odom frame."""

    stamp: float
    pose: np.ndarray
    covariance: np.ndarray
    transition: np.ndarray    # (3, 3) cumulative d pose / d pose_0, so increments get exact noise


class _Step(NamedTuple):
    t0: float
    t1: float
    left_m: float
    right_m: float


def sinc(u: float) -> float:
    """sin(u) / u, 1 at 0 (numpy's ``np.sinc`` is the normalised sin(πx)/(πx))."""
    if abs(u) < 1e-4:
        return 1.0 - u * u / 6.0
    return math.sin(u) / u


def sinc_derivative(u: float) -> float:
    """d/du of sin(u) / u."""
    if abs(u) < 1e-4:
        return -u / 3.0
    return (u * math.cos(u) - math.sin(u)) / (u * u)


def arc_step(pose, distance_m: float, dtheta_rad: float) -> np.ndarray:
    """Pose after driving ``distance_m`` along an arc turning ``dtheta_rad`` (seed 002 §3.2).

    Exact for constant linear and angular velocity over the step:
    dx = d·sinc(dθ/2)·cos(θ + dθ/2), dy = d·sinc(dθ/2)·sin(θ + dθ/2).
    """
    half = 0.5 * dtheta_rad
    chord = distance_m * sinc(half)
    heading = pose[2] + half
    return np.array([pose[0] + chord * math.cos(heading),
                     pose[1] + chord * math.sin(heading),
                     float(wrap_angle(pose[2] + dtheta_rad))])


def arc_jacobians(pose, distance_m: float, dtheta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`arc_step` w.r.t. the pose (3, 3) and w.r.t. (distance, dθ) (3, 2)."""
    half = 0.5 * dtheta_rad
    s, ds = sinc(half), sinc_derivative(half)
    c, n = math.cos(pose[2] + half), math.sin(pose[2] + half)
    d = distance_m
    f_pose = np.array([[1.0, 0.0, -d * s * n],
                       [0.0, 1.0, d * s * c],
                       [0.0, 0.0, 1.0]])
    f_input = np.array([[s * c, 0.5 * d * (ds * c - s * n)],
                        [s * n, 0.5 * d * (ds * n + s * c)],
                        [0.0, 1.0]])
    return f_pose, f_input


class WheelImuOdometry:
    """Integrates wheel ticks (and IMU yaw rate) into odom-frame poses with covariance.

    Each stream must arrive in increasing stamp order; the two streams may
    interleave arbitrarily (separate batches, different rates).
    """

    def __init__(self, wheel_diameter_m: float, ticks_per_revolution: float, track_width_m: float,
                 sigma_wheel_frac: float = 0.02, sigma_wheel_floor_m: float = 0.0005,
                 sigma_yaw_rate_rad_s: float = 0.005, use_imu_yaw: bool = True,
                 max_imu_lag_s: float = 0.5, tick_rollover: float | None = None,
                 sigma_slip_frac: float = 0.0):
        for name, value in (("wheel_diameter_m", wheel_diameter_m), ("ticks_per_revolution", ticks_per_revolution),
                            ("track_width_m", track_width_m)):
            if not (math.isfinite(value) and value > 0):
                raise FrontendError(f"{name} must be a positive finite number, got {value!r}")
        if tick_rollover is not None and not tick_rollover > 0:
            raise FrontendError(f"tick_rollover must be positive, got {tick_rollover!r}")
        self.metres_per_tick = math.pi * wheel_diameter_m / ticks_per_revolution
        self.track_width_m = float(track_width_m)
        self.sigma_wheel_frac = float(sigma_wheel_frac)
        self.sigma_wheel_floor_m = float(sigma_wheel_floor_m)
        self.sigma_yaw_rate_rad_s = float(sigma_yaw_rate_rad_s)
        self.sigma_slip_frac = float(sigma_slip_frac)
        self.use_imu_yaw = bool(use_imu_yaw)
        self.max_imu_lag_s = float(max_imu_lag_s)
        self.tick_rollover = tick_rollover
        self._last_wheels: tuple[float, float, float] | None = None   # stamp, left, right ticks
        self._pending: deque[_Step] = deque()
        self._imu_stamps: list[float] = []
        self._imu_rates: list[float] = []
        self._pose = np.zeros(3)
        self._cov = np.zeros((3, 3))
        self._phi = np.eye(3)                 # product of the steps' pose Jacobians
        self.steps_with_imu = 0
        self.steps_wheels_only = 0

    @classmethod
    def from_config(cls, config) -> WheelImuOdometry:
        """From a :class:`cairn.graph.config.WheelConfig` (or anything with its fields)."""
        return cls(config.wheel_diameter_m, config.ticks_per_revolution, config.track_width_m,
                   config.sigma_wheel_frac, config.sigma_wheel_floor_m, config.sigma_yaw_rate_rad_s,
                   config.use_imu_yaw, sigma_slip_frac=config.sigma_slip_frac)

    # ------------------------------------------------------------------ input
    @property
    def pose(self) -> np.ndarray:
        """odom2base (3,) after the last integrated step."""
        return self._pose.copy()

    @property
    def covariance(self) -> np.ndarray:
        """(3, 3) covariance of :attr:`pose`, odom frame."""
        return self._cov.copy()

    @property
    def steps_pending(self) -> int:
        """Wheel steps waiting for the IMU to cover them."""
        return len(self._pending)

    def add_wheels(self, stamp: float, left_ticks: float, right_ticks: float) -> list[OdometryOut]:
        """Cumulative encoder counts at ``stamp``; returns the poses this completes, oldest first.

        The first message defines the odom frame's origin and is returned at once
        (zero pose, zero covariance).
        """
        stamp, left, right = float(stamp), float(left_ticks), float(right_ticks)
        if not all(math.isfinite(v) for v in (stamp, left, right)):
            raise FrontendError(f"wheel message must be finite, got {(stamp, left, right)!r}")
        if self._last_wheels is None:
            self._last_wheels = (stamp, left, right)
            return [OdometryOut(stamp, self._pose.copy(), self._cov.copy(), self._phi.copy())]
        t0, left0, right0 = self._last_wheels
        if stamp <= t0:
            raise FrontendError(f"wheel stamp {stamp} is not after {t0}")
        self._last_wheels = (stamp, left, right)
        self._pending.append(_Step(t0, stamp, self._tick_delta(left - left0) * self.metres_per_tick,
                                   self._tick_delta(right - right0) * self.metres_per_tick))
        return self._drain()

    def add_imu(self, stamp: float, yaw_rate_rad_s: float) -> list[OdometryOut]:
        """IMU yaw rate (rad/s, counter-clockwise) at ``stamp``; returns the poses it completes."""
        stamp, rate = float(stamp), float(yaw_rate_rad_s)
        if not (math.isfinite(stamp) and math.isfinite(rate)):
            raise FrontendError(f"imu message must be finite, got {(stamp, rate)!r}")
        if self._imu_stamps and stamp <= self._imu_stamps[-1]:
            raise FrontendError(f"imu stamp {stamp} is not after {self._imu_stamps[-1]}")
        self._imu_stamps.append(stamp)
        self._imu_rates.append(rate)
        return self._drain()

    # ------------------------------------------------------------- processing
    def _tick_delta(self, delta: float) -> float:
        if self.tick_rollover is None:
            return delta
        m = self.tick_rollover
        return (delta + 0.5 * m) % m - 0.5 * m

    def _drain(self) -> list[OdometryOut]:
        """Integrate every pending step whose heading source is decided, in order."""
        out = []
        newest = self._last_wheels[0] if self._last_wheels else -math.inf
        while self._pending:
            step = self._pending[0]
            dtheta_imu = None
            if self.use_imu_yaw and self._imu_stamps:
                if self._imu_stamps[0] <= step.t0 and self._imu_stamps[-1] >= step.t1:
                    dtheta_imu = self._integrate_imu(step.t0, step.t1)
                elif self._imu_stamps[0] <= step.t0 and newest - step.t1 < self.max_imu_lag_s:
                    break  # wait for the IMU to cover this step
                # else: the IMU started after this step, or lags too far: wheels alone
            self._pending.popleft()
            self._integrate(step, dtheta_imu)
            out.append(OdometryOut(step.t1, self._pose.copy(), self._cov.copy(), self._phi.copy()))
        self._prune_imu()
        return out

    def _integrate_imu(self, t0: float, t1: float) -> float:
        """∫ yaw rate dt over [t0, t1]: trapezoid rule, interpolated at both ends."""
        ts, ws = self._imu_stamps, self._imu_rates
        i0, i1 = bisect.bisect_right(ts, t0), bisect.bisect_left(ts, t1)
        t = np.array([t0, *ts[i0:i1], t1])
        w = np.array([0.0, *ws[i0:i1], 0.0])
        w[0] = np.interp(t0, ts[max(i0 - 1, 0):i0 + 1], ws[max(i0 - 1, 0):i0 + 1])
        w[-1] = np.interp(t1, ts[max(i1 - 1, 0):i1 + 1], ws[max(i1 - 1, 0):i1 + 1])
        return float(np.sum(0.5 * (w[1:] + w[:-1]) * np.diff(t)))

    def _integrate(self, step: _Step, dtheta_imu: float | None) -> None:
        """Advance pose and covariance by one step (seed 002 §3.2 with first-order propagation)."""
        dl, dr, b = step.left_m, step.right_m, self.track_width_m
        distance = 0.5 * (dl + dr)
        var_l = self._random_walk(self.sigma_wheel_frac, dl)
        var_r = self._random_walk(self.sigma_wheel_frac, dr)
        if dtheta_imu is not None:
            # d from the wheels, dθ from the gyro: independent inputs
            dtheta = dtheta_imu
            q_input = np.diag([0.25 * (var_l + var_r), self.sigma_yaw_rate_rad_s ** 2 * (step.t1 - step.t0)])
            self.steps_with_imu += 1
        else:
            # d = (dR + dL)/2, dθ = (dR - dL)/b, both from the same two wheels: correlated
            dtheta = (dr - dl) / b
            m = np.array([[0.5, 0.5], [-1.0 / b, 1.0 / b]])
            q_input = m @ np.diag([var_l, var_r]) @ m.T
            self.steps_wheels_only += 1
        f_pose, f_input = arc_jacobians(self._pose, distance, dtheta)
        self._pose = arc_step(self._pose, distance, dtheta)
        # Lateral slip: a differential drive cannot move sideways, real wheels on real floors do
        heading = self._pose[2] + 0.5 * dtheta
        side = np.array([-math.sin(heading), math.cos(heading), 0.0])
        slip = self._random_walk(self.sigma_slip_frac, distance) * np.outer(side, side)
        cov = f_pose @ self._cov @ f_pose.T + f_input @ q_input @ f_input.T + slip
        self._cov = 0.5 * (cov + cov.T)
        self._phi = f_pose @ self._phi

    def _random_walk(self, sigma_frac: float, distance_m: float) -> float:
        """Variance of one step's distance error: sigma_frac of the distance after one metre, growing
        with the distance, plus the per-message floor."""
        return sigma_frac ** 2 * abs(distance_m) * REFERENCE_LENGTH_M + self.sigma_wheel_floor_m ** 2

    def _prune_imu(self) -> None:
        """Forget IMU samples no future step can need (one before the next step's start stays)."""
        if not self._imu_stamps:
            return
        start = self._pending[0].t0 if self._pending else (self._last_wheels[0] if self._last_wheels else None)
        cut = len(self._imu_stamps) - MAX_IMU_SAMPLES
        if start is not None:
            cut = max(cut, bisect.bisect_right(self._imu_stamps, start) - 1)
        if cut > 64 or len(self._imu_stamps) > MAX_IMU_SAMPLES:
            del self._imu_stamps[:cut], self._imu_rates[:cut]
