"""ROS 1 bags, ROS 2 bags (sqlite3 or mcap storage) and plain MCAP files, read with ``rosbags``.

``read_ros_bag`` finds the topics by type (``sensor_msgs/LaserScan``, ``nav_msgs/Odometry``,
``sensor_msgs/Imu``; ``tf2_msgs/TFMessage`` on ``/tf`` and ``/tf_static``), or takes the ones
named, and turns the messages into Cairn's wire entries (:mod:`cairn.clients.ros_messages`):

* odometry: the Odometry topic's odom -> base poses; without one, the odom -> base
  transforms in ``/tf`` (REP 105: ``odom`` is the parent, the base its child);
* the laser's mounting: the base -> laser chain of ``/tf_static`` (``/tf`` too, for old ROS 1
  setups that publish static transforms there), laser frame from the scans' ``frame_id``;
* every message is stamped by its ``header.stamp`` (the bag's record time when that is 0).

Nothing here talks to a server; :func:`cairn.clients.replay.replay_streams` sends a :class:`RosDrive`.
"""
from __future__ import annotations

import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cairn.clients.ros_messages import (
    LaserMounting,
    imu_to_wire,
    odometry_to_wire,
    scan_to_wire,
    stamp_s,
    transform_matrix,
    transform_to_odometry,
)
from cairn.frontends.errors import CairnError

log = logging.getLogger(__name__)

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
IMU_TYPE = "sensor_msgs/msg/Imu"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"
DEFAULT_ODOM_FRAME = "odom"
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


class RosbagError(CairnError):
    """A bag cannot be read, or lacks what a replay needs; the message names the topics it has."""


@dataclass(frozen=True)
class RosDrive:
    """What a bag holds for Cairn, as wire entries in stamp order.

    scans, odometry, imu : lists of wire ``scans`` / ``odometry`` / ``imu`` entries
    mounting             : the laser on the base (``base2laser``, upside down or not)
    odometry_source      : the Odometry topic, or ``"tf odom -> base_link"``
    notes                : what was assumed or dropped, one line each, for the user
    """

    path: str
    scans: list[dict[str, Any]] = field(repr=False)
    odometry: list[dict[str, Any]] = field(repr=False)
    imu: list[dict[str, Any]] = field(repr=False)
    mounting: LaserMounting
    scan_topic: str
    odometry_source: str
    imu_topic: str | None
    base_frame: str
    laser_frame: str
    notes: tuple[str, ...] = ()

    def session_config(self, config: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """``config`` with the laser's mounting from TF as ``base2laser``, unless the config sets one."""
        config = dict(config or {})
        config.setdefault("base2laser", self.mounting.config())
        return config

    def summary(self) -> str:
        imu = f", {len(self.imu)} imu from {self.imu_topic}" if self.imu_topic else ""
        x, y, theta = self.mounting.base2laser
        flip = ", upside down" if self.mounting.upside_down else ""
        return (f"{len(self.scans)} scans from {self.scan_topic} ({self.laser_frame}), {len(self.odometry)} odometry "
                f"from {self.odometry_source}{imu}; base2laser ({x:.3f} m, {y:.3f} m, {theta:.3f} rad){flip} "
                f"from {self.base_frame}")


def is_ros_bag(path: str | Path) -> bool:
    """A ROS 1 ``.bag``, a ROS 2 bag directory (with ``metadata.yaml``), an ``.mcap`` or ``.db3`` file."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix in BAG_SUFFIXES


class StaticTransforms:
    """The fixed part of a TF tree: child -> (parent, (4, 4) parent2child), first transform seen wins."""

    def __init__(self):
        self._parent: dict[str, tuple[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, parent2child: np.ndarray) -> None:
        self._parent.setdefault(child, (parent, parent2child))

    def __contains__(self, frame: str) -> bool:
        return frame in self._parent or any(p == frame for p, _ in self._parent.values())

    def _to_root(self, frame: str) -> list[tuple[str, np.ndarray]]:
        """[(ancestor, ancestor2frame)] from ``frame`` itself up to its root."""
        chain, m, seen = [(frame, np.eye(4))], np.eye(4), {frame}
        while frame in self._parent:
            parent, parent2child = self._parent[frame]
            if parent in seen:
                break                                       # a cycle: stop at the first repeat
            m = parent2child @ m
            frame = parent
            seen.add(frame)
            chain.append((frame, m))
        return chain

    def lookup(self, source: str, target: str) -> np.ndarray | None:
        """(4, 4) source2target (the pose of ``target`` in ``source``), or None when not connected."""
        if source == target:
            return np.eye(4)
        up_source = dict(self._to_root(source))             # ancestor -> ancestor2source
        for ancestor, ancestor2target in self._to_root(target):
            if ancestor in up_source:
                return np.linalg.inv(up_source[ancestor]) @ ancestor2target
        return None


def read_ros_bag(path: str | Path, scan_topic: str | None = None, odom_topic: str | None = None,
                 imu_topic: str | None = None, base_frame: str | None = None,
                 odom_frame: str = DEFAULT_ODOM_FRAME, odom_covariance: bool = False) -> RosDrive:
    """Scans, odometry and IMU of a bag as wire entries, and the laser's mounting from TF.

    Topics are found by type when not named; a bag with several LaserScan (or Odometry, Imu)
    topics needs the one to use named. ``base_frame``: the robot's base (default: the Odometry's
    ``child_frame_id``, or the child of ``odom_frame`` in ``/tf``). ``odom_covariance``: send the
    Odometry's pose covariance (see :func:`cairn.clients.ros_messages.odometry_to_wire`).
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise RosbagError(f"no such bag: {path}")
    default_store = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    try:
        with AnyReader([path], default_typestore=default_store) as reader:
            return _read(reader, path, scan_topic, odom_topic, imu_topic, base_frame, odom_frame, odom_covariance)
    except AnyReaderError as e:
        raise RosbagError(f"{path}: cannot read the bag: {e}") from None


