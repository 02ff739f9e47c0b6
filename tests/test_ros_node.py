"""The ROS 2 forwarding node's callbacks, fed real ROS message objects (rosbags' types), against the real server."""
from __future__ import annotations

import importlib
import io
import sys

import numpy as np
import pytest
from ros_bags import messages, typestore

from cairn.clients.client import CairnClient
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import between
from cairn.graph.exports import read_tum_trajectory


def test_the_node_module_imports_without_ros(monkeypatch):
    monkeypatch.setitem(sys.modules, "rclpy", None)            # as on a machine without ROS
    node = importlib.reload(importlib.import_module("cairn.clients.ros_node"))
    assert node.rclpy is None
    with pytest.raises(SystemExit, match="needs ROS 2"):
        node.main()


def test_forwarded_topics_map_the_drive(live_server):
    from cairn.clients.ros_node import Forwarder

    run = simulate_run(l_shaped_floor(), 60, np.random.default_rng(4), "medium", scan_period_s=0.4, n_beams=180,
                       start_stamp_s=200.0)
    with CairnClient(live_server.url) as client:
        sid = client.create_session("live-ros")["id"]
        node = Forwarder(client, sid, batch_scans=5)
        callbacks = {"/scan": node.on_scan, "/odom": node.on_odometry}
        for topic, _, _, msg in messages(typestore("sqlite3"), run):   # in the order the robot publishes them
            if topic in callbacks:
                callbacks[topic](msg)
        node.send()
        assert node.batches == 13     # 12 of five scans, then the odometry published after the last
        status = client.flush(sid)["status"]
        _, poses = read_tum_trajectory(io.StringIO(client.trajectory(sid, format="tum")))
    assert status["scans_processed"] == 60 and status["odometry_processed"] == 60 and status["errors"] == 0
    error = np.hypot(*(between(poses[0], poses)[:, :2] - between(run.true_poses[0], run.true_poses)[:, :2]).T)
    drift = np.hypot(*(between(run.odom_poses[0], run.odom_poses)[:, :2]
                       - between(run.true_poses[0], run.true_poses)[:, :2]).T)
    assert error.max() < 0.1 < drift.max(), (error.max(), drift.max())
