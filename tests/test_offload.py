"""Frontend jobs in a child process (graph.offload): the same map as in the session thread, and
nothing lost when the child goes."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from clients.sim import l_shaped_floor, simulate_run
from frontends.icp import IcpParams
from graph.config import LoopClosure, SessionConfig
from graph.loops import LoopVerifier, VerifyJob
from graph.offload import Offload
from graph.pipeline import SlamPipeline

# Rooms A and B of the L-shaped floor and back: loops close, walls are long enough for landmarks
N_SCANS = 300


@pytest.fixture(scope="module")
def run():
    return simulate_run(l_shaped_floor(), N_SCANS, np.random.default_rng(0), "medium")


def mapped(run, background: bool, kill_child_after: int | None = None,
           release_after: int | None = None) -> SlamPipeline:
    """The run through a pipeline with lines on, settled (refinement too); the child killed, or released
    as an idle session's is, midway if asked."""
    pipeline = SlamPipeline(SessionConfig(background=background, lines={"enabled": True}))
    for i in range(N_SCANS):
        if i == kill_child_after:
            assert pipeline.status()["background"]["child_process"]
            os.kill(pipeline._offload.pid, signal.SIGKILL)
        if i == release_after:
            pipeline.release()
            assert not pipeline.status()["background"]["child_process"]
        pipeline.add_odometry(float(run.stamps[i]), run.odom_poses[i])
        pipeline.add_scan(run.scans[i])
    pipeline.settle()
    return pipeline


@pytest.fixture(scope="module")
def in_thread(run):
    return mapped(run, background=False)


def assert_same_map(a: SlamPipeline, b: SlamPipeline) -> None:
    np.testing.assert_array_equal(a.snapshot().poses, b.snapshot().poses)
    assert [(e.i, e.j, e.kind) for e in a.snapshot().edges] == [(e.i, e.j, e.kind) for e in b.snapshot().edges]
    la, lb = a.line_landmarks(), b.line_landmarks()
    assert la.keys() == lb.keys()
    for k in la:
        np.testing.assert_array_equal(la[k], lb[k])


def test_the_child_process_makes_the_same_map_as_the_session_thread(run, in_thread):
    pipeline = mapped(run, background=True)
    status = pipeline.status()
    assert status["background"]["child_process"]
    assert status["background"]["jobs"] > status["keyframes"]   # a segment job per keyframe, loops, refinement
    assert status["loop_closures"]["accepted"] > 0
    assert status["lines"]["factors"] > 0
    assert status["refinement"]["constraints"] > 0
    assert not in_thread.status()["background"]["child_process"]
    assert_same_map(pipeline, in_thread)
    pipeline.close()
    assert not pipeline.status()["background"]["child_process"]


def test_a_killed_child_loses_nothing(run, in_thread):
    pipeline = mapped(run, background=True, kill_child_after=N_SCANS // 2)
    assert not pipeline.status()["background"]["child_process"]     # the session thread took over
    assert_same_map(pipeline, in_thread)


def test_a_released_child_comes_back_with_the_next_job_and_the_same_map(run, in_thread):
    pipeline = mapped(run, background=True, release_after=N_SCANS // 2)
    assert pipeline.status()["background"]["child_process"]          # a new one, for the second half
    assert_same_map(pipeline, in_thread)
    pipeline.close()


def test_a_job_that_fails_in_the_child_fails_in_the_caller():
    offload = Offload(LoopVerifier(LoopClosure(), IcpParams(), 25.0), background=True)
    no_map = VerifyJob(0, 9, np.zeros(3), 1.0, 0.1, (0, 5), np.zeros((0, 3)), (), np.zeros((50, 2)), -10)
    ticket = offload.submit("verify", no_map)            # a local map of no keyframes cannot be made
    with pytest.raises(ValueError, match="need at least one array"):
        offload.collect(ticket)
    assert offload.in_child                     # a failed job is the job's, not the child's
    with pytest.raises(KeyError):
        offload.collect(ticket)
    offload.close()


def test_outcomes_come_back_in_any_order():
    offload = Offload(LoopVerifier(LoopClosure(), IcpParams(), 25.0), background=True)
    wall = np.column_stack([np.linspace(-2.0, 2.0, 60), np.full(60, 3.0)])
    tickets = [offload.submit("segments", (wall + [0.0, i], np.radians(1.0), 0.0)) for i in range(3)]
    rho = {t: offload.collect(t)[0].rho for t in reversed(tickets)}
    assert [round(rho[t], 6) for t in tickets] == [3.0, 4.0, 5.0]
    offload.close()


def test_an_unknown_job_is_refused_at_once():
    offload = Offload(LoopVerifier(LoopClosure(), IcpParams(), 25.0), background=False)
    with pytest.raises(ValueError, match="unknown job kind 'lines'"):
        offload.submit("lines", None)
