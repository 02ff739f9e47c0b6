"""Map refinement at settle time: keyframes matched against the other passes near them."""
from __future__ import annotations

import numpy as np
import pytest
from worlds import feed_run, position_errors

from clients.sim import l_shaped_floor, simulate_run
from graph.config import SessionConfig
from graph.pipeline import SlamPipeline


@pytest.fixture(scope="module")
def two_laps():
    # The L-shaped floor's route out and back: every stretch is driven twice
    return simulate_run(l_shaped_floor(), 500, np.random.default_rng(3), "high")


def rmse(pipeline, run) -> float:
    return float(np.sqrt(np.mean(position_errors(pipeline.snapshot().poses, run.true_poses) ** 2)))


def test_settling_refines_the_map_when_asked(two_laps):
    run = two_laps
    results = {}
    for enabled in (False, True):
        pipeline = SlamPipeline(SessionConfig(refinement={"enabled": enabled}))
        feed_run(pipeline, run)
        before = rmse(pipeline, run)
        pipeline.settle()
        results[enabled] = (before, rmse(pipeline, run), pipeline.status()["refinement"])
    off_before, off_after, off_status = results[False]
    on_before, on_after, on_status = results[True]
    assert off_after == off_before and off_status["constraints"] == 0      # off: settling changes nothing
    assert on_before == pytest.approx(off_before)
    assert on_status["constraints"] > 10 and on_status["keyframes_refined"] > 0
    assert on_after < 0.9 * on_before, results          # here 0.043 -> 0.034 m


def test_refinement_matches_every_nth_keyframe(two_laps):
    # Neighbouring keyframes see the same walls: a third of the matches refine the map about as well
    run = two_laps
    found = {}
    for every in (1, 3):
        pipeline = SlamPipeline(SessionConfig(refinement={"enabled": True, "every_keyframes": every}))
        feed_run(pipeline, run)
        before = rmse(pipeline, run)
        pipeline.settle()
        found[every] = (pipeline.status()["refinement"]["constraints"], rmse(pipeline, run) / before)
    assert found[3][0] < 0.5 * found[1][0], found       # here 15 against 42 constraints
    assert found[1][1] < 0.9 and found[3][1] < 0.9, found


def test_a_second_settle_only_refines_new_keyframes(two_laps):
    run = two_laps
    pipeline = SlamPipeline(SessionConfig(refinement={"enabled": True}))
    feed_run(pipeline, run)
    pipeline.settle()
    first = pipeline.status()["refinement"]
    pipeline.settle()
    assert pipeline.status()["refinement"] == first
