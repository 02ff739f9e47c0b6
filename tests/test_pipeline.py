"""SlamPipeline end to end on simulated drives: accuracy, loop closure, modes, determinism, ordering."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import cairn.graph.loops
from cairn.bench.corridors import corridor_case
from cairn.clients.evaluate import aligned_ate_rmse
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import wrap_angle
from cairn.graph.config import FusionMode, SessionConfig
from cairn.graph.errors import OutOfOrder
from cairn.graph.pipeline import SlamPipeline
from worlds import align_to_first, feed_run, position_errors, settled_ring

# 300 scans (30 m) round rooms A and B of the L-shaped floor and back along the
# corridor they started in: the route revisits its start after about 25 m
N_SCANS = 300


@pytest.fixture(scope="module")
def run():
    return simulate_run(l_shaped_floor(), N_SCANS, np.random.default_rng(0), "medium")


def run_pipeline(run, fusion: FusionMode = FusionMode.ci, odometry_lead: int = 0) -> SlamPipeline:
    pipeline = SlamPipeline(SessionConfig(fusion=fusion))
    feed_run(pipeline, run, odometry_lead)
    return pipeline


@pytest.fixture(scope="module")
def ci_pipeline(run):
    return run_pipeline(run, FusionMode.ci)


def assert_same_snapshot(a, b):
    np.testing.assert_array_equal(a.stamps, b.stamps)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.keyframe_index, b.keyframe_index)
    assert len(a.edges) == len(b.edges)
    for ea, eb in zip(a.edges, b.edges):
        assert (ea.i, ea.j, ea.kind) == (eb.i, eb.j, eb.kind)
        np.testing.assert_array_equal(ea.measurement, eb.measurement)
        np.testing.assert_array_equal(ea.information, eb.information)


def test_trajectory_has_one_pose_per_scan(run, ci_pipeline):
    snap = ci_pipeline.snapshot()
    assert snap.poses.shape == (N_SCANS, 3)
    np.testing.assert_array_equal(snap.stamps, run.stamps)
    status = ci_pipeline.status()
    assert status["scans_processed"] == N_SCANS and status["scans_pending"] == 0
    assert 0 < status["keyframes"] < N_SCANS
    assert snap.keyframe_index[0] == 0 and np.all(np.diff(snap.keyframe_index) > 0)


def test_slam_is_far_more_accurate_than_odometry(run, ci_pipeline):
    slam = position_errors(ci_pipeline.snapshot().poses, run.true_poses)
    odom = position_errors(run.odom_poses, run.true_poses)
    assert odom.max() > 0.2                          # the wheels really drift
    assert slam.mean() < 0.3 * odom.mean()
    assert slam.max() < 0.3 * odom.max()


def test_revisit_closes_a_loop(ci_pipeline):
    loops = ci_pipeline.status()["loop_closures"]
    assert loops["accepted"] > 0
    assert any(e.kind == "loop" for e in ci_pipeline.snapshot().edges)


def run_with_a_wrong_first_loop(run, monkeypatch, retract_every: int):
    """The run, the first loop closure verified once a loop that pins both axes has anchored the
    estimate, 0.4 m off sideways (within the gate of an estimate that certain: accepted at once).

    Returns the pipeline, unsettled, and that loop's (j, k)."""
    finish, gate, wrong, anchors = cairn.graph.loops.LoopCloser.finish, cairn.graph.loops.LoopCloser.gate, [], []

    def anchoring(self, *args, **kwargs):
        accepted = gate(self, *args, **kwargs)
        anchors.extend(m for m in accepted if not m.corridor)
        return accepted

    def faulty(self, *args, **kwargs):
        found = finish(self, *args, **kwargs)
        if found is not None and not wrong and anchors:
            wrong.append((found.j, found.k))
            found = replace(found, measurement=found.measurement + np.array([0.0, 0.4, 0.0]))
        return found

    monkeypatch.setattr(cairn.graph.loops.LoopCloser, "finish", faulty)
    monkeypatch.setattr(cairn.graph.loops.LoopCloser, "gate", anchoring)
    pipeline = SlamPipeline(SessionConfig.model_validate({"loop_closure": {"retract_every": retract_every}}))
    feed_run(pipeline, run)
    return pipeline, wrong[0]


