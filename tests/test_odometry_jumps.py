"""An odometry jump no robot can make is a new start of its frame: the session goes on mapping."""
from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from cairn.clients.evaluate import aligned_ate_rmse
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import compose
from cairn.graph.config import SessionConfig
from cairn.graph.pipeline import SlamPipeline

N_SCANS = 240
JUMP_AT = 120


@pytest.fixture(scope="module")
def run():
    return simulate_run(l_shaped_floor(), N_SCANS, np.random.default_rng(5), "medium")


@pytest.mark.parametrize("jump_m", [100.0, 1000.0])
def test_a_jump_in_the_odometry_frame_neither_breaks_the_session_nor_its_memory(run, jump_m):
    """The odometry frame jumps by ``jump_m`` (a reset, a glitch): the robot has not moved. Mapping goes
    on across it, the trajectory stays as accurate as without the jump, and no grid grows with it."""
    odom = run.odom_poses.copy()
    odom[JUMP_AT:] = compose(np.array([jump_m, -0.5 * jump_m, 2.0]), odom[JUMP_AT:])
    pipeline = SlamPipeline(SessionConfig())
    keyframes_before = None
    tracemalloc.start()
    try:
        for k in range(N_SCANS):
            if k == JUMP_AT:
                keyframes_before = pipeline.status()["keyframes"]
                tracemalloc.reset_peak()
            pipeline.add_odometry(float(run.stamps[k]), odom[k])
            pipeline.add_scan(run.scans[k])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    status = pipeline.status()
    assert status["odometry_jumps"] == 1
    assert status["keyframes"] > keyframes_before + 40          # still mapping after the jump
    assert peak < 60e6, f"{peak / 1e6:.0f} MB allocated at once after the jump"
    assert aligned_ate_rmse(run.true_poses, pipeline.snapshot().poses) < 0.05


def test_a_fast_but_possible_drive_is_not_a_jump(run):
    pipeline = SlamPipeline(SessionConfig(motion={"max_speed_mps": 1.0}))   # the simulator drives 0.5 m/s
    for k in range(60):
        pipeline.add_odometry(float(run.stamps[k]), run.odom_poses[k])
        pipeline.add_scan(run.scans[k])
    assert pipeline.status()["odometry_jumps"] == 0
