"""A session's input stage: odometry (poses, or raw wheels and IMU) and scans, in stamp order.

Both pipelines (mapping and localisation) take measurements the same way: odometry poses
go into an interpolating buffer (raw wheel ticks and yaw rates are integrated into poses
first, frontends.wheels); a scan waits until the odometry covers its stamp, or until a
scan ``max_odometry_wait_s`` newer has arrived -- then it goes on with the last known pose.
Each scan ready is handed to ``process(scan, odom2base, uncertainty)``; ``after_drain()``, if
given, runs after every drain (the mapping pipeline places camera spots there).
"""
from __future__ import annotations

import heapq
import logging
import math
from collections import deque
from typing import Callable, Iterable

import numpy as np

from cairn.frontends.odometry import OdometryBuffer, PoseUncertainty
from cairn.frontends.pose2d import between, compose, invert
from cairn.frontends.scan import LaserScan
from cairn.frontends.wheels import WheelImuOdometry
from cairn.graph.config import MotionLimits, WheelConfig
from cairn.graph.errors import OutOfOrder

log = logging.getLogger(__name__)

ScanProcessor = Callable[[LaserScan, np.ndarray, "PoseUncertainty | None"], None]


def raw_odometry_in_order(imu: Iterable[dict], wheels: Iterable[dict]) -> list[tuple[str, dict]]:
    """Wire ``imu`` and ``wheels`` messages, each stream in stamp order, merged into one: ("imu" |
    "wheels", message) by stamp, the IMU first on a tie (so a wheel step ending at that stamp is
    already covered by the gyro)."""
    tagged_imu = ((m["stamp"], 0, "imu", m) for m in imu)
    tagged_wheels = ((m["stamp"], 1, "wheels", m) for m in wheels)
    return [(kind, m) for _, _, kind, m in heapq.merge(tagged_imu, tagged_wheels, key=lambda item: item[:2])]


