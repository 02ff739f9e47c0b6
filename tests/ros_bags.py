"""Real ROS bags written with ``rosbags``' writers from a simulated drive (cairn.bench.sim), for the tests.

``write_bag(path, run, storage)`` records what a ROS robot would: ``/scan``
(sensor_msgs/LaserScan, no return as +Inf per REP 117), ``/odom`` (nav_msgs/Odometry)
or the same poses as ``odom -> base_link`` on ``/tf``, ``/imu`` (sensor_msgs/Imu, the
heading's rate), and ``base_link -> laser`` on ``/tf_static`` (at ``laser_height_m``,
rolled by π when ``upside_down``: then the ranges are recorded in the mirrored order
such a laser reports). Storage: ``ros1`` (.bag), ``sqlite3`` and ``mcap`` (ROS 2 bag
directories), ``plain-mcap`` (the .mcap file alone, as Foxglove and ``ros2 bag`` write it).
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from cairn.bench.sim import SimRun

STORAGES = ("ros1", "sqlite3", "mcap", "plain-mcap")
IMU_PER_SCAN = 4


def _time(ts, t: float):
    sec = int(math.floor(t))
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _header(ts, t: float, frame: str):
    header = ts.types["std_msgs/msg/Header"]
    if "seq" in header.__dataclass_fields__:          # ROS 1
        return header(seq=0, stamp=_time(ts, t), frame_id=frame)
    return header(stamp=_time(ts, t), frame_id=frame)


def _quaternion(ts, yaw: float, roll: float = 0.0):
    # q = Rz(yaw) * Rx(roll)
    cy, sy, cr, sr = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(roll / 2), math.sin(roll / 2)
    return ts.types["geometry_msgs/msg/Quaternion"](x=cy * sr, y=sy * sr, z=sy * cr, w=cy * cr)


def _transform(ts, t: float, parent: str, child: str, x: float, y: float, z: float, yaw: float, roll: float = 0.0):
    g = ts.types
    return g["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, t, parent), child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](translation=g["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                                                   rotation=_quaternion(ts, yaw, roll)))


def messages(ts, run: SimRun, odometry: str = "topic", upside_down: bool = False, laser_height_m: float = 0.3,
             imu: bool = True):
    """(topic, msgtype, stamp s, message) of the drive, in stamp order."""
    g = ts.types
    bx, by, btheta = (float(v) for v in run.base2laser)
    out = [("/tf_static", "tf2_msgs/msg/TFMessage", float(run.stamps[0]), g["tf2_msgs/msg/TFMessage"](transforms=[
        _transform(ts, float(run.stamps[0]), "base_link", "laser", bx, by, laser_height_m, btheta,
                   math.pi if upside_down else 0.0),
        _transform(ts, float(run.stamps[0]), "base_link", "imu_link", 0.0, 0.0, 0.1, 0.0)]))]
    zeros36, zeros9 = np.zeros(36), np.zeros(9)
    for i, (t, scan, odom) in enumerate(zip(run.stamps, run.scans, run.odom_poses)):
        t = float(t)
        ranges = np.where(scan.ranges < scan.range_max, scan.ranges, np.inf).astype(np.float32)
        angle_min, increment = float(scan.angle_min), float(scan.angle_increment)
        if upside_down:      # the same beams, reported by a laser whose y axis points the other way
            angle_min, ranges = -(angle_min + increment * (ranges.size - 1)), ranges[::-1].copy()
        out.append(("/scan", "sensor_msgs/msg/LaserScan", t, g["sensor_msgs/msg/LaserScan"](
            header=_header(ts, t, "laser"), angle_min=angle_min,
            angle_max=angle_min + increment * (ranges.size - 1), angle_increment=increment, time_increment=0.0,
            scan_time=0.2, range_min=float(scan.range_min), range_max=float(scan.range_max), ranges=ranges,
            intensities=np.zeros(0, np.float32))))
        x, y, theta = (float(v) for v in odom)
        if odometry == "topic":
            out.append(("/odom", "nav_msgs/msg/Odometry", t, g["nav_msgs/msg/Odometry"](
                header=_header(ts, t, "odom"), child_frame_id="base_link",
                pose=g["geometry_msgs/msg/PoseWithCovariance"](
                    pose=g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                                     orientation=_quaternion(ts, theta)),
                    covariance=zeros36),
                twist=g["geometry_msgs/msg/TwistWithCovariance"](
                    twist=g["geometry_msgs/msg/Twist"](linear=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                                       angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                    covariance=zeros36))))
        else:
            out.append(("/tf", "tf2_msgs/msg/TFMessage", t, g["tf2_msgs/msg/TFMessage"](
                transforms=[_transform(ts, t, "odom", "base_link", x, y, 0.0, theta)])))
        if imu and i + 1 < len(run.stamps):   # IMU_PER_SCAN samples of the odometry's turn rate
            dt = float(run.stamps[i + 1]) - t
            rate = math.remainder(float(run.odom_poses[i + 1, 2]) - theta, 2 * math.pi) / dt
            vec = g["geometry_msgs/msg/Vector3"]
            for k in range(IMU_PER_SCAN):
                ti = t + dt * (k + 0.5) / IMU_PER_SCAN
                out.append(("/imu", "sensor_msgs/msg/Imu", ti, g["sensor_msgs/msg/Imu"](
                    header=_header(ts, ti, "imu_link"), orientation=_quaternion(ts, 0.0),
                    orientation_covariance=zeros9, angular_velocity=vec(x=0.0, y=0.0, z=rate),
                    angular_velocity_covariance=zeros9, linear_acceleration=vec(x=0.0, y=0.0, z=9.81),
                    linear_acceleration_covariance=zeros9)))
    return sorted(out, key=lambda m: m[2])


def typestore(storage: str):
    """The message types of a ROS 1 (``ros1``) or ROS 2 bag."""
    if storage != "ros1":
        return get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC)
    # Noetic's store lacks tf2_msgs; its definition is one line
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def write_bag(path: Path, run: SimRun, storage: str, rename: dict[str, str] | None = None,
              drop: tuple[str, ...] = (), **options) -> Path:
    """Write the drive as a bag of ``storage`` (one of STORAGES) at ``path``; returns what to open.

    ``rename`` {topic: new name} and ``drop`` (topics) change what is recorded; ``options`` go to
    :func:`messages`.
    """
    ts = typestore(storage)
    rename = rename or {}
    records = [(rename.get(topic, topic), msgtype, t, msg) for topic, msgtype, t, msg in messages(ts, run, **options)
               if topic not in drop]
    return write_messages(path, storage, records, ts)


def write_messages(path: Path, storage: str, records, ts=None) -> Path:
    """Write (topic, msgtype, stamp s, message) records as a bag of ``storage``; returns what to open."""
    path = Path(path)
    ts = ts or typestore(storage)
    if storage == "ros1":
        with Writer1(path) as writer:
            _write(writer, ts, records, ts.serialize_ros1)
        return path
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    bag_dir = path if storage != "plain-mcap" else path.with_suffix(".bagdir")
    with Writer2(bag_dir, version=9, storage_plugin=plugin) as writer:
        _write(writer, ts, records, ts.serialize_cdr)
    if storage != "plain-mcap":
        return bag_dir
    (mcap,) = bag_dir.glob("*.mcap")
    shutil.move(mcap, path)
    shutil.rmtree(bag_dir)
    return path


def _write(writer, ts, records, serialize) -> None:
    connections = {}
    for topic, msgtype, t, msg in records:
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        writer.write(connections[topic], int(round(t * 1e9)), serialize(msg, msgtype))
