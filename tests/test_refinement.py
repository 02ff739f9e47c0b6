"""Map refinement at settle time: keyframes matched against the other passes near them."""
from __future__ import annotations

import numpy as np
import pytest
from worlds import feed_run, position_errors, settled_ring

from cairn.clients.evaluate import aligned_ate_rmse
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.graph.config import SessionConfig
from cairn.graph.loops import CORRIDOR_ALONG_SIGMA_M
from cairn.graph.pipeline import SlamPipeline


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
        # lines off: settling also lands the last keyframes' walls, which moves the map a little too
        pipeline = SlamPipeline(SessionConfig(refinement={"enabled": enabled}, lines={"enabled": False}))
        feed_run(pipeline, run)
        before = rmse(pipeline, run)
        pipeline.settle()
        results[enabled] = (before, rmse(pipeline, run), pipeline.status()["refinement"])
    off_before, off_after, off_status = results[False]
    on_before, on_after, on_status = results[True]
    # off: settling only hands iSAM2 the last keyframes, which moves nothing that shows
    assert off_after == pytest.approx(off_before, abs=1e-9) and off_status["constraints"] == 0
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


def test_corridor_matches_refine_across_the_corridor_and_in_heading_only():
    # Wide searches in the bare corridor refused, so that the corridor is left to the refinement
    # (with them, corridor loops fix most of it first: tests/test_pipeline.py)
    run, on, before = settled_ring(corridor_constraints=True, corridor_searches=False)
    _, off, _ = settled_ring(corridor_constraints=False, corridor_searches=False)
    s_on, s_off = on.status()["refinement"], off.status()["refinement"]
    assert s_off["corridor"] == 0 and s_on["corridor"] >= 10, (s_on, s_off)
    # the matches that pin both axes are the same either way
    assert s_on["constraints"] - s_on["corridor"] == s_off["constraints"]
    corridor = []
    for e in on.snapshot().edges:
        if e.kind == "refinement":
            ev = np.linalg.eigvalsh(e.information[:2, :2])
            if ev[0] < 1.0:                          # sigma above 1 m in some direction
                corridor.append((ev, e.information[2, 2]))
    assert len(corridor) == s_on["corridor"]
    for ev, heading_info in corridor:
        # no say along the corridor; across it and in heading, the match's own (inflated) sigmas
        assert ev[0] <= 1.0 / CORRIDOR_ALONG_SIGMA_M ** 2, ev
        assert ev[1] > 1.0 / 0.1 ** 2 and heading_info > 1.0 / np.radians(2.0) ** 2, (ev, heading_info)
    after_on = aligned_ate_rmse(run.true_poses, on.snapshot().poses)
    after_off = aligned_ate_rmse(run.true_poses, off.snapshot().poses)
    # here 0.230 m before settling, 0.185 with them, 0.231 without
    assert after_on < 0.9 * min(before, after_off), (before, after_on, after_off)