def _topic_list(topics: Mapping[str, Any]) -> str:
    return ", ".join(f"{t} ({info.msgtype}, {info.msgcount})" for t, info in sorted(topics.items())) or "none"


def _choose(topics: Mapping[str, Any], msgtype: str, chosen: str | None, flag: str, required: bool,
            path: Path) -> str | None:
    """The topic of ``msgtype`` to read: the one named, or the only one of that type."""
    if chosen is not None:
        if chosen not in topics:
            raise RosbagError(f"{path}: {flag} {chosen}: no such topic; topics in the bag: {_topic_list(topics)}")
        if topics[chosen].msgtype != msgtype:
            raise RosbagError(f"{path}: {flag} {chosen} is a {topics[chosen].msgtype}, not a {msgtype}")
        return chosen
    found = sorted(t for t, info in topics.items() if info.msgtype == msgtype)
    if len(found) > 1:
        raise RosbagError(f"{path}: several {msgtype} topics ({', '.join(found)}): choose one with {flag}")
    if not found and required:
        raise RosbagError(f"{path}: no {msgtype} topic; topics in the bag: {_topic_list(topics)}")
    return found[0] if found else None


def _read(reader, path: Path, scan_topic, odom_topic, imu_topic, base_frame, odom_frame, odom_covariance) -> RosDrive:
    topics = reader.topics
    scan_topic = _choose(topics, SCAN_TYPE, scan_topic, "--scan-topic", True, path)
    odom_topic = _choose(topics, ODOMETRY_TYPE, odom_topic, "--odom-topic", False, path)
    imu_topic = _choose(topics, IMU_TYPE, imu_topic, "--imu-topic", False, path)
    tf_topics = {t for t, info in topics.items() if info.msgtype == TF_TYPE}
    wanted = {scan_topic, odom_topic, imu_topic} | tf_topics
    connections = [c for c in reader.connections if c.topic in wanted]

    notes: list[str] = []
    scans, odom_msgs, imu_msgs = [], [], []       # (stamp, message)
    static = StaticTransforms()
    dynamic: dict[tuple[str, str], list[tuple[float, Any]]] = defaultdict(list)
    zero_stamps = defaultdict(int)
    for connection, record_ns, raw in reader.messages(connections=connections):
        msg = reader.deserialize(raw, connection.msgtype)
        topic = connection.topic
        if topic in tf_topics:
            for tf in msg.transforms:
                parent, child = tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/")
                if topic == TF_STATIC_TOPIC:
                    static.add(parent, child, transform_matrix(tf.transform))
                else:
                    dynamic[(parent, child)].append((_stamp(tf.header.stamp, record_ns), tf.transform))
            continue
        stamp = _stamp(msg.header.stamp, record_ns)
        if stamp_s(msg.header.stamp) == 0.0:
            zero_stamps[topic] += 1
        (scans if topic == scan_topic else odom_msgs if topic == odom_topic else imu_msgs).append((stamp, msg))
    for topic, count in zero_stamps.items():
        notes.append(f"{topic}: {count} messages with header.stamp 0, stamped with the bag's record time instead")
    if not scans:
        raise RosbagError(f"{path}: {scan_topic} holds no messages")
    laser_frame = scans[0][1].header.frame_id.lstrip("/")

    # Odometry: the topic's poses, or odom -> base from /tf
    if odom_topic is not None:
        if not odom_msgs:
            raise RosbagError(f"{path}: {odom_topic} holds no messages")
        child = odom_msgs[0][1].child_frame_id.lstrip("/") or "base_link"
        base_frame = base_frame or child
        child2base = _static_or_fail(static, dynamic, odom_frame, child, base_frame, path, "the odometry's child frame")
        odometry = [_planar(odometry_to_wire(m, odom_covariance, odom_topic, stamp=t), child2base)
                    for t, m in odom_msgs]
        source = odom_topic
    else:
        odometry, base_frame, source = _odometry_from_tf(dynamic, static, odom_frame, base_frame, topics, path)

    # The laser's mounting: base -> laser, static transforms (those on /tf taken as fixed too)
    fixed = _with_fixed_dynamic(static, dynamic, odom_frame)
    base2laser = fixed.lookup(base_frame, laser_frame)
    if base2laser is None:
        notes.append(f"no transform from {base_frame} to the laser frame {laser_frame!r} in /tf_static or /tf: "
                     "base2laser (0, 0, 0) assumed (give it with --config '{\"base2laser\": {...}}')")
        mounting = LaserMounting()
    else:
        mounting = LaserMounting.from_matrix(base2laser, f"{path}: {base_frame} -> {laser_frame}")
    wire_scans = [scan_to_wire(m, mounting, scan_topic, stamp=t) for t, m in scans]

    imu = []
    if imu_topic is not None and imu_msgs:
        imu_frame = imu_msgs[0][1].header.frame_id.lstrip("/")
        base2imu = fixed.lookup(base_frame, imu_frame)
        if base2imu is None and imu_frame != base_frame:
            notes.append(f"no transform from {base_frame} to the IMU frame {imu_frame!r}: its axes taken as the base's")
        rotation = None if base2imu is None else base2imu[:3, :3]
        imu = _increasing([imu_to_wire(m, rotation, imu_topic, stamp=t) for t, m in imu_msgs], imu_topic, notes)

    odometry = _increasing(odometry, source, notes)
    wire_scans = _increasing(wire_scans, scan_topic, notes)
    wire_scans = _within(wire_scans, odometry, scan_topic, notes)
    log.debug("%s: %d scans, %d odometry, %d imu; notes: %s", path, len(wire_scans), len(odometry), len(imu), notes)
    return RosDrive(path=str(path), scans=wire_scans, odometry=odometry, imu=imu, mounting=mounting,
                    scan_topic=scan_topic, odometry_source=source, imu_topic=imu_topic if imu else None,
                    base_frame=base_frame, laser_frame=laser_frame, notes=tuple(notes))