def loop_pairs(pipeline) -> set[tuple[int, int]]:
    return {(e.i, e.j) for e in pipeline.snapshot().edges if e.kind == "loop"}


def test_a_wrong_loop_leaves_the_graph_while_mapping(run, monkeypatch):
    # The right loops of the revisit contradict it; GNC looks every retract_every keyframes
    pipeline, wrong = run_with_a_wrong_first_loop(run, monkeypatch, retract_every=10)
    assert pipeline.status()["loop_closures"]["retracted"] == 1
    assert wrong not in loop_pairs(pipeline) and len(loop_pairs(pipeline)) > 3


def test_a_conflict_left_waiting_is_settled_when_the_session_goes_idle(run, monkeypatch):
    # Looks paced out of the whole drive: the wrong loop stays until the session settles
    pipeline, wrong = run_with_a_wrong_first_loop(run, monkeypatch, retract_every=10 ** 6)
    assert pipeline.status()["loop_closures"]["retracted"] == 0 and wrong in loop_pairs(pipeline)
    pipeline.settle()
    assert pipeline.status()["loop_closures"]["retracted"] == 1 and wrong not in loop_pairs(pipeline)
    assert position_errors(pipeline.snapshot().poses, run.true_poses).max() < 0.1


def test_headings_are_accurate(run, ci_pipeline):
    aligned = align_to_first(ci_pipeline.snapshot().poses, run.true_poses)
    assert np.degrees(np.abs(wrap_angle(aligned[:, 2] - run.true_poses[:, 2]))).max() < 3.0


