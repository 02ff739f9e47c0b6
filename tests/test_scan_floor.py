"""The scans' floor under a reference: millimetres under the truth (where walls constrain), the size of the error under a wrong reference."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.clients.carmen import CarmenScan, read_carmen_log, write_carmen_log
from cairn.clients.evaluate import aligned_ate_rmse
from cairn.bench.scan_floor import FloorError, reference_floor, scan_floor
from cairn.bench.sim import rooms_floorplan, simulate_run
from cairn.frontends.pose2d import between, compose


@pytest.fixture(scope="module")
def run():
    # A corridor with rooms on both sides, driven out and back: door frames and room walls everywhere
    return simulate_run(rooms_floorplan(np.random.default_rng(3)), 120, np.random.default_rng(7), "medium",
                        scan_period_s=0.8, max_range_m=15.0)


def points(run):
    return [scan.points() for scan in run.scans]


def test_the_truth_as_reference_has_a_floor_of_millimetres(run):
    floor = scan_floor(run.true_poses, points(run))
    assert floor.scans == 120 and floor.pairs > 2 * 120
    assert floor.ate_rmse_m < 0.01, floor


def stretched(poses: np.ndarray, factor: float) -> np.ndarray:
    """The trajectory with every step's translation scaled: a reference built on long wheels."""
    steps = between(poses[:-1], poses[1:])
    steps[:, :2] *= factor
    out = [poses[0]]
    for step in steps:
        out.append(compose(out[-1], step))
    return np.array(out)


def test_a_reference_the_scans_disagree_with_is_pulled_back_by_them(run):
    wrong = stretched(run.true_poses, 1.02)
    off_by = aligned_ate_rmse(run.true_poses, wrong)
    assert off_by > 0.05
    floor = scan_floor(wrong, points(run))
    assert floor.ate_rmse_m > 0.6 * off_by, (floor, off_by)
    # The optimum sits nearer the truth than the reference it started from
    assert aligned_ate_rmse(run.true_poses, floor.poses) < 0.4 * off_by
    # Stronger odometry holds it nearer the reference it was told
    held = scan_floor(wrong, points(run), odometry_fraction=0.005)
    assert held.ate_rmse_m < 0.8 * floor.ate_rmse_m


def test_the_log_form_pairs_scans_with_reference_poses_by_stamp(run, tmp_path):
    log = tmp_path / "run.log"
    write_carmen_log(log, [CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
                           for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)])
    carmen = read_carmen_log(log)
    # Every other reference pose, stamped 2 ms late: half the scans take part
    floor = reference_floor(run.stamps[::2] + 0.002, run.true_poses[::2], carmen)
    assert floor.scans == 60 and floor.ate_rmse_m < 0.01
    with pytest.raises(FloorError, match="within 5 ms"):
        reference_floor(run.stamps + 100.0, run.true_poses, carmen)
    with pytest.raises(FloorError, match="2 poses but 1 scans"):
        scan_floor(run.true_poses[:2], points(run)[:1])
