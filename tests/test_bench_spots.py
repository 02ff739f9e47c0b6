"""``cairn bench spots``: the seed 001 ch. 5 simulation, EKF / UKF / factor graph on the same spots."""
from __future__ import annotations

import json
import math

import numpy as np

from cairn.bench.spots import (INITIAL_X0, METHODS, Q, TRUE_X0, bench_spots, run_filter, run_graph, seed_rig,
                                 simulate_run, triangulated)
from cairn.clients.cli import main


def test_cairn_bench_spots_prints_a_table_a_plot_and_ends_with_a_json_line(capsys, tmp_path):
    out = tmp_path / "spots.png"
    assert main(["bench", "spots", "--runs", "2", "--seed", "0", "--plot", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("ukf") for line in lines[:-1])
    summary = json.loads(lines[-1])
    assert summary["bench"] == "spots" and summary["runs"] == 2
    for m in (*METHODS, "graph_smoothed"):
        for when in ("final", "mean"):
            assert set(summary["rmse"][m][when]) == {"x_m", "y_m", "theta_deg"}
            assert all(math.isfinite(v) and v >= 0.0 for v in summary["rmse"][m][when].values())
    assert isinstance(summary["ordering_holds"], bool)
    assert out.stat().st_size > 10_000


def test_every_method_converges_from_the_seeds_initial_error():
    rng, rig = np.random.default_rng(0), seed_rig()
    truth, spots = simulate_run(rig, 30, rng)
    spots = triangulated(rig, spots)
    np.testing.assert_allclose(truth[0], TRUE_X0)
    estimates = {kind: run_filter(kind, rig, spots) for kind in ("ekf", "ukf")}
    estimates["graph"], smoothed = run_graph(rig, spots)
    for name, est in estimates.items():
        np.testing.assert_allclose(est[0], INITIAL_X0[[0, 1, 3]])
        err = est[10:] - truth[10:, [0, 1, 3]]
        assert np.abs(err[:, :2]).max() < 0.01, name                  # from 18 cm to under 1 cm
        assert np.abs(err[:, 2]).max() < math.radians(1.0), name
    # The smoothed first pose uses every later spot: far closer than the prior it started from
    assert np.hypot(*(smoothed[0, :2] - truth[0, :2])) < 0.01
    assert Q[3, 3] == 1e-4


def test_small_run_orders_graph_ukf_ekf_on_mean_rmse():
    """Graph ≤ UKF ≤ EKF on the RMSE over time (mean) in x, y and θ, 4 runs of 150 steps.

    At 4 runs the mean ordering holds for every seed tried (0-3); the final-step ordering does
    not (a few runs' heading excursions decide it), so that one is left to ``--runs 100``.
    """
    report = bench_spots(runs=4, seed=1)
    s = report["summary"]
    for axis in ("x_m", "y_m", "theta_deg"):
        assert s["graph"]["mean"][axis] <= s["ukf"]["mean"][axis] <= s["ekf"]["mean"][axis], axis
