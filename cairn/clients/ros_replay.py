"""A ROS bag's drive (clients.rosbag) replayed through a running service.

Odometry goes as the bag gave it, poses (``odometry_source=poses``, the default). Cairn
takes IMU yaw rates only together with wheel encoder ticks, so with poses the bag's
``sensor_msgs/Imu`` is not sent (a warning says so). ``odometry_source=wheels`` sends encoder
ticks synthesised from the odometry poses (the differential drive inverted with the config's
``wheels`` geometry, as ``cairn replay --odometry-source wheels`` does for CARMEN logs) and
the bag's own IMU yaw rates, so the heading comes from the gyro; without an IMU topic the
yaw rates are synthesised from the poses as well.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np

from cairn.clients.client import CairnClient
from cairn.clients.replay import (
    IMU_RATE_HZ,
    WHEEL_RATE_HZ,
    OdometrySource,
    ReplayResult,
    replay_streams,
    with_wheel_geometry,
)
from cairn.clients.rosbag import RosDrive
from cairn.clients.wheel_synth import synthesize_wheel_streams
from cairn.graph.config import WheelConfig


def replay_drive(client: CairnClient, drive: RosDrive, session_name: str,
                 config: Mapping[str, Any] | None = None,
                 odometry_source: OdometrySource | str = OdometrySource.poses,
                 warn: Callable[[str], None] = lambda msg: None, **options) -> ReplayResult:
    """Stream the drive into a new session (``options``: those of :func:`cairn.clients.replay.replay_streams`).

    The session config gets the laser's mounting from TF as ``base2laser`` unless ``config`` sets it.
    """
    odometry_source = OdometrySource(odometry_source)
    for note in drive.notes:
        warn(note)
    config = drive.session_config(config)
    if odometry_source is OdometrySource.poses:
        if drive.imu:
            warn(f"{drive.imu_topic}: {len(drive.imu)} IMU messages not sent: Cairn takes yaw rates only with "
                 "wheel ticks (--odometry-source wheels sends ticks made from the odometry, and the IMU)")
        return replay_streams(client, drive.scans, session_name, odometry=drive.odometry, config=config, **options)
    if drive.imu:   # a real gyro: its own noise (the config's, or the default), not odometry-grade
        config = {**config, "wheels": {"sigma_yaw_rate_rad_s": WheelConfig().sigma_yaw_rate_rad_s,
                                       **(config.get("wheels") or {})}}
    config = with_wheel_geometry(config)
    wheels = config["wheels"]
    stamps = np.array([m["stamp"] for m in drive.odometry])
    poses = np.array([[m["x"], m["y"], m["theta"]] for m in drive.odometry])
    streams = synthesize_wheel_streams(stamps, poses, wheels["wheel_diameter_m"], wheels["ticks_per_revolution"],
                                       wheels["track_width_m"], wheel_rate_hz=WHEEL_RATE_HZ, imu_rate_hz=IMU_RATE_HZ)
    everything = (-np.inf, np.inf)
    imu = drive.imu or streams.imu_messages(*everything)
    # A wheel message becomes odometry once the gyro covers its stamp: scans past the last IMU message would wait
    scans = [s for s in drive.scans if s["stamp"] <= imu[-1]["stamp"]]
    if len(scans) < len(drive.scans):
        warn(f"{drive.scan_topic}: {len(drive.scans) - len(scans)} scans after the last IMU message left out")
    return replay_streams(client, scans, session_name, wheels=streams.wheel_messages(*everything), imu=imu,
                          config=config, **options)
