"""ROS bags replayed through the real server on loopback: the same map and trajectory as the CARMEN path.

One simulated drive (cairn.bench.sim) is written as a CARMEN log and as real bags
(tests/ros_bags.py: a ROS 1 bag, ROS 2 bags in sqlite3 and mcap storage, a plain MCAP
file; odometry as an Odometry topic or as /tf, the laser level or upside down, its
mounting in /tf_static). Each bag is replayed by ``cairn replay`` and must give what
the CARMEN log gives with the same mounting in its config.
"""
from __future__ import annotations

import io

import numpy as np
import pytest
from conftest import LiveServer
from PIL import Image
from scipy.ndimage import binary_dilation
from ros_bags import write_bag

from cairn.clients.carmen import CarmenLog, CarmenScan
from cairn.clients.cli import main as cairn
from cairn.clients.client import CairnClient
from cairn.clients.replay import replay_log
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import between
from cairn.graph.exports import read_tum_trajectory

SCANS = 100
BASE2LASER = (0.2, 0.05, 0.1)
RUN = simulate_run(l_shaped_floor(), SCANS, np.random.default_rng(0), "medium", scan_period_s=0.4,
                   n_beams=180, base2laser=BASE2LASER, start_stamp_s=1000.0)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("rosbag") / "cairn-data")
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def carmen_result(server, tmp_path_factory):
    """Trajectory (n, 3) and map PNG of the drive replayed as a CARMEN log."""
    scan = RUN.scans[0]
    carmen = CarmenLog(scans=[CarmenScan(stamp=float(t), ranges=s.ranges, odom=odom, reference=true)
                              for t, s, odom, true in zip(RUN.stamps, RUN.scans, RUN.odom_poses, RUN.true_poses)],
                       max_range_m=scan.range_max, range_min_m=scan.range_min)
    config = {"base2laser": dict(zip("xy", BASE2LASER[:2]), theta=BASE2LASER[2])}
    with CairnClient(server.url) as client:
        result = replay_log(client, carmen, "carmen", config=config, batch_size=20, progress=False)
        stamps, poses = read_tum_trajectory(io.StringIO(client.trajectory(result.session_id, format="tum")))
        return stamps, poses, client.map_png(result.session_id)


def gray(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.uint8)


@pytest.mark.parametrize("storage, options", [
    ("ros1", {"odometry": "tf", "upside_down": True}),
    ("sqlite3", {}),
    ("mcap", {"upside_down": True}),
    ("plain-mcap", {"odometry": "tf"}),
], ids=["ros1-tf-upside-down", "ros2-sqlite3", "ros2-mcap-upside-down", "plain-mcap-tf"])
def test_a_bag_gives_the_carmen_map(server, carmen_result, tmp_path, storage, options, capsys):
    suffix = {"ros1": ".bag", "plain-mcap": ".mcap"}.get(storage, "")
    bag = write_bag(tmp_path / f"drive{suffix}", RUN, storage, **options)
    tum, png = tmp_path / "bag.tum", tmp_path / "bag.png"
    assert cairn(["replay", str(bag), "--url", server.url, "--tum", str(tum), "--map", str(png),
                  "--quiet"]) == 0, server.log()[-3000:]
    out, err = capsys.readouterr()
    assert f"replayed {SCANS} scans" in out
    assert "/imu: 396 IMU messages not sent" in err       # poses: the IMU is named, not silently dropped

    ref_stamps, ref_poses, ref_png = carmen_result
    stamps, poses = read_tum_trajectory(tum)
    np.testing.assert_allclose(stamps, ref_stamps, atol=1e-6)
    moved = np.hypot(*(poses[:, :2] - ref_poses[:, :2]).T)
    assert moved.max() < 0.01, f"trajectory differs from the CARMEN path's by up to {moved.max():.4f} m"
    assert np.abs(np.remainder(poses[:, 2] - ref_poses[:, 2] + np.pi, 2 * np.pi) - np.pi).max() < 0.005

    ours, theirs = gray(png.read_bytes()), gray(ref_png)
    assert ours.shape == theirs.shape
    # Poses a few millimetres apart put a wall in the next 5 cm cell now and then: one cell of slack
    walls_ours, walls_theirs = ours < 80, theirs < 80
    assert walls_theirs.sum() > 500
    for a, b, what in ((walls_theirs, walls_ours, "CARMEN map's walls in the bag's"),
                       (walls_ours, walls_theirs, "bag map's walls in the CARMEN map's")):
        share = (a & binary_dilation(b)).sum() / a.sum()
        assert share > 0.98, f"{share:.1%} of the {what}"


def test_wheels_from_a_bag_send_its_imu(server, tmp_path, capsys):
    bag = write_bag(tmp_path / "drive.bag", RUN, "ros1")
    tum = tmp_path / "wheels.tum"
    assert cairn(["replay", str(bag), "--url", server.url, "--session", "wheels", "--scan-topic", "/scan",
                  "--odom-topic", "/odom", "--imu-topic", "/imu", "--odometry-source", "wheels",
                  "--tum", str(tum), "--quiet"]) == 0, server.log()[-3000:]
    with CairnClient(server.url) as client:
        (session,) = [s for s in client.list_sessions() if s["name"] == "wheels"]
    status = session["status"]
    assert status["odometry_source"] == "wheels" and status["imu_processed"] == status["imu_accepted"] == 396
    assert session["config"]["base2laser"] == pytest.approx(dict(zip(("x", "y", "theta"), BASE2LASER)), abs=1e-6)
    assert "/scan: 1 scans after the last IMU message left out" in capsys.readouterr().err
    _, poses = read_tum_trajectory(tum)
    # Integrated ticks start at the origin: compare each trajectory relative to its first pose
    true, odom = (between(p[0], p[:len(poses)]) for p in (RUN.true_poses, RUN.odom_poses))
    error = np.hypot(*(between(poses[0], poses)[:, :2] - true[:, :2]).T)
    drift = np.hypot(*(odom[:, :2] - true[:, :2]).T)
    assert error.max() < 0.3 and error.max() < drift.max(), (error.max(), drift.max())


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_follows_the_processing(server, tmp_path):
    from cairn.clients.ros_replay import replay_drive
    from cairn.clients.rosbag import read_ros_bag

    drive = read_ros_bag(write_bag(tmp_path / "drive.mcap", RUN, "plain-mcap"))
    tty = Terminal()
    with CairnClient(server.url) as client:
        result = replay_drive(client, drive, "progress", batch_size=10, progress_stream=tty)
    frames = tty.getvalue().split("\r")
    assert any("scans processed" in f and "keyframes" in f and "loops closed" in f and "posted" in f for f in frames)
    keyframes = result.status["keyframes"]
    assert frames[-1].startswith("\033[K" + f"processed {SCANS} scans in ") and f"{keyframes} keyframes" in frames[-1]
