"""A ROS 2 node that forwards a robot's live LaserScan and Odometry topics to Cairn.

    python -m cairn.clients.ros_node --ros-args -p url:=http://cairn:8000 -p session:=lab \\
        -p config:='{"base2laser": {"x": 0.2, "y": 0.0, "theta": 0.0}}' -r scan:=/front/scan -r odom:=/odom

(with a sourced ROS 2 environment: ``rclpy`` and the message packages). The node is
:class:`Forwarder`'s callbacks plus the subscriptions: messages become wire entries exactly as
a bag replay makes them (:mod:`cairn.clients.ros_messages`), and every ``batch_scans`` scans are
posted with the odometry received since the last batch. The API key comes from
``CAIRN_API_KEY``. Posting happens in the callback; a robot on a slow link would give it a
thread and a queue. This module imports without ROS (the tests feed the callbacks directly).
"""
from __future__ import annotations

import json
import os
import uuid
from typing import Any

from cairn.clients.client import CairnClient
from cairn.clients.ros_messages import odometry_to_wire, scan_to_wire

try:                                    # only on a machine with ROS 2
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from sensor_msgs.msg import LaserScan
except ImportError:
    rclpy = None


class Forwarder:
    """The node without ROS: ``on_scan`` and ``on_odometry`` take messages, batches go to ``client``."""

    def __init__(self, client: CairnClient, session_id: str, batch_scans: int = 5):
        self.client, self.session_id, self.batch_scans = client, session_id, batch_scans
        self.run = uuid.uuid4().hex[:8]          # batch ids unique to this run of the node
        self.batches = 0
        self._scans: list[dict[str, Any]] = []
        self._odometry: list[dict[str, Any]] = []

    def on_odometry(self, msg) -> None:
        self._odometry.append(odometry_to_wire(msg))

    def on_scan(self, msg) -> None:
        self._scans.append(scan_to_wire(msg))
        if len(self._scans) >= self.batch_scans:
            self.send()

    def send(self) -> None:
        """Post what has arrived since the last batch (scans waiting for odometry wait in the service)."""
        if not (self._scans or self._odometry):
            return
        self.client.post_batch(self.session_id, f"{self.run}-{self.batches:06d}", odometry=self._odometry,
                               scans=self._scans)
        self.batches += 1
        self._scans, self._odometry = [], []


def main() -> None:
    if rclpy is None:
        raise SystemExit("cairn.clients.ros_node needs ROS 2 (rclpy, sensor_msgs, nav_msgs): source its setup first")
    rclpy.init()
    node = Node("cairn_forwarder")
    url = node.declare_parameter("url", "http://127.0.0.1:8000").value
    name = node.declare_parameter("session", "ros").value
    config = json.loads(node.declare_parameter("config", "{}").value)
    with CairnClient(url, api_key=os.environ.get("CAIRN_API_KEY")) as client:
        forwarder = Forwarder(client, client.create_session(name, config)["id"])
        node.create_subscription(LaserScan, "scan", forwarder.on_scan, 10)
        node.create_subscription(Odometry, "odom", forwarder.on_odometry, 50)
        node.get_logger().info(f"forwarding scan and odom to {url}, session {forwarder.session_id}")
        try:
            rclpy.spin(node)
        except KeyboardInterrupt:
            pass
        finally:
            forwarder.send()
            node.destroy_node()
            rclpy.try_shutdown()


if __name__ == "__main__":
    main()
