"""ROS messages and bags as Cairn reads them: REP 117 ranges, mounting from TF, topics by type, clear refusals."""
from __future__ import annotations

import math
from types import SimpleNamespace as Msg

import numpy as np
import pytest
from ros_bags import messages, typestore, write_bag, write_messages

from cairn.clients.ros_messages import (
    LaserMounting,
    RosMessageError,
    imu_to_wire,
    odometry_to_wire,
    scan_to_wire,
)
from cairn.clients.rosbag import RosbagError, StaticTransforms, is_ros_bag, read_ros_bag
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import compose
from cairn.frontends.scan import LaserScan

RUN = simulate_run(l_shaped_floor(), 12, np.random.default_rng(3), "low", n_beams=90, start_stamp_s=50.0)


def stamp(t: float):
    return Msg(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))


def laser_scan(ranges, angle_min=-1.0, increment=0.5, range_min=0.1, range_max=10.0, t=5.0, time_increment=0.0):
    return Msg(header=Msg(stamp=stamp(t), frame_id="laser"), angle_min=angle_min, angle_increment=increment,
               range_min=range_min, range_max=range_max, time_increment=time_increment,
               ranges=np.asarray(ranges, np.float32))


def scan_points(entry: dict) -> np.ndarray:
    fields = {k: v for k, v in entry.items() if k != "stamp"}
    return LaserScan(stamp=entry["stamp"], **fields).points()


def rotation(roll=0.0, pitch=0.0, yaw=0.0) -> np.ndarray:
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def matrix(x=0.0, y=0.0, z=0.0, **angles) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation(**angles), (x, y, z)
    return m


# -- messages ------------------------------------------------------------------

def test_rep117_non_returns_become_no_return_and_nothing_else_changes():
    ranges = [1.0, np.inf, -np.inf, np.nan, 0.05, 12.0, 2.5]
    entry = scan_to_wire(laser_scan(ranges))
    assert entry["ranges"][0] == 1.0 and entry["ranges"][6] == 2.5
    assert entry["ranges"][1:4] == [10.0, 10.0, 10.0]              # +Inf, -Inf, NaN: range_max, no return
    assert entry["ranges"][4:6] == [pytest.approx(0.05), 12.0]      # out of limits: sent as they are
    valid = LaserScan(stamp=0.0, **{k: v for k, v in entry.items() if k != "stamp"}).valid
    assert valid.tolist() == [True, False, False, False, False, False, True]
    assert entry["stamp"] == 5.0


def test_time_increment_stamps_the_middle_of_the_sweep():
    entry = scan_to_wire(laser_scan([1.0] * 5, time_increment=0.001, t=7.25))
    assert entry["stamp"] == pytest.approx(7.25 + 0.002)


def test_negative_increment_and_upside_down_laser_give_the_same_points():
    ranges = np.array([1.0, 2.0, 3.0, 2.5])
    level = scan_to_wire(laser_scan(ranges, angle_min=-0.6, increment=0.4))
    mirrored = scan_to_wire(laser_scan(ranges[::-1], angle_min=0.6, increment=-0.4))   # reversed sweep
    np.testing.assert_allclose(scan_points(mirrored)[::-1], scan_points(level), atol=1e-6)
    # Upside down (rolled by π about x): its y axis points right, so angle a is -a seen from above
    mounting = LaserMounting.from_matrix(matrix(x=0.3, z=0.2, roll=math.pi, yaw=0.5))
    assert mounting.upside_down and mounting.base2laser == pytest.approx((0.3, 0.0, 0.5))
    flipped = scan_to_wire(laser_scan(ranges[::-1], angle_min=-0.6, increment=0.4), mounting)
    assert flipped["angle_min"] == pytest.approx(0.6) and flipped["angle_increment"] == pytest.approx(-0.4)
    base_level = compose(np.array([0.3, 0.0, 0.5]), np.column_stack([scan_points(level), np.zeros(4)]))
    base_flipped = compose(np.array(mounting.base2laser), np.column_stack([scan_points(flipped), np.zeros(4)]))
    np.testing.assert_allclose(base_flipped[::-1, :2], base_level[:, :2], atol=1e-6)


def test_a_tilted_laser_and_unusable_fields_are_refused_by_name():
    with pytest.raises(RosMessageError, match="tilted 30.0°"):
        LaserMounting.from_matrix(matrix(pitch=math.radians(30)))
    with pytest.raises(RosMessageError, match=r"/front_scan: LaserScan.angle_min is nan"):
        scan_to_wire(laser_scan([1.0, 2.0], angle_min=float("nan")), topic="/front_scan")
    with pytest.raises(RosMessageError, match="angle_increment is 0"):
        scan_to_wire(laser_scan([1.0, 2.0], increment=0.0))
    with pytest.raises(RosMessageError, match="range_min 5.0 m and range_max 2.0 m"):
        scan_to_wire(laser_scan([1.0, 2.0], range_min=5.0, range_max=2.0))
    with pytest.raises(RosMessageError, match="at least 2"):
        scan_to_wire(laser_scan([1.0]))


