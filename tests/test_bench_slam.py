"""``cairn bench slam``: runner, table and JSON on simulated logs; the referee path on the shared logs.

The runner takes (log, reference) cases and a pluggable scorer, so the simulator's
runs are scored by clients.evaluate here; ``score.py`` itself is exercised only when
../shared is present.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cairn.bench.slam import (PERTURBATION, BenchCase, consistency_rows, evaluate_scorer, floor_rows,
                                format_consistency_rows, format_floor_rows, format_sensitivity, format_summary, load_log,
                                make_noisy_case, perturbed, referee_scorer, replay_in_process, report_dict, run_bench,
                                sensitivity, summarise, table_header, table_row)
from cairn.clients.carmen import CarmenScan, read_carmen_log, write_carmen_log
from cairn.clients.cli import main
from cairn.clients.consistency import trajectory_consistency
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.graph.exports import read_tum_trajectory, write_tum_trajectory

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
SIM_MAX_RANGE_M = 30.0


def sim_case(tmp_path: Path, seed: int, n_scans: int = 120) -> tuple[BenchCase, Path]:
    """A simulated drive as a CARMEN log plus its true poses as the TUM reference; and the odometry as TUM."""
    run = simulate_run(l_shaped_floor(), n_scans, np.random.default_rng(seed), "medium",
                       scan_period_s=0.5, max_range_m=SIM_MAX_RANGE_M)
    case = BenchCase("sim", "medium", seed, tmp_path / f"sim-{seed}.log", tmp_path / f"sim-{seed}.tum")
    write_carmen_log(case.log_path, [
        CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
        for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)])
    write_tum_trajectory(case.ref_path, run.stamps, run.true_poses)
    odometry_path = tmp_path / f"sim-{seed}.odom.tum"
    write_tum_trajectory(odometry_path, run.stamps, run.odom_poses)
    return case, odometry_path


def test_runner_table_and_json_on_simulated_runs(tmp_path):
    cases, odometry = zip(*(sim_case(tmp_path, seed) for seed in (1, 2)))
    rows = []
    results = run_bench(cases, tmp_path / "out", evaluate_scorer, on_result=lambda r: rows.append(table_row(r)))
    report = report_dict(results, {"scorer": "cairn.clients.evaluate"})
    text = "\n".join([table_header(), *rows, format_summary(report["summary"]), json.dumps(report)])
    print(text)

    assert len(rows) == 2 and rows[0].split()[:3] == ["sim", "medium", "1"], rows
    parsed = json.loads(text.splitlines()[-1])
    assert [(r["building"], r["seed"]) for r in parsed["runs"]] == [("sim", 1), ("sim", 2)]
    for run, odom_path, case in zip(parsed["runs"], odometry, cases):
        scores = run["scores"]
        assert {"ate_rmse", "rpe1_t", "rpe1_r", "final_t", "coverage"} <= scores.keys()
        assert scores["coverage"] == 1.0 and run["scans"] == 120
        odometry_ate = evaluate_scorer(case.ref_path, odom_path)["ate_rmse"]
        # scan matching on clean simulated walls: centimetres, a fraction of the odometry's error
        assert scores["ate_rmse"] < min(0.03, 0.5 * odometry_ate), (scores["ate_rmse"], odometry_ate)
        split = run["time_split_s"]
        assert set(split) == {"scan_matching", "loop_search", "optimisation", "refinement", "other"}
        assert split["refinement"] > 0.0                    # on by default: the bench settles like the server
        assert sum(split.values()) == pytest.approx(run["wall_s"], abs=0.01)
        assert run["scans_per_s"] == pytest.approx(run["scans"] / run["wall_s"], rel=0.01)
        assert {"accepted", "rejected"} <= run["loop_closures"].keys()
        assert run["lines"]["landmarks"] > 0 and run["lines"]["factors"] > 0   # lines are on by default

    (group,) = parsed["summary"]
    assert group["seeds"] == [1, 2] and group["ate_ratio"]["1"] == 1.0
    runs = parsed["runs"]
    assert group["mean"]["ate_rmse"] == pytest.approx(np.mean([r["scores"]["ate_rmse"] for r in runs]))
    assert group["ate_ratio"]["2"] == pytest.approx(runs[1]["scores"]["ate_rmse"] / runs[0]["scores"]["ate_rmse"])


def test_parallel_runs_give_the_same_estimates(tmp_path):
    cases = [sim_case(tmp_path, seed, n_scans=60)[0] for seed in (3, 4)]
    serial = run_bench(cases, tmp_path / "serial", evaluate_scorer, max_scans=40)
    parallel = run_bench(cases, tmp_path / "parallel", evaluate_scorer, max_scans=40, jobs=2)
    for a, b in zip(serial, parallel):
        assert a.case == b.case and a.scans == b.scans == 40
        assert a.scores == b.scores   # the pipeline is deterministic


def test_a_perturbed_replica_differs_from_its_log_only_in_the_odometrys_last_digits(tmp_path):
    case, _ = sim_case(tmp_path, seed=9, n_scans=30)
    carmen = load_log(case.log_path)
    a, b, again = perturbed(carmen, 1), perturbed(carmen, 2), perturbed(carmen, 1)
    offsets = a.odometry - carmen.odometry
    assert 0 < np.abs(offsets).max() < 10 * PERTURBATION and np.std(offsets) == pytest.approx(PERTURBATION, rel=0.5)
    np.testing.assert_array_equal(a.odometry, again.odometry)             # seeded by the replica
    assert not np.array_equal(a.odometry, b.odometry)
    np.testing.assert_array_equal(a.stamps, carmen.stamps)
    np.testing.assert_array_equal(a.references, carmen.references)
    assert all(np.array_equal(x.ranges, y.ranges) for x, y in zip(a.scans, carmen.scans))


def test_replicas_are_scored_apart_from_the_summary(tmp_path):
    case, _ = sim_case(tmp_path, seed=3, n_scans=60)
    results = run_bench([case, case.replicated(1)], tmp_path / "out", evaluate_scorer)
    assert (tmp_path / "out" / "sim-medium-3.p1.est.tum").is_file() and results[1].case.name == "sim-medium-3.p1"
    assert table_row(results[1]).split()[2] == "3.p1"
    (summary,) = summarise(results)                                   # the log as made, not its replica
    assert summary["seeds"] == [3] and summary["mean"]["ate_rmse"] == results[0].scores["ate_rmse"]
    per_run, overall = sensitivity(results)
    assert per_run["ate_rmse"] == [r.scores["ate_rmse"] for r in results]
    assert overall["runs"] == 2 and overall["max"] == max(per_run["ate_rmse"])
    assert "over 2 runs" in format_sensitivity([per_run, overall])
    assert report_dict(results, {})["runs"][1]["replica"] == 1
    assert sensitivity(results[:1]) == []                             # no replicas, no table


def test_in_process_runs_settle_like_the_server(tmp_path):
    # The server settles an idle session (map refinement, when configured); the bench must too,
    # or a refinement config would be scored without its refinement
    case, _ = sim_case(tmp_path, seed=6, n_scans=120)
    config = {"refinement": {"enabled": True, "radius_m": 5.0, "min_neighbours": 1}}
    (run,) = run_bench([case], tmp_path / "out", evaluate_scorer, config=config)
    run_status = replay_in_process(load_log(case.log_path), tmp_path / "again.tum", config).status
    assert run_status["refinement"]["keyframes_refined"] == run_status["keyframes"] > 0
    assert run.split_s["refinement"] > 0                    # its time is its own, not hidden in "other"
    assert sum(run.split_s.values()) == pytest.approx(run.wall_s, abs=0.01)


def test_the_report_counts_line_landmarks_and_factors(tmp_path):
    case, _ = sim_case(tmp_path, seed=8, n_scans=120)
    (run,) = run_bench([case], tmp_path / "out", evaluate_scorer, config={"lines": {"enabled": True}})
    assert run.lines["landmarks"] > 0 and run.lines["factors"] >= 2 * run.lines["landmarks"]
    assert f"{run.lines['landmarks']}/{run.lines['factors']}" in table_row(run).split()
    assert "lines" in table_header().split()


def test_consistency_of_estimate_and_reference(tmp_path):
    case, odometry_path = sim_case(tmp_path, seed=7, n_scans=240)
    results = run_bench([case], tmp_path / "out", evaluate_scorer)
    (row,) = consistency_rows(results, tmp_path / "out")
    est, ref = row["estimate"], row["reference"]
    assert est["scans"] == ref["scans"] == 240 and est["compared"] > 0.5 * est["returns"]
    # The reference is the simulator's truth: the estimate is close to it, odometry far from it
    assert ref["median_m"] <= est["median_m"] < 2 * ref["median_m"] + 0.005, (est, ref)
    odometry = trajectory_consistency(*read_tum_trajectory(odometry_path), load_log(case.log_path))
    assert odometry.median_m > 2 * est["median_m"], (odometry, est)
    text = format_consistency_rows([row])
    assert "map consistency" in text and text.splitlines()[-1].split()[:3] == ["sim", "medium", "7"]


def test_one_scan_floor_per_building(tmp_path):
    cases = [sim_case(tmp_path, seed, n_scans=60)[0] for seed in (1, 2)]
    results = run_bench(cases, tmp_path / "out", evaluate_scorer)
    (row,) = floor_rows(results)                 # two seeds, one building: one reference to re-solve
    assert row["building"] == "sim" and row["scans"] == 60 and row["pairs"] > 60
    # The simulator's truth as the reference: the scans agree with it to centimetres (its corridors
    # leave ICP a little slack along them)
    assert row["ate_rmse_m"] < 0.04, row
    text = format_floor_rows([row])
    assert "scan floor" in text and text.splitlines()[-1].split()[:3] == ["sim", "60", str(row["pairs"])]


def test_replay_through_a_running_server(live_server, tmp_path):
    case, odometry_path = sim_case(tmp_path, seed=5, n_scans=60)
    (result,) = run_bench([case], tmp_path / "out", evaluate_scorer, via_http=live_server.url)
    assert result.scans == 60 and result.scores["coverage"] == 1.0
    assert result.scores["ate_rmse"] < 0.25 * evaluate_scorer(case.ref_path, odometry_path)["ate_rmse"]
    # the split comes from the server's pipeline status
    assert result.split_s["scan_matching"] > 0 and result.split_s["other"] >= 0


def test_a_wheels_replay_in_process_maps_as_the_poses_replay(tmp_path):
    # The log's odometry as the synthesised ticks and yaw rates a wheels replay posts, fed as the
    # server applies them: a map as good as from the poses, the session declaring the wheels' noise
    case, odometry_path = sim_case(tmp_path, seed=6, n_scans=80)
    (poses,) = run_bench([case], tmp_path / "poses", evaluate_scorer)
    (wheels,) = run_bench([case], tmp_path / "wheels", evaluate_scorer, odometry_source="wheels")
    odometry = evaluate_scorer(case.ref_path, odometry_path)["ate_rmse"]
    assert wheels.scans == 80 and wheels.scores["coverage"] == 1.0
    assert wheels.scores["ate_rmse"] < min(0.25 * odometry, 1.5 * poses.scores["ate_rmse"] + 0.01), \
        (wheels.scores, poses.scores, odometry)


@pytest.mark.skipif(not (SHARED / "bench" / "score.py").is_file(), reason=f"no shared folder at {SHARED}")
def test_the_wheel_path_on_intel_maps_as_the_poses_do(tmp_path):
    # Ticks at 40 Hz once claimed a metre's drive to 0.5 % (the wheel noise counted per message):
    # matches that disagreed with the odometry by more were refused, and the map was worse
    case = make_noisy_case(SHARED, "intel", "medium", 1, tmp_path)
    (poses,) = run_bench([case], tmp_path / "poses", referee_scorer(SHARED), max_scans=200)
    (wheels,) = run_bench([case], tmp_path / "wheels", referee_scorer(SHARED), max_scans=200,
                          odometry_source="wheels")
    print(f"first 200 scans of intel medium seed 1: ate {poses.scores['ate_rmse']:.4f} m from the poses, "
          f"{wheels.scores['ate_rmse']:.4f} m from the wheels")
    assert wheels.scores["ate_rmse"] < 1.3 * poses.scores["ate_rmse"], (wheels.scores, poses.scores)


def test_missing_shared_folder_is_a_clear_error(tmp_path, capsys):
    assert main(["bench", "slam", "--shared", str(tmp_path / "absent"), "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "cairn bench slam: error:" in err and "--shared" in err, err


@pytest.mark.skipif(not (SHARED / "bench" / "score.py").is_file(), reason=f"no shared folder at {SHARED}")
def test_the_command_scores_the_first_scans_of_intel_with_the_referee(tmp_path, capsys):
    out = tmp_path / "bench"
    code = main(["bench", "slam", "--shared", str(SHARED), "--buildings", "intel", "--levels", "medium",
                 "--seeds", "1", "--max-scans", "100", "--out", str(out)])
    printed = capsys.readouterr().out
    print(printed)
    assert code == 0
    lines = printed.strip().splitlines()
    assert any(line.split()[:4] == ["intel", "medium", "1", "100"] for line in lines), printed
    report = json.loads(lines[-1])
    (run,) = report["runs"]
    scores = run["scores"]
    assert scores["poses"] == 910 and math.isclose(scores["coverage"], 100 / 910)
    # against the log's own odometry over the same scans (ATE about 2.8 m)
    head = read_carmen_log(out / "intel-medium-1.log").head(100)
    odometry_path = tmp_path / "odometry.tum"
    write_tum_trajectory(odometry_path, head.stamps, head.odometry)
    odometry = referee_scorer(SHARED)(out / "intel-medium-1.tum", odometry_path)
    assert scores["ate_rmse"] < 0.1 * odometry["ate_rmse"], (scores, odometry)
    assert scores["rpe1_t"] < 0.5 * odometry["rpe1_t"], (scores, odometry)

    # clients.evaluate's figures agree with the referee's on the same files
    ref, est = out / "intel-medium-1.tum", out / "intel-medium-1.est.tum"
    ours, referee = evaluate_scorer(ref, est), referee_scorer(SHARED)(ref, est)
    for key in ("coverage", "ate_rmse", "ate_rot", "rpe1_t", "rpe1_r", "rpe10_t", "final_t", "final_r"):
        assert ours[key] == pytest.approx(referee[key], rel=1e-4, abs=1e-5), key


def test_the_benchmarks_find_the_shared_folder_beside_the_checkout():
    from cairn.bench.load import REPO_ROOT as load_root
    from cairn.bench.slam import default_shared_dir
    from cairn.bench.x1smsm import default_shared_dir as x1smsm_shared

    assert default_shared_dir() == x1smsm_shared() == SHARED.resolve()
    assert load_root == REPO_ROOT and (load_root / "pyproject.toml").is_file()
