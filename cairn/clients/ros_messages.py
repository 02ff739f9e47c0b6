"""ROS messages as Cairn's wire entries: sensor_msgs/LaserScan, nav_msgs/Odometry, sensor_msgs/Imu, TF.

Works on any object with the messages' field names — ``rosbags``' dataclasses and
``rclpy``'s messages alike — so a bag replay and a live node read a scan the same way.
No ROS install and no ``rosbags`` import are needed here.

What a LaserScan becomes (REP 117 for the ranges):

* ``+Inf`` (nothing within range), ``-Inf`` (too close), ``NaN`` (an erroneous reading) and
  negative values are sent as ``range_max``, which Cairn reads as "no return"; finite ranges
  outside [range_min, range_max) are sent as they are and Cairn drops them the same way.
* ``angle_min`` and ``angle_increment`` are kept, negative increments too. A laser mounted
  upside down (its z axis pointing down in the base frame, a roll of π in TF) is the same
  scan seen from above with every angle negated: both are negated and its mounting keeps
  only the yaw (:class:`LaserMounting`).
* ``time_increment`` (s between beams): the scan is stamped at the middle of its sweep,
  ``header.stamp + time_increment · (n − 1) / 2`` (``header.stamp`` is the first beam's
  time, as the message defines it), so the odometry Cairn interpolates there is the
  sweep's mean pose. Beams are not de-skewed one by one: at 0.5 m/s and 40 Hz the
  laser moves 12 mm during a sweep, under the map's 5 cm cells.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cairn.frontends.errors import CairnError

# A laser whose z axis is tilted more than this from the base's vertical does not scan a plane
# parallel to the floor: refused rather than mapped wrongly
MAX_TILT_RAD = math.radians(10.0)


class RosMessageError(CairnError, ValueError):
    """A ROS message or transform cannot be used as given; the message names the topic and field."""


def stamp_s(stamp) -> float:
    """A builtin_interfaces/Time (``sec``, ``nanosec``) as float seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def yaw_of(q) -> float:
    """Rotation about z of a geometry_msgs/Quaternion (x, y, z, w), rad."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def rotation_matrix(q) -> np.ndarray:
    """(3, 3) rotation of a quaternion (x, y, z, w); normalised first, refused if it has no length."""
    v = np.array([q.w, q.x, q.y, q.z], float)
    norm = float(np.linalg.norm(v))
    if not (math.isfinite(norm) and norm > 1e-9):
        raise RosMessageError(f"quaternion {v.tolist()} (w, x, y, z) has no length")
    w, x, y, z = v / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def transform_matrix(transform) -> np.ndarray:
    """(4, 4) homogeneous matrix of a geometry_msgs/Transform (translation, rotation)."""
    t = transform.translation
    m = np.eye(4)
    m[:3, :3] = rotation_matrix(transform.rotation)
    m[:3, 3] = (t.x, t.y, t.z)
    return m


@dataclass(frozen=True)
class LaserMounting:
    """Where the laser sits on the base, as Cairn's planar config takes it.

    base2laser  (x m, y m, θ rad) of the laser in the base frame (its height dropped)
    upside_down the laser's z axis points down: scans are mirrored (angles negated)
    """

    base2laser: tuple[float, float, float] = (0.0, 0.0, 0.0)
    upside_down: bool = False

    @staticmethod
    def from_matrix(base2laser: np.ndarray, what: str = "base -> laser") -> LaserMounting:
        """The planar mounting of a (4, 4) base2laser transform; refused when the laser is tilted."""
        r = np.asarray(base2laser, float)[:3, :3]
        z_axis = r[:, 2]                                   # the laser's z in the base frame
        tilt = math.acos(min(abs(float(z_axis[2])), 1.0))
        if tilt > MAX_TILT_RAD:
            raise RosMessageError(
                f"{what}: the laser is tilted {math.degrees(tilt):.1f}° from the vertical (at most "
                f"{math.degrees(MAX_TILT_RAD):.0f}°): its scans are not in the floor's plane")
        x, y = float(base2laser[0, 3]), float(base2laser[1, 3])
        theta = math.atan2(float(r[1, 0]), float(r[0, 0]))   # the laser's x axis, projected on the floor
        return LaserMounting((x, y, theta), upside_down=bool(z_axis[2] < 0))

    def config(self) -> dict[str, float]:
        """The session config's ``base2laser`` section."""
        x, y, theta = self.base2laser
        return {"x": x, "y": y, "theta": theta}


