"""The start-up warm-up maps a real session: loops, lines and refinement all run in it."""
from __future__ import annotations

import numpy as np

from cairn.graph.config import SessionConfig
from cairn.graph.pipeline import SlamPipeline
from cairn.graph.warmup import warm_up, warm_up_drive


def test_the_warm_up_drive_is_mapped_with_loops_lines_and_refinement():
    pipeline = SlamPipeline(SessionConfig())
    drive = warm_up_drive()
    for stamp, odom, scan in drive:
        pipeline.add_odometry(stamp, odom)
        pipeline.add_scan(scan)
    pipeline.settle()
    status = pipeline.snapshot().status
    pipeline.close()
    assert status["scans_processed"] == len(drive)
    assert status["keyframes"] >= 50
    assert status["loop_closures"]["accepted"] >= 5          # the second half-lap closes on the first
    assert status["lines"]["factors"] >= 50
    assert status["refinement"]["constraints"] >= 5
    # a lap (4 sides of 20 steps and 6 turning scans) later the robot is back at its first pose:
    # the estimate says so, where the odometry (2 % long, its heading drifting) is decimetres off
    poses, lap = pipeline.snapshot().poses, 4 * (20 + 6)
    odometry_gap = np.hypot(*(drive[lap][1][:2] - drive[0][1][:2]))
    assert odometry_gap > 0.2
    assert np.hypot(*(poses[lap, :2] - poses[0, :2])) < 0.01


def test_warm_up_runs_once_per_process():
    first = warm_up()
    assert first["keyframes"] >= 50 and first["loops"] >= 5
    assert warm_up() is first
