"""Error budget: re-solving a run's pose graph with one class of measurements from the reference."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from cairn.bench.slam import BenchError, evaluate_scorer, run_bench
from cairn.bench.error_budget import BudgetError, error_budget, format_budget
from cairn.frontends.pose2d import between, compose
from cairn.graph.snapshot import Edge, Snapshot
from test_bench_slam import sim_case

INFO = np.diag([1 / 0.03 ** 2, 1 / 0.03 ** 2, 1 / 0.01 ** 2])


def square_drive(side: int = 10) -> np.ndarray:
    """Keyframe poses (4 side, 3) around a square of ``side`` m, 1 m apart, turning left at the corners."""
    poses, pose = [], np.zeros(3)
    for leg in range(4):
        for step in range(side):
            poses.append(pose.copy())
            pose = compose(pose, np.array([1.0, 0.0, np.pi / 2 if step == side - 1 else 0.0]))
    return np.array(poses)


def snapshot_of(truth: np.ndarray, sequential_error, loops: list[tuple[int, int]], gross: dict | None = None):
    """A run whose sequential edges each carry ``sequential_error`` (3,) (and ``gross`` {i: error} on some),
    whose loops are exact; the estimate is its measured chain."""
    edges, estimate = [], [truth[0]]
    for i in range(len(truth) - 1):
        m = between(truth[i], truth[i + 1]) + np.asarray(sequential_error) + (gross or {}).get(i, 0.0)
        edges.append(Edge(i, i + 1, m, INFO, "fused"))
        estimate.append(compose(estimate[-1], m))
    edges += [Edge(i, j, between(truth[i], truth[j]), INFO, "loop") for i, j in loops]
    n = len(truth)
    return Snapshot(version=1, stamps=np.arange(n, dtype=float), poses=np.array(estimate), covariances=None,
                    keyframe_index=np.arange(n), keyframe_points=tuple(np.zeros((0, 2)) for _ in range(n)),
                    base2laser=np.zeros(3), edges=tuple(edges))


def by_name(rows):
    return {r.name: r for r in rows}


def test_a_stretched_chain_is_put_on_its_along_track_edges():
    truth = square_drive()
    # Every sequential edge 3 cm too long; two exact loops, at the start and half way
    rows = by_name(error_budget(snapshot_of(truth, [0.03, 0.0, 0.0], [(0, 39), (10, 30)]),
                                np.arange(len(truth), dtype=float), truth))
    assert rows["estimate"].ate_rmse_m > 0.05
    assert rows["re-solved"].ate_rmse_m > 0.02            # the loops pull, the stretch stays in between
    assert rows["sequential along-track"].ate_rmse_m < 1e-3
    assert rows["sequential"].ate_rmse_m < 1e-3
    assert rows["sequential along-track"].replaced == rows["sequential"].replaced == len(truth) - 1
    # The other components were right already: taking them from the reference changes nothing
    for name in ("sequential cross-track", "sequential heading", "loops"):
        assert rows[name].ate_rmse_m == pytest.approx(rows["re-solved"].ate_rmse_m, abs=1e-4), name
    assert rows["loops"].replaced == 2


def test_one_gross_edge_is_found_beyond_three_sigma():
    truth = square_drive()
    snapshot = snapshot_of(truth, [0.0, 0.0, 0.0], [(0, 39)], gross={15: np.array([0.0, 0.0, 0.2])})
    rows = by_name(error_budget(snapshot, np.arange(len(truth), dtype=float), truth))
    assert rows["re-solved"].ate_rmse_m > 0.05             # a 0.2 rad heading error bends the square
    assert rows["sequential beyond 3σ"].replaced == 1
    assert rows["sequential beyond 3σ"].ate_rmse_m < 1e-3
    assert rows["sequential heading"].ate_rmse_m < 1e-3
    assert rows["sequential along-track"].ate_rmse_m > 0.05
    table = format_budget("square", list(rows.values()))
    assert "sequential beyond 3σ" in table and table.splitlines()[0].startswith("error budget square")


def test_map_refinement_constraints_count_with_the_loops_not_the_sequential_edges():
    truth = square_drive()
    snapshot = snapshot_of(truth, [0.03, 0.0, 0.0], [(0, 39)])
    refined = Edge(5, 35, between(truth[5], truth[35]) + np.array([0.0, 0.3, 0.0]), INFO, "refinement")
    snapshot = replace(snapshot, edges=snapshot.edges + (refined,))
    rows = by_name(error_budget(snapshot, np.arange(len(truth), dtype=float), truth))
    assert rows["loops"].replaced == 2
    assert rows["sequential"].replaced == rows["sequential along-track"].replaced == len(truth) - 1
    assert rows["sequential"].ate_rmse_m > 0.01          # the wrong refinement constraint still pulls


def test_keyframes_without_a_reference_pose_are_refused():
    truth = square_drive()
    snapshot = snapshot_of(truth, [0.0, 0.0, 0.0], [])
    with pytest.raises(BudgetError, match="3 of 40 keyframes have no reference pose"):
        error_budget(snapshot, np.arange(37, dtype=float), truth[:37])


def test_the_bench_reports_each_runs_budget(tmp_path):
    case, _ = sim_case(tmp_path, seed=5, n_scans=120)
    (run,) = run_bench([case], tmp_path / "out", evaluate_scorer, budget=True)
    rows = by_name(run.budget)
    assert list(rows)[:2] == ["estimate", "re-solved"] and len(rows) == 8
    # On the simulator the estimate is the pose graph's optimum, and perfect sequential edges beat it
    assert rows["re-solved"].ate_rmse_m == pytest.approx(rows["estimate"].ate_rmse_m, abs=0.005)
    assert rows["sequential"].ate_rmse_m < rows["estimate"].ate_rmse_m
    report = json.loads(json.dumps(run.as_dict()))
    assert [r["name"] for r in report["error_budget"]] == list(rows)
    with pytest.raises(BenchError, match="in-process"):
        run_bench([case], tmp_path / "out", evaluate_scorer, budget=True, via_http="http://127.0.0.1:9")