def scan_to_wire(msg, mounting: LaserMounting = LaserMounting(), topic: str = "scan",
                 stamp: float | None = None) -> dict[str, Any]:
    """A sensor_msgs/LaserScan as a wire ``scans`` entry (see the module docstring for the rules).

    ``stamp``: the first beam's time, s; default the message's ``header.stamp``.
    """
    ranges = np.asarray(msg.ranges, dtype=float).reshape(-1)
    n = ranges.size
    angle_min, increment = float(msg.angle_min), float(msg.angle_increment)
    range_min, range_max = float(msg.range_min), float(msg.range_max)
    for name, value in (("angle_min", angle_min), ("angle_increment", increment),
                        ("range_min", range_min), ("range_max", range_max)):
        if not math.isfinite(value):
            raise RosMessageError(f"{topic}: LaserScan.{name} is {value}, not a finite number")
    if n < 2:
        raise RosMessageError(f"{topic}: LaserScan.ranges has {n} beams, Cairn needs at least 2")
    if increment == 0.0:
        raise RosMessageError(f"{topic}: LaserScan.angle_increment is 0")
    if not (range_max > 0 and range_min >= 0 and range_min < range_max):
        raise RosMessageError(f"{topic}: LaserScan range_min {range_min} m and range_max {range_max} m "
                              "do not bound any range")
    # REP 117: +Inf no return, -Inf too close, NaN erroneous: none of them is a wall
    ranges = np.where(np.isfinite(ranges) & (ranges >= 0.0), ranges, range_max)
    if mounting.upside_down:
        angle_min, increment = -angle_min, -increment
    t0 = stamp_s(msg.header.stamp) if stamp is None else float(stamp)
    time_increment = float(getattr(msg, "time_increment", 0.0) or 0.0)
    if not math.isfinite(time_increment):
        raise RosMessageError(f"{topic}: LaserScan.time_increment is {time_increment}")
    return {"stamp": t0 + 0.5 * time_increment * (n - 1), "angle_min": angle_min, "angle_increment": increment,
            "range_min": range_min, "range_max": range_max, "ranges": ranges.tolist()}


def odometry_to_wire(msg, with_covariance: bool = False, topic: str = "odom",
                     stamp: float | None = None) -> dict[str, Any]:
    """A nav_msgs/Odometry as a wire ``odometry`` entry: the odom2base pose (x, y, yaw).

    Its 6x6 pose covariance is sent only with ``with_covariance``: many drivers publish a
    constant or all-zero placeholder there, which would claim drift-free odometry; without
    it the session's ``odometry_noise`` model applies.
    """
    p = msg.pose.pose
    x, y, theta = float(p.position.x), float(p.position.y), yaw_of(p.orientation)
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise RosMessageError(f"{topic}: Odometry.pose.pose is not finite: x={x}, y={y}, yaw={theta}")
    entry: dict[str, Any] = {"stamp": stamp_s(msg.header.stamp) if stamp is None else float(stamp),
                             "x": x, "y": y, "theta": theta}
    if with_covariance:
        cov = np.asarray(msg.pose.covariance, dtype=float).reshape(-1)
        if cov.size != 36 or not np.all(np.isfinite(cov)):
            raise RosMessageError(f"{topic}: Odometry.pose.covariance must be 36 finite numbers, got {cov.size}")
        entry["covariance"] = cov.tolist()
    return entry


def transform_to_odometry(stamp: float, transform) -> dict[str, Any]:
    """An odom -> base geometry_msgs/Transform as a wire ``odometry`` entry."""
    t = transform.translation
    return {"stamp": float(stamp), "x": float(t.x), "y": float(t.y), "theta": yaw_of(transform.rotation)}


def imu_to_wire(msg, base2imu_rotation: np.ndarray | None = None, topic: str = "imu",
                stamp: float | None = None) -> dict[str, Any]:
    """A sensor_msgs/Imu as a wire ``imu`` entry: the yaw rate about the base's z axis, rad/s.

    ``base2imu_rotation`` (3, 3): the IMU's orientation in the base frame (from TF); the
    angular velocity, given in the IMU's frame, is rotated into the base frame first.
    """
    w = np.array([msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z], float)
    if not np.all(np.isfinite(w)):
        raise RosMessageError(f"{topic}: Imu.angular_velocity is not finite: {w.tolist()}")
    if base2imu_rotation is not None:
        w = np.asarray(base2imu_rotation, float) @ w
    return {"stamp": stamp_s(msg.header.stamp) if stamp is None else float(stamp), "yaw_rate": float(w[2])}
