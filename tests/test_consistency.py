"""Map consistency without ground truth: the true trajectory's walls coincide across passes, perturbed ones' less."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cairn.clients.carmen import CarmenScan, read_carmen_log, write_carmen_log
from cairn.clients.cli import main
from cairn.clients.consistency import ConsistencyError, map_consistency, trajectory_consistency
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import compose
from cairn.graph.exports import write_tum_trajectory


@pytest.fixture(scope="module")
def run():
    # The L-shaped floor's route driven out and back: every stretch is seen on two passes
    return simulate_run(l_shaped_floor(), 250, np.random.default_rng(4), "medium", scan_period_s=0.4,
                        max_range_m=15.0)


def points(run):
    return [scan.points() for scan in run.scans]


def jittered(poses: np.ndarray, sigma_m: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, 1.0, poses.shape) * np.array([sigma_m, sigma_m, sigma_m / 5.0])
    return compose(poses, noise)


def test_the_true_trajectory_is_the_most_consistent(run):
    truth = map_consistency(run.true_poses, points(run))
    assert truth.scans == 250 and 0.5 * truth.returns < truth.compared <= truth.returns
    # 1 cm range noise on both sightings of a wall: about a centimetre apart
    assert truth.median_m < 0.012, truth
    worse = [map_consistency(jittered(run.true_poses, s), points(run)) for s in (0.01, 0.03)]
    assert truth.median_m < worse[0].median_m < worse[1].median_m
    assert truth.mean_m < worse[0].mean_m < worse[1].mean_m
    # Drifting odometry: the second pass lies decimetres off the first
    odometry = map_consistency(run.odom_poses, points(run))
    assert odometry.median_m > 3 * truth.median_m, (odometry, truth)


def test_a_single_pass_has_nothing_to_compare(run):
    first_leg = slice(0, 20)            # 4 m of straight corridor: no scan is 5 m from another
    result = map_consistency(run.true_poses[first_leg], points(run)[first_leg])
    assert result.compared == 0 and result.mean_m is None and result.median_m is None
    assert result.returns > 0


def test_scans_take_the_trajectory_pose_nearest_in_time(run, tmp_path):
    log = tmp_path / "run.log"
    write_carmen_log(log, [CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
                           for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)])
    carmen = read_carmen_log(log)
    direct = map_consistency(run.true_poses[::2], points(run)[::2])
    # Every other pose, stamped 2 ms late: half the scans are placed, by the pose of their own stamp
    by_stamp = trajectory_consistency(run.stamps[::2] + 0.002, run.true_poses[::2], carmen)
    assert by_stamp.scans == direct.scans == 125
    assert by_stamp.median_m == pytest.approx(direct.median_m, rel=0.05)   # the log keeps ranges to 0.1 mm
    with pytest.raises(ConsistencyError, match="within 5 ms"):
        trajectory_consistency(run.stamps + 100.0, run.true_poses, carmen)


def test_evaluate_reports_consistency_for_reference_and_estimates(run, tmp_path, capsys):
    log = tmp_path / "run.log"
    write_carmen_log(log, [CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
                           for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)])
    ref, est = tmp_path / "ref.tum", tmp_path / "odom.tum"
    write_tum_trajectory(ref, run.stamps, run.true_poses)
    write_tum_trajectory(est, run.stamps, run.odom_poses)

    assert main(["evaluate", str(ref), str(est), "--scans", str(log)]) == 0
    table = capsys.readouterr().out
    assert "map consistency" in table and "ref.tum (reference)" in table and "odom.tum" in table

    assert main(["evaluate", str(ref), str(est), "--scans", str(log), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    rows = {r["name"]: r for r in report["consistency"]["trajectories"]}
    assert rows["ref.tum (reference)"]["median_m"] < rows["odom.tum"]["median_m"]
    assert report["consistency"]["scans"] == str(log)