def _stamp(header_stamp, record_ns: int) -> float:
    """A message's header stamp, s; its record time when the header says 0."""
    t = stamp_s(header_stamp)
    return t if t != 0.0 else record_ns * 1e-9


def _planar(entry: dict[str, Any], child2base: np.ndarray) -> dict[str, Any]:
    """An odom -> child pose entry re-expressed as odom -> base (base rigidly attached to child)."""
    if np.allclose(child2base, np.eye(4)):
        return entry
    c, s = math.cos(entry["theta"]), math.sin(entry["theta"])
    dx, dy = child2base[0, 3], child2base[1, 3]
    dtheta = math.atan2(child2base[1, 0], child2base[0, 0])
    theta = math.atan2(math.sin(entry["theta"] + dtheta), math.cos(entry["theta"] + dtheta))
    return {**entry, "x": entry["x"] + c * dx - s * dy, "y": entry["y"] + s * dx + c * dy, "theta": theta}


def _with_fixed_dynamic(static: StaticTransforms, dynamic, odom_frame: str) -> StaticTransforms:
    """The static tree plus the first of each /tf transform that does not hang from the odom or map frame."""
    merged = StaticTransforms()
    merged._parent = dict(static._parent)
    for (parent, child), series in dynamic.items():
        if parent not in (odom_frame, "map"):
            merged.add(parent, child, transform_matrix(series[0][1]))
    return merged