class MeasurementInput:
    """Orders odometry and scans and hands each scan on with the odometry at its stamp."""

    def __init__(self, wheels: WheelConfig, max_odometry_wait_s: float, process: ScanProcessor,
                 after_drain: Callable[[], None] | None = None, limits: MotionLimits | None = None):
        self.odometry = OdometryBuffer()
        self._wheel_config = wheels
        self._wheels: WheelImuOdometry | None = None   # raw wheel/IMU integrator, made on first use
        self._max_wait_s = max_odometry_wait_s
        self._process = process
        self._after_drain = after_drain
        self._pending: deque[LaserScan] = deque()
        self._last_scan_stamp = -np.inf
        self._limits = limits or MotionLimits()
        self._last_pose = np.zeros(3)
        self._rebase: np.ndarray | None = None   # odom frame after its jumps -> the frame before them
        self._jump_pending = False
        self.odometry_jumps = 0
        self.odometry_received = 0
        self.scans_received = 0
        self.scans_without_odometry = 0

    @property
    def scans_pending(self) -> int:
        """Scans waiting for odometry covering their stamps."""
        return len(self._pending)

    def waiting(self) -> str | None:
        """What the scans waiting wait for, in words; None when none waits."""
        if not self._pending:
            return None
        latest = self.odometry.latest_stamp
        reach = "no odometry yet" if latest is None else f"odometry reaches {latest:.3f}"
        return (f"{len(self._pending)} scan(s) wait for odometry covering stamp {self._pending[0].stamp:.3f} "
                f"({reach}); they go on once it does, or with the last odometry once a scan "
                f"{self._max_wait_s:g} s newer arrives")

    def add_odometry(self, stamp: float, pose, covariance=None, transition=None) -> None:
        """odom2base (3,) at ``stamp``; covariance (3, 3) over x, y, theta or None.

        ``transition`` (3, 3): an integrator's cumulative Jacobian, which makes
        the increment covariance between two stamps exact (frontends.wheels).
        """
        latest = self.odometry.latest_stamp
        if latest is not None and stamp <= latest:
            raise OutOfOrder(f"odometry stamp {stamp} is not after {latest}")
        pose = np.asarray(pose, float)
        if self._rebase is not None:
            pose = compose(self._rebase, pose)
        if latest is not None and self._implausible(stamp - latest, between(self._last_pose, pose)):
            # The odometry jumped further than the robot can move: its frame was reset, or the robot
            # was carried. A new start: the motion across the jump is taken as none, with an
            # uncertainty wide enough for scan matching to find what it was (``take_jump``)
            self._rebase = compose(compose(self._last_pose, invert(pose)),
                                   self._rebase if self._rebase is not None else np.zeros(3))
            pose = self._last_pose.copy()
            covariance, transition = None, None
            self._jump_pending = True
            self.odometry_jumps += 1
            log.warning("odometry jumped at stamp %s: taken as a new start of its frame", stamp)
        if self._rebase is not None and covariance is not None:
            c, s = np.cos(self._rebase[2]), np.sin(self._rebase[2])
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            covariance = rot @ np.asarray(covariance, float) @ rot.T
            transition = None
        self.odometry.add(stamp, pose, covariance, transition)
        self._last_pose = pose
        self.odometry_received += 1
        self.drain()

    def _implausible(self, dt: float, step: np.ndarray) -> bool:
        """A step between two odometry messages no robot within ``motion`` limits can make."""
        m = self._limits
        return bool(math.hypot(step[0], step[1]) > m.max_speed_mps * dt + m.jump_slack_m
                    or abs(step[2]) > m.max_turn_rate_rad_s * dt + m.jump_slack_rad)

    def take_jump(self) -> bool:
        """True once after the odometry jumped (the next increment's motion is unknown)."""
        jumped, self._jump_pending = self._jump_pending, False
        return jumped

    def add_wheel_ticks(self, stamp: float, left_ticks: float, right_ticks: float) -> None:
        """Cumulative wheel encoder counts; integrated into odometry (seed 002 §3.1)."""
        for out in self._wheel_odometry().add_wheels(stamp, left_ticks, right_ticks):
            self.add_odometry(out.stamp, out.pose, out.covariance, out.transition)

    def add_imu(self, stamp: float, yaw_rate: float) -> None:
        """IMU yaw rate, rad/s; its integral gives the heading change between wheel messages."""
        for out in self._wheel_odometry().add_imu(stamp, yaw_rate):
            self.add_odometry(out.stamp, out.pose, out.covariance, out.transition)

    def add_scan(self, scan: LaserScan) -> None:
        """A laser scan; processed once odometry covers its stamp."""
        newest = self._pending[-1].stamp if self._pending else self._last_scan_stamp
        if scan.stamp <= newest:
            raise OutOfOrder(f"scan stamp {scan.stamp} is not after {newest}")
        self._pending.append(scan)
        self.scans_received += 1
        self.drain()

    def drain(self) -> None:
        """Hand on every scan that is ready."""
        while self._pending:
            scan = self._pending[0]
            if self.odometry.covers(scan.stamp):
                self._pending.popleft()
                self._hand_on(scan, *self.odometry.interpolate(scan.stamp))
            elif self._pending[-1].stamp - scan.stamp >= self._max_wait_s:
                # odometry is not coming for this stamp: hold the last known pose
                self._pending.popleft()
                self.scans_without_odometry += 1
                if len(self.odometry):
                    self._hand_on(scan, *self.odometry.interpolate(scan.stamp))
                else:
                    self._hand_on(scan, np.zeros(3), None)
            else:
                break
        if self._after_drain is not None:
            self._after_drain()

    def _hand_on(self, scan: LaserScan, odom: np.ndarray, uncertainty: PoseUncertainty | None) -> None:
        self._last_scan_stamp = scan.stamp
        self._process(scan, odom, uncertainty)

    def _wheel_odometry(self) -> WheelImuOdometry:
        if self._wheels is None:
            self._wheels = WheelImuOdometry.from_config(self._wheel_config)
        return self._wheels