def test_odometry_covariance_only_when_asked_and_imu_rotated_into_the_base():
    q = Msg(x=0.0, y=0.0, z=math.sin(0.35), w=math.cos(0.35))
    odom = Msg(header=Msg(stamp=stamp(3.5), frame_id="odom"), child_frame_id="base_link",
               pose=Msg(pose=Msg(position=Msg(x=1.0, y=2.0, z=0.0), orientation=q), covariance=np.eye(6).ravel()))
    entry = odometry_to_wire(odom)
    assert entry == {"stamp": 3.5, "x": 1.0, "y": 2.0, "theta": pytest.approx(0.7)}
    assert len(odometry_to_wire(odom, with_covariance=True)["covariance"]) == 36
    imu = Msg(header=Msg(stamp=stamp(1.0), frame_id="imu"), angular_velocity=Msg(x=0.0, y=0.0, z=0.3))
    assert imu_to_wire(imu)["yaw_rate"] == pytest.approx(0.3)
    assert imu_to_wire(imu, rotation(roll=math.pi))["yaw_rate"] == pytest.approx(-0.3)   # mounted upside down


def test_static_transforms_chain_through_intermediate_frames():
    tree = StaticTransforms()
    tree.add("base_footprint", "base_link", matrix(z=0.1))
    tree.add("base_link", "laser_mount", matrix(x=0.2, yaw=math.pi / 2))
    tree.add("laser_mount", "laser", matrix(x=0.1))
    tree.add("base_link", "imu", matrix(y=-0.05))
    m = tree.lookup("base_footprint", "laser")
    np.testing.assert_allclose(m[:3, 3], [0.2, 0.1, 0.1], atol=1e-12)
    np.testing.assert_allclose(tree.lookup("imu", "laser")[:3, 3], [0.2, 0.15, 0.0], atol=1e-12)
    assert tree.lookup("base_link", "elsewhere") is None


# -- bags ----------------------------------------------------------------------

def test_what_counts_as_a_bag(tmp_path):
    assert is_ros_bag(tmp_path / "a.bag") and is_ros_bag(tmp_path / "a.mcap") and is_ros_bag(tmp_path / "a.db3")
    assert not is_ros_bag(tmp_path / "intel.log.gz") and not is_ros_bag(tmp_path)
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    assert is_ros_bag(tmp_path)


def test_a_bag_without_scans_names_the_topics_it_has(tmp_path):
    bag = write_bag(tmp_path / "odom-only", RUN, "sqlite3", drop=("/scan",))
    with pytest.raises(RosbagError, match=r"no sensor_msgs/msg/LaserScan topic; topics in the bag: "
                                          r"/imu \(sensor_msgs/msg/Imu, 44\), /odom \(nav_msgs/msg/Odometry, 12\), "
                                          r"/tf_static \(tf2_msgs/msg/TFMessage, 1\)"):
        read_ros_bag(bag)


def test_several_scan_topics_need_one_chosen(tmp_path):
    ts = typestore("ros1")
    records = messages(ts, RUN)
    records += [("/scan_rear", msgtype, t, msg) for topic, msgtype, t, msg in records if topic == "/scan"]
    bag = write_messages(tmp_path / "two.bag", "ros1", sorted(records, key=lambda r: r[2]), ts)
    with pytest.raises(RosbagError, match=r"several sensor_msgs/msg/LaserScan topics \(/scan, /scan_rear\): "
                                          "choose one with --scan-topic"):
        read_ros_bag(bag)
    assert read_ros_bag(bag, scan_topic="/scan_rear").scan_topic == "/scan_rear"
    with pytest.raises(RosbagError, match="--odom-topic /imu is a sensor_msgs/msg/Imu, not a nav_msgs/msg/Odometry"):
        read_ros_bag(bag, scan_topic="/scan", odom_topic="/imu")
    with pytest.raises(RosbagError, match="--scan-topic /laser: no such topic; topics in the bag: /imu"):
        read_ros_bag(bag, scan_topic="/laser")


def test_a_bag_without_odometry_or_odom_tf_is_refused(tmp_path):
    bag = write_bag(tmp_path / "scans.mcap", RUN, "plain-mcap", drop=("/odom",))
    with pytest.raises(RosbagError, match=r"no nav_msgs/msg/Odometry topic and no odom -> base transform in /tf "
                                          r"\(transforms in /tf: none\); topics in the bag: /imu"):
        read_ros_bag(bag)


def test_tf_odometry_in_another_frame_and_a_missing_mounting(tmp_path):
    bag = write_bag(tmp_path / "tf.bag", RUN, "ros1", odometry="tf", drop=("/tf_static",))
    drive = read_ros_bag(bag)
    assert drive.odometry_source == "tf odom -> base_link" and len(drive.odometry) == len(RUN.stamps)
    assert drive.mounting == LaserMounting() and "base2laser (0, 0, 0) assumed" in drive.notes[0]
    np.testing.assert_allclose([[o["x"], o["y"], o["theta"]] for o in drive.odometry], RUN.odom_poses, atol=1e-9)
    assert drive.session_config({"base2laser": {"x": 0.4}}) == {"base2laser": {"x": 0.4}}   # the user's wins
    with pytest.raises(RosbagError, match="no odom_combined -> base transform"):
        read_ros_bag(bag, odom_frame="odom_combined")