def test_odometry_mode_reproduces_the_raw_odometry(run):
    pipeline = run_pipeline(run, FusionMode.odometry)
    poses = pipeline.snapshot().poses
    assert poses.shape == (N_SCANS, 3)
    np.testing.assert_allclose(poses[:, :2], align_to_first(run.odom_poses, poses)[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(poses[:, 2] - align_to_first(run.odom_poses, poses)[:, 2]), 0.0, atol=1e-6)
    assert pipeline.status()["loop_closures"]["accepted"] == 0
    assert pipeline.status()["lines"]["factors"] == 0
    assert {e.kind for e in pipeline.snapshot().edges} == {"odometry"}


def test_icp_mode_runs_and_beats_odometry(run):
    pipeline = run_pipeline(run, FusionMode.icp)
    snap = pipeline.snapshot()
    assert snap.poses.shape == (N_SCANS, 3)
    assert "scan" in {e.kind for e in snap.edges}
    slam = position_errors(snap.poses, run.true_poses)
    odom = position_errors(run.odom_poses, run.true_poses)
    assert slam.mean() < 0.3 * odom.mean()


def test_ci_mode_fuses(ci_pipeline):
    kinds = {e.kind for e in ci_pipeline.snapshot().edges}
    assert "fused" in kinds and "scan" not in kinds


def test_same_calls_give_identical_snapshots(run, ci_pipeline):
    again = run_pipeline(run, FusionMode.ci)
    assert_same_snapshot(ci_pipeline.snapshot(), again.snapshot())


def test_the_recovery_from_local_minima_runs_only_when_configured(short_run):
    counts = {}
    for recovery in (False, True):
        pipeline = SlamPipeline(SessionConfig(scan_matching={"recovery": recovery, "recovery_quality_m2": 1e-9}))
        feed_run(pipeline, short_run)
        counts[recovery] = pipeline.status()["scan_matching"]["recovered"]
        pipeline.close()
    assert counts[False] == 0 and counts[True] > 0, counts


def test_looking_at_the_estimate_changes_nothing_later(run, ci_pipeline):
    """Snapshots (with covariances, as an idle session publishes them) taken while keyframes wait for
    iSAM2 leave the rest of the run as it was: a service's estimate does not depend on when anyone looked."""
    looked = SlamPipeline(SessionConfig())
    for i in range(len(run.scans)):
        looked.add_odometry(float(run.stamps[i]), run.odom_poses[i])
        looked.add_scan(run.scans[i])
        if i % 7 == 3:
            seen = looked.snapshot(with_covariance=i % 2 == 0)
            assert seen.poses.shape == (i + 1 - looked.status()["scans_pending"], 3)
    assert_same_snapshot(looked.snapshot(), ci_pipeline.snapshot())


def test_the_background_thread_gives_the_same_map_as_the_session_thread(run, ci_pipeline):
    """Loop verification and half of refinement in the session's background thread land at fixed
    points: the same estimate, to the last digit, as with every job in the session thread."""
    in_thread = SlamPipeline(SessionConfig(background=False))
    feed_run(in_thread, run)
    in_thread.settle()
    background = SlamPipeline(SessionConfig(background=True))
    feed_run(background, run)
    background.settle()
    assert background.status()["loop_closures"]["accepted"] > 0
    assert background.status()["refinement"]["constraints"] > 0
    assert_same_snapshot(background.snapshot(), in_thread.snapshot())
    background.close()


@pytest.mark.parametrize("odometry_lead", [3, -3], ids=["odometry_ahead", "odometry_behind"])
def test_interleaving_that_respects_stamps_does_not_matter(run, ci_pipeline, odometry_lead):
    # odometry 3 messages ahead of the scans, or 3 behind (each scan waits for it)
    other = run_pipeline(run, FusionMode.ci, odometry_lead)
    assert other.status()["scans_without_odometry"] == 0
    assert_same_snapshot(ci_pipeline.snapshot(), other.snapshot())


# --- arrival order -------------------------------------------------------------

@pytest.fixture(scope="module")
def short_run():
    return simulate_run(l_shaped_floor(), 12, np.random.default_rng(0), "medium")


def test_scans_wait_for_covering_odometry(short_run):
    pipeline = SlamPipeline()
    pipeline.add_odometry(float(short_run.stamps[0]), short_run.odom_poses[0])
    for scan in short_run.scans[:3]:
        pipeline.add_scan(scan)
    status = pipeline.status()
    assert status["scans_processed"] == 1 and status["scans_pending"] == 2
    assert pipeline.snapshot().poses.shape == (1, 3)
    pipeline.add_odometry(float(short_run.stamps[1]), short_run.odom_poses[1])
    assert pipeline.status()["scans_pending"] == 1
    pipeline.add_odometry(float(short_run.stamps[2]), short_run.odom_poses[2])
    status = pipeline.status()
    assert status["scans_processed"] == 3 and status["scans_pending"] == 0
    assert status["scans_without_odometry"] == 0
    np.testing.assert_array_equal(pipeline.snapshot().stamps, short_run.stamps[:3])


def test_waiting_scans_give_the_same_result_as_in_order_feeding(short_run):
    in_order = SlamPipeline()
    late = SlamPipeline()
    for t, pose, scan in zip(short_run.stamps, short_run.odom_poses, short_run.scans):
        in_order.add_odometry(float(t), pose)
        in_order.add_scan(scan)
    for scan in short_run.scans[:4]:           # 0.6 s of scans before any odometry
        late.add_scan(scan)
    assert late.status()["scans_processed"] == 0
    for t, pose in zip(short_run.stamps, short_run.odom_poses):
        late.add_odometry(float(t), pose)
    for scan in short_run.scans[4:]:
        late.add_scan(scan)
    assert late.status()["scans_pending"] == 0
    assert_same_snapshot(in_order.snapshot(), late.snapshot())


def test_a_scan_stops_waiting_once_odometry_is_overdue(short_run):
    pipeline = SlamPipeline(SessionConfig(max_odometry_wait_s=0.5, fusion=FusionMode.odometry))
    pipeline.add_odometry(float(short_run.stamps[0]), short_run.odom_poses[0])
    for scan in short_run.scans[:5]:           # scans 0.0-0.8 s, odometry stuck at 0.0 s
        pipeline.add_scan(scan)
    status = pipeline.status()
    # the 0.2 s scan gave up when the 0.8 s one arrived; 0.4-0.8 s still wait
    assert status["scans_without_odometry"] == 1
    assert status["scans_processed"] == 2 and status["scans_pending"] == 3
    poses = pipeline.snapshot().poses
    np.testing.assert_allclose(poses[1], poses[0], atol=1e-9)      # held at the last known odometry


def test_out_of_order_stamps_are_refused(short_run):
    pipeline = SlamPipeline()
    for t, pose, scan in zip(short_run.stamps[:3], short_run.odom_poses[:3], short_run.scans[:3]):
        pipeline.add_odometry(float(t), pose)
        pipeline.add_scan(scan)
    with pytest.raises(OutOfOrder):
        pipeline.add_odometry(float(short_run.stamps[1]), short_run.odom_poses[1])
    with pytest.raises(OutOfOrder):
        pipeline.add_odometry(float(short_run.stamps[2]), short_run.odom_poses[2])   # same stamp
    with pytest.raises(OutOfOrder):
        pipeline.add_scan(short_run.scans[1])
    with pytest.raises(OutOfOrder):
        pipeline.add_scan(short_run.scans[2])
    status = pipeline.status()
    assert status["scans_received"] == 3 and status["odometry_received"] == 3
    # a refused message changes nothing: the session carries on
    pipeline.add_odometry(float(short_run.stamps[3]), short_run.odom_poses[3])
    pipeline.add_scan(short_run.scans[3])
    assert pipeline.snapshot().poses.shape == (4, 3)


def test_empty_pipeline_snapshot():
    snap = SlamPipeline().snapshot()
    assert snap.poses.shape == (0, 3) and snap.status["scans_processed"] == 0


def test_a_long_loop_round_a_bare_ring_corridor_closes():
    # 198 m round an office floor's ring corridor: the odometry ends metres out, and a wide search
    # in a bare corridor could slide along it, so it closes the loop in heading only
    run, pipeline, _ = settled_ring(lines=True)   # the defaults
    loops = pipeline.status()["loop_closures"]
    assert loops["ill_conditioned"] > 0 and loops["accepted"] > 0 and loops["retracted"] == 0, loops
    odometry = aligned_ate_rmse(run.true_poses, run.odom_poses)
    slam = aligned_ate_rmse(run.true_poses, pipeline.snapshot().poses)
    assert odometry > 3.0 and slam < 0.3 and slam < 0.05 * odometry, (slam, odometry)   # here 0.178 / 5.62 m


def test_corridor_searches_close_a_loop_that_no_corner_confirms():
    """1.2 laps of the ring: back in the first corridor, the robot never reaches a corner again. Wide
    searches refused in bare corridors close no loop at all; searched in heading only, they close it."""
    run, off, _ = settled_ring(corridor_searches=False, seed=1, n_scans=228)
    _, on, _ = settled_ring(corridor_searches=True, seed=1, n_scans=228)
    loops_off, loops_on = off.status()["loop_closures"], on.status()["loop_closures"]
    assert loops_off["accepted"] == 0 and loops_off["ill_conditioned"] > 0, loops_off
    assert loops_on["accepted"] > 0 and loops_on["retracted"] == 0, loops_on
    assert loops_on["corridor"] >= loops_on["accepted"], loops_on
    ate_off = aligned_ate_rmse(run.true_poses, off.snapshot().poses)
    ate_on = aligned_ate_rmse(run.true_poses, on.snapshot().poses)
    assert ate_on < 0.75 * ate_off, (ate_on, ate_off)          # here 0.104 against 0.236 m


def test_corridor_searches_keep_parallel_corridors_apart():
    """2.2 laps of a 50 x 8 m ring: its long corridors run 6 m apart, and a wide search in one lands in
    the other as well as in itself. Searching across as well as in heading closed it the wrong way
    (ATE 2 m, loops retracted); in heading only, nothing is retracted and the map stays right."""
    run = corridor_case("narrow-2.2", "medium", 1)
    assert run["corridor_searches"] > 0 and run["loops_accepted"] > 0 and run["loops_retracted"] == 0, run
    assert run["odometry_ate_m"] > 3.0 and run["ate_m"] < 0.15, run          # here 0.099 / 3.49 m
