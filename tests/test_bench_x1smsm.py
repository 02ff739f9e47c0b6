"""``cairn bench x1smsm``: environments closed as seed 004 §6.1 does, the protocol on simulated scans, the CLI."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cairn.bench.x1smsm import (METHODS, bench_on_environments, environment_from_scan, headline,
                                  inside_polygon, sample_free_pose)
from cairn.clients.carmen import CarmenScan
from cairn.clients.cli import main
from cairn.bench.sim import l_shaped_floor, simulate_scan

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"


def simulated_environment(laser2map, name: str):
    """An environment from a simulated 180-beam CARMEN-like scan in the L-shaped floor."""
    scan = simulate_scan(l_shaped_floor().walls, laser2map, 0.0, np.random.default_rng(0), range_sigma_m=0.0)
    carmen = CarmenScan(stamp=0.0, ranges=scan.ranges, odom=laser2map, reference=laser2map)
    return environment_from_scan(carmen, max_range_m=scan.range_max, name=name), carmen


def test_environment_is_the_scan_closed_by_an_arc():
    pose = np.array([3.0, 5.0, 0.4])
    env, carmen = simulated_environment(pose, "roomA")
    n_seen = carmen.beams
    seen, arc = env.vertices[:n_seen], env.vertices[n_seen:]
    d_arc = np.hypot(*(arc - pose[:2]).T)
    np.testing.assert_allclose(d_arc, min(carmen.ranges[0], carmen.ranges[-1]))   # §6.1 radius
    assert n_seen + len(arc) == 360
    np.testing.assert_allclose(np.hypot(*(seen - pose[:2]).T), carmen.ranges)
    assert inside_polygon(pose[:2], env.vertices)[0]
    p = sample_free_pose(env, np.random.default_rng(1), 0.5)
    assert p is not None and inside_polygon(p[:2], env.vertices)[0]


def test_protocol_on_simulated_environments():
    envs = [simulated_environment(np.array([3.0, 5.0, 0.4]), "roomA")[0],
            simulated_environment(np.array([9.0, 4.0, 2.0]), "roomB")[0]]
    lines = []
    report = bench_on_environments(envs, repetitions=2, seed=0, sigmas_r_m=(0.03, 0.2), sigmas_m_m=(0.0, 0.05),
                                   emit=lines.append)
    rows = report["results"]
    assert len(rows) == 2 * 2 * len(METHODS) and len(lines) == 1 + len(rows)
    for row in rows:
        assert row["cases"] == 4
        assert 0.0 <= row["reduced_rate"] <= 1.0 and row["mean_time_ms"] > 0
        if row["method"] == "x1smsm":
            assert row["reduced_rate"] >= 0.75, row
            assert row["mean_orientation_error_rad"] < row["initial_orientation_error_rad"]
    parsed = json.loads(json.dumps(headline(report)))
    assert {r["method"] for r in parsed["results"]} == set(METHODS)


def test_missing_shared_folder_is_a_clear_error(tmp_path, capsys):
    assert main(["bench", "x1smsm", "--shared", str(tmp_path / "absent")]) == 1
    err = capsys.readouterr().err
    assert "cairn bench x1smsm: error:" in err and "--shared" in err, err


@pytest.mark.skipif(not (SHARED / "data" / "carmen" / "intel-corrected.log.gz").is_file(),
                    reason=f"no shared folder at {SHARED}")
def test_small_run_on_the_shared_logs(capsys):
    assert main(["bench", "x1smsm", "--shared", str(SHARED), "--environments", "1", "--repetitions", "1"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    last = json.loads(out[-1])
    assert last["bench"] == "x1smsm" and last["environments"] == 2
    assert len(last["results"]) == 4 * 2 * len(METHODS)
    assert all(r["cases"] == 2 for r in last["results"])
    assert {(r["sigma_r_m"], r["sigma_m_m"]) for r in last["results"]} == {
        (sr, sm) for sr in (0.03, 0.05, 0.10, 0.20) for sm in (0.0, 0.05)}
    assert math.isfinite(last["results"][0]["mean_time_ms"])
