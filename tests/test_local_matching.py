"""Scan-to-submap matching when odometry lies: a heading jump the matcher must see through."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import between, compose
from cairn.graph.config import SessionConfig
from cairn.graph.pipeline import SlamPipeline
from worlds import feed_run, position_errors

N_SCANS = 160
JUMP_AT = 60
JUMP_RAD = np.radians(50.0)


@pytest.fixture(scope="module")
def jumped_run():
    """A drive whose odometry suddenly turns 50 degrees that the robot never turned (a wheel slip)."""
    run = simulate_run(l_shaped_floor(), N_SCANS, np.random.default_rng(0), "low")
    odom = run.odom_poses.copy()
    pivot = odom[JUMP_AT - 1]
    for i in range(JUMP_AT, N_SCANS):
        rel = between(pivot, run.odom_poses[i])
        odom[i] = compose(pivot + np.array([0.0, 0.0, JUMP_RAD]), rel)
    return dataclasses.replace(run, odom_poses=odom)


def heading_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Heading error (rad) of each pose relative to the first, after anchoring both at it."""
    d_est = np.array([between(estimate[0], p)[2] for p in estimate])
    d_true = np.array([between(truth[0], p)[2] for p in truth])
    return np.abs((d_est - d_true + np.pi) % (2 * np.pi) - np.pi)


def test_a_false_turn_in_the_odometry_does_not_turn_the_map(jumped_run):
    pipeline = SlamPipeline(SessionConfig())
    feed_run(pipeline, jumped_run)
    poses = pipeline.snapshot().poses
    assert heading_errors(jumped_run.odom_poses, jumped_run.true_poses)[JUMP_AT:].min() > np.radians(45)
    assert heading_errors(poses, jumped_run.true_poses)[JUMP_AT:].max() < np.radians(2.0)
    assert position_errors(poses, jumped_run.true_poses).max() < 0.15
    matching = pipeline.status()["scan_matching"]
    # ICP alone fails from a guess 50 degrees off; the widened warm start finds the scan
    assert matching["warm_started"] >= 1 and matching["failed"] == 0


def test_without_scan_matching_the_slip_turns_the_map(jumped_run):
    pipeline = SlamPipeline(SessionConfig(fusion="odometry"))
    feed_run(pipeline, jumped_run)
    poses = pipeline.snapshot().poses
    assert heading_errors(poses, jumped_run.true_poses)[JUMP_AT:].min() > np.radians(45)
