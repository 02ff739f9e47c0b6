"""Raw wheel-encoder and IMU streams synthesised from odometry poses, to exercise the wheel path.

The shared CARMEN logs carry only odometry poses. This inverts the
differential-drive model (seed 002 §3.2) so a replay can send what a robot's
encoders and gyro would have reported instead:

1. Between consecutive scans the robot turns on the spot towards the next
   logged position, drives straight to it and turns to the logged heading,
   each phase a third of the scan interval at constant velocity. Any pose
   increment (sideways noise included) is reached exactly this way, which a
   single constant-curvature arc cannot do.
2. Wheel messages at ``wheel_rate_hz`` sample the cumulative path length S and
   heading change H: left = (S − b·H/2)/m_per_tick, right = (S + b·H/2)/m_per_tick,
   rounded to integer ticks (rounding the cumulative count, so it never drifts).
3. IMU messages at ``imu_rate_hz`` carry the arc's yaw rate plus half the
   correction that would make the trapezoid integral of the samples meet H at
   that sample (a deadbeat loop), so the integrated heading follows H within
   one sample of a rate change instead of drifting at every scan.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cairn.frontends.pose2d import between, wrap_angle


@dataclass(frozen=True)
class WheelStreams:
    """Synthesised streams; stamps s, cumulative ticks, yaw rates rad/s."""

    wheel_stamps: np.ndarray     # (k,)
    left_ticks: np.ndarray       # (k,) integers as floats
    right_ticks: np.ndarray      # (k,)
    imu_stamps: np.ndarray       # (j,)
    yaw_rates: np.ndarray        # (j,)

    def wheel_messages(self, lo: float, hi: float) -> list[dict]:
        """Wire ``wheels`` entries with lo < stamp <= hi."""
        i0, i1 = np.searchsorted(self.wheel_stamps, [lo, hi], side="right")
        return [{"stamp": float(t), "left_ticks": int(a), "right_ticks": int(b)}
                for t, a, b in zip(self.wheel_stamps[i0:i1], self.left_ticks[i0:i1], self.right_ticks[i0:i1])]

    def imu_messages(self, lo: float, hi: float) -> list[dict]:
        """Wire ``imu`` entries with lo < stamp <= hi."""
        i0, i1 = np.searchsorted(self.imu_stamps, [lo, hi], side="right")
        return [{"stamp": float(t), "yaw_rate": float(w)}
                for t, w in zip(self.imu_stamps[i0:i1], self.yaw_rates[i0:i1])]


def motion_knots(stamps: np.ndarray, odom_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotate–translate–rotate through the poses (n, 3), each phase a third of its scan interval.

    Returns knot times (3n - 2,) s, cumulative path length S and unwrapped heading change H
    there (m, rad; both 0 at the first pose); S and H are linear in time between knots.
    """
    n = len(stamps)
    times, path, heading = np.zeros(3 * n - 2), np.zeros(3 * n - 2), np.zeros(3 * n - 2)
    times[0] = stamps[0]
    for i in range(n - 1):
        local = between(odom_poses[i], odom_poses[i + 1])
        trans = math.hypot(local[0], local[1])
        rot1 = math.atan2(local[1], local[0]) if trans > 1e-9 else 0.0
        if abs(rot1) > 0.5 * math.pi:   # reversing: turn less, drive backwards
            rot1, trans = float(wrap_angle(rot1 + math.pi)), -trans
        rot2 = float(wrap_angle(local[2] - rot1))
        k, dt = 3 * i, stamps[i + 1] - stamps[i]
        for j, (ds, dh) in enumerate(((0.0, rot1), (trans, 0.0), (0.0, rot2)), start=1):
            times[k + j] = stamps[i] + dt * j / 3.0
            path[k + j] = path[k + j - 1] + ds
            heading[k + j] = heading[k + j - 1] + dh
    times[-1] = stamps[-1]
    return times, path, heading


def synthesize_wheel_streams(stamps, odom_poses, wheel_diameter_m: float, ticks_per_revolution: float,
                             track_width_m: float, wheel_rate_hz: float = 40.0,
                             imu_rate_hz: float = 100.0) -> WheelStreams:
    """Encoder ticks and IMU yaw rates a differential drive would report along ``odom_poses``.

    stamps     (n,) s, strictly increasing
    odom_poses (n, 3) odom2base at those stamps (x m, y m, θ rad)
    Both streams start at stamps[0] and run one period past stamps[-1] (standing still there).
    """
    stamps = np.asarray(stamps, float)
    odom_poses = np.asarray(odom_poses, float).reshape(-1, 3)
    if len(stamps) != len(odom_poses) or len(stamps) < 1:
        raise ValueError(f"need one pose per stamp, got {len(stamps)} stamps and {len(odom_poses)} poses")
    if np.any(np.diff(stamps) <= 0):
        raise ValueError("stamps must strictly increase")
    knots, path, heading = motion_knots(stamps, odom_poses)
    t0, t_end = stamps[0], stamps[-1]

    # Wheels: sample S and H, split into the two wheels, round the cumulative counts
    wheel_period = 1.0 / wheel_rate_hz
    wheel_stamps = t0 + wheel_period * np.arange(int(math.floor((t_end - t0) / wheel_period)) + 2)
    s, h = np.interp(wheel_stamps, knots, path), np.interp(wheel_stamps, knots, heading)
    metres_per_tick = math.pi * wheel_diameter_m / ticks_per_revolution
    left = np.round((s - 0.5 * track_width_m * h) / metres_per_tick)
    right = np.round((s + 0.5 * track_width_m * h) / metres_per_tick)

    # IMU: the arcs' yaw rates with a deadbeat correction of the integrated heading
    imu_period = 1.0 / imu_rate_hz
    imu_stamps = t0 + imu_period * np.arange(int(math.ceil((wheel_stamps[-1] - t0) / imu_period)) + 1)
    rate_per_phase = np.append(np.diff(heading) / np.diff(knots), 0.0)
    nominal = rate_per_phase[np.searchsorted(knots, imu_stamps, side="right") - 1]
    nominal[imu_stamps >= t_end] = 0.0
    target = np.interp(imu_stamps, knots, heading)
    rates = np.empty_like(imu_stamps)
    rates[0], integrated = nominal[0], 0.0
    for j in range(1, len(imu_stamps)):
        dt = imu_stamps[j] - imu_stamps[j - 1]
        exact = 2.0 * (target[j] - integrated) / dt - rates[j - 1]   # meets H at sample j
        rates[j] = nominal[j] + 0.5 * (exact - nominal[j])
        integrated += 0.5 * (rates[j - 1] + rates[j]) * dt
    return WheelStreams(wheel_stamps, left, right, imu_stamps, rates)