def _static_or_fail(static, dynamic, odom_frame: str, source: str, target: str, path: Path, what: str) -> np.ndarray:
    if source == target:
        return np.eye(4)
    m = _with_fixed_dynamic(static, dynamic, odom_frame).lookup(source, target)
    if m is None:
        raise RosbagError(f"{path}: no static transform from {what} {source!r} to the base frame {target!r}")
    return m


def _odometry_from_tf(dynamic, static, odom_frame: str, base_frame: str | None, topics, path: Path):
    children = sorted({child for parent, child in dynamic if parent == odom_frame})
    if not children:
        tf_pairs = ", ".join(f"{p} -> {c}" for p, c in sorted(dynamic)) or "none"
        raise RosbagError(f"{path}: no {ODOMETRY_TYPE} topic and no {odom_frame} -> base transform in /tf "
                          f"(transforms in /tf: {tf_pairs}); topics in the bag: {_topic_list(topics)}. "
                          "Name the Odometry topic with --odom-topic or the odometry frame with --odom-frame")
    if base_frame is not None and base_frame in children:
        child = base_frame
    elif len(children) == 1:
        child = children[0]
    else:
        raise RosbagError(f"{path}: several frames hang from {odom_frame} in /tf ({', '.join(children)}): "
                          "choose the base with --base-frame")
    base_frame = base_frame or child
    child2base = _static_or_fail(static, dynamic, odom_frame, child, base_frame, path, f"the child of {odom_frame}")
    odometry = [_planar(transform_to_odometry(t, tf), child2base) for t, tf in dynamic[(odom_frame, child)]]
    odometry.sort(key=lambda e: e["stamp"])
    return odometry, base_frame, f"tf {odom_frame} -> {child}"


def _increasing(entries: list[dict[str, Any]], what: str, notes: list[str]) -> list[dict[str, Any]]:
    """Entries sorted by stamp, a repeated stamp dropped (Cairn takes each stream strictly increasing)."""
    entries = sorted(entries, key=lambda e: e["stamp"])
    kept = [e for i, e in enumerate(entries) if i == 0 or e["stamp"] > entries[i - 1]["stamp"]]
    if len(kept) < len(entries):
        notes.append(f"{what}: {len(entries) - len(kept)} messages repeat the stamp before them and were dropped")
    return kept


def _within(scans: list[dict[str, Any]], odometry: list[dict[str, Any]], what: str,
            notes: list[str]) -> list[dict[str, Any]]:
    """The scans inside the odometry's time span: Cairn places a scan by interpolating odometry at its stamp."""
    if not odometry:
        raise RosbagError(f"{what}: no odometry to place the scans with")
    lo, hi = odometry[0]["stamp"], odometry[-1]["stamp"]
    kept = [s for s in scans if lo <= s["stamp"] <= hi]
    before = sum(s["stamp"] < lo for s in scans)
    after = len(scans) - len(kept) - before
    if before or after:
        notes.append(f"{what}: {before} scans before the first odometry message and {after} after the last "
                     "were left out (no odometry to place them)")
    if not kept:
        raise RosbagError(f"{what}: no scan falls within the odometry's span {lo:.3f}-{hi:.3f} s")
    return kept

