"""Revisits: laps of a mapped floor hang off the old keyframes, so the map stops growing."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.clients.evaluate import aligned_ate_rmse
from cairn.bench.sim import l_shaped_floor, simulate_run, square_room
from cairn.graph.config import SessionConfig
from cairn.graph.pipeline import SlamPipeline


def feed(pipeline, run, k: int) -> None:
    pipeline.add_odometry(float(run.stamps[k]), run.odom_poses[k])
    pipeline.add_scan(run.scans[k])

# Three laps and more of an 8 m square room's 16 m route, a scan every 0.1 m
N_SCANS = 500


@pytest.fixture(scope="module")
def laps():
    run = simulate_run(square_room(), N_SCANS, np.random.default_rng(3), "medium")
    out = {}
    for reuse in (True, False):
        pipeline = SlamPipeline(SessionConfig(keyframes={"reuse": reuse}))
        counts = []
        for k in range(N_SCANS):
            feed(pipeline, run, k)
            counts.append(pipeline.status()["keyframes"])
        pipeline.settle()
        out[reuse] = (pipeline, np.array(counts))
    return run, out


def test_the_map_stops_growing_once_the_route_is_mapped(laps):
    run, out = laps
    pipeline, counts = out[True]
    _, without = out[False]
    revisits = pipeline.status()["revisits"]
    assert revisits["anchored_scans"] > 200 and revisits["anchorings"] >= 1
    # the last laps add few keyframes; without reuse every lap adds as many as the first
    assert counts[-1] - counts[-200] <= 12
    assert without[-1] - without[-200] >= 30
    assert counts[-1] < 0.7 * without[-1]


def test_revisiting_scans_are_as_accurate_as_mapping_ones(laps):
    run, out = laps
    with_reuse = aligned_ate_rmse(run.true_poses, out[True][0].snapshot().poses)
    without = aligned_ate_rmse(run.true_poses, out[False][0].snapshot().poses)
    assert with_reuse < 0.01
    assert with_reuse < 1.25 * without + 0.002


def test_an_uncertain_estimate_does_not_anchor():
    """A first revisit after driving far on drifting odometry is a loop closure's business: no scan
    anchors to an old keyframe before the loop search has tied the estimate to it."""
    run = simulate_run(l_shaped_floor(), 300, np.random.default_rng(4), "high")
    pipeline = SlamPipeline(SessionConfig(loop_closure={"enabled": True}))
    anchored_before_a_loop = 0
    for k in range(300):
        feed(pipeline, run, k)
        status = pipeline.status()
        if not status["loop_closures"]["accepted"]:
            anchored_before_a_loop = status["revisits"]["anchored_scans"]
    assert anchored_before_a_loop == 0
