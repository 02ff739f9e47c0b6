"""End to end: CARMEN logs replayed through the real server over HTTP, trajectory and map checked.

1. The first scans of the shared Intel log, with the shared bench tool's medium
   odometry noise, through ``replay_log`` (skipped without ../shared).
2. A simulated L-shaped floor written as a CARMEN file and replayed by the
   ``cairn replay`` command in a subprocess (runs on a fresh clone).
3. A replay re-sent into the same session after a SIGKILL: nothing applied twice.
"""
from __future__ import annotations

import io
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cairn.clients.carmen import CarmenLog, CarmenScan, read_carmen_log, write_carmen_log
from cairn.clients.client import CairnClient
from cairn.clients.replay import replay_log
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import between

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
INTEL_LOG = SHARED / "data" / "carmen" / "intel-corrected.log.gz"
NOISY_ODOMETRY = SHARED / "bench" / "noisy_odometry.py"
INTEL_SCANS = 150


def read_tum(text: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (n,) s and planar poses (n, 3) from TUM text ``t x y z qx qy qz qw``."""
    rows = [line.split() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    a = np.array(rows, dtype=float).reshape(-1, 8)
    theta = 2.0 * np.arctan2(a[:, 6], a[:, 7])   # yaw of a rotation about z
    return a[:, 0], np.column_stack([a[:, 1], a[:, 2], theta])


def translation_errors(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-pose translation error (n,) m, both trajectories expressed relative to their first pose."""
    est0_to_i = between(estimate[0], estimate)
    ref0_to_i = between(reference[0], reference)
    return np.hypot(*(est0_to_i[:, :2] - ref0_to_i[:, :2]).T)


def assert_map_shows_walls_and_free_space(png: bytes) -> None:
    image = Image.open(io.BytesIO(png))
    image.load()
    gray = np.asarray(image.convert("L"), dtype=np.uint8)
    assert gray.shape[0] > 20 and gray.shape[1] > 20, gray.shape
    # graph.render: occupied near black, free near white, unknown exactly 205: each counted apart
    dark, light, unknown = (gray < 60).mean(), (gray > 240).mean(), (gray == 205).mean()
    assert dark > 0.002, f"hardly any occupied (dark) cells: {dark:.4%}"
    assert light > 0.05, f"hardly any free (light) cells: {light:.4%}"
    assert unknown > 0.05, f"hardly any unknown (grey 205) cells: {unknown:.4%}"


def report(label: str, errors: np.ndarray, odometry_errors: np.ndarray) -> str:
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    return (f"{label}: estimate rms {rms(errors):.3f} m, max {errors.max():.3f} m; "
            f"odometry rms {rms(odometry_errors):.3f} m, max {odometry_errors.max():.3f} m")


@pytest.mark.skipif(not (INTEL_LOG.exists() and NOISY_ODOMETRY.exists()),
                    reason=f"shared data absent: {INTEL_LOG} (../shared beside the checkout)")
def test_intel_slice_with_noisy_odometry(live_server, tmp_path):
    # The shared referee makes drifting odometry from the corrected log (scans unchanged)
    noisy_log, reference_tum = tmp_path / "intel-medium.log", tmp_path / "intel.tum"
    subprocess.run([sys.executable, str(NOISY_ODOMETRY), str(INTEL_LOG), str(noisy_log), str(reference_tum),
                    "--level", "medium", "--seed", "1"], check=True, capture_output=True)
    carmen = read_carmen_log(noisy_log).head(INTEL_SCANS)
    _, reference = read_tum(reference_tum.read_text())
    reference = reference[:INTEL_SCANS]

    tum_path, map_path = tmp_path / "estimate.tum", tmp_path / "map.png"
    with CairnClient(live_server.url, timeout=60.0) as client:
        result = replay_log(client, carmen, "intel-slice", batch_size=25, progress=False,
                            tum_path=tum_path, map_path=map_path)
    assert result.scans_sent == INTEL_SCANS and result.batches == math.ceil(INTEL_SCANS / 25)

    # One pose per scan, at the scans' stamps
    stamps, estimate = read_tum(tum_path.read_text())
    assert len(stamps) == INTEL_SCANS
    np.testing.assert_allclose(stamps, carmen.stamps, atol=1e-6)

    # Scan matching removes most of the drift the odometry accumulates
    errors = translation_errors(estimate, reference)
    odometry_errors = translation_errors(carmen.odometry, reference)
    summary = report("intel", errors, odometry_errors)
    print(summary)
    # (odometry: about 8 m rms over these 150 scans; the service: 0.09 m rms, 0.24 m at most)
    assert np.sqrt(np.mean(errors ** 2)) < 0.12, summary
    assert errors.max() < 0.35, summary

    assert_map_shows_walls_and_free_space(map_path.read_bytes())


SIM_SCANS = 240
SIM_MAX_RANGE_M = 30.0


def test_simulated_floor_through_the_cairn_command(live_server, tmp_path):
    run = simulate_run(l_shaped_floor(), SIM_SCANS, np.random.default_rng(0), "medium",
                       scan_period_s=0.5, max_range_m=SIM_MAX_RANGE_M)
    log_path = tmp_path / "sim.log"
    write_carmen_log(log_path, [
        CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
        for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)])

    tum_path, map_path = tmp_path / "sim.tum", tmp_path / "sim.png"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    done = subprocess.run(
        [sys.executable, "-m", "cairn.clients.cli", "replay", str(log_path), "--url", live_server.url,
         "--session", "sim-l-floor", "--tum", str(tum_path), "--map", str(map_path),
         "--max-range", str(SIM_MAX_RANGE_M), "--batch-size", "30", "--quiet"],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr + live_server.log()[-3000:]
    assert f"replayed {SIM_SCANS} scans" in done.stdout and "session" in done.stdout, done.stdout
    assert done.stderr.strip() == "", done.stderr  # --quiet: no progress bar, no warnings

    stamps, estimate = read_tum(tum_path.read_text())
    assert len(stamps) == SIM_SCANS
    np.testing.assert_allclose(stamps, run.stamps, atol=1e-6)
    errors = translation_errors(estimate, run.true_poses)
    odometry_errors = translation_errors(run.odom_poses, run.true_poses)
    summary = report("sim", errors, odometry_errors)
    print(summary)
    # (odometry: about 0.9 m rms; the service on clean walls: 0.031 m rms, 0.068 m at most)
    assert np.sqrt(np.mean(errors ** 2)) < 0.045, summary
    assert errors.max() < 0.10, summary

    assert_map_shows_walls_and_free_space(map_path.read_bytes())


def test_resumed_replay_after_a_crash_applies_nothing_twice(live_server, tmp_path):
    run = simulate_run(l_shaped_floor(), 60, np.random.default_rng(1), "medium", scan_period_s=0.5)
    carmen = CarmenLog(scans=[CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
                              for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)],
                       max_range_m=run.scans[0].range_max, range_min_m=run.scans[0].range_min)
    with CairnClient(live_server.url, retries=10, backoff_s=0.2) as client:
        first = replay_log(client, carmen, "resume", batch_size=10, progress=False)
        before = client.trajectory(first.session_id, format="tum")
        live_server.kill()
        live_server.restart()
        # the whole log again into the same session, with the same deterministic batch ids
        again = replay_log(client, carmen, "resume", batch_size=10, progress=False, session_id=first.session_id)
        assert (again.batches, again.duplicates) == (6, 6)
        assert client.get_session(first.session_id)["status"]["scans_accepted"] == 60
        _, poses_before = read_tum(before)
        _, poses_after = read_tum(client.trajectory(first.session_id, format="tum"))
        np.testing.assert_allclose(poses_after, poses_before, atol=1e-6)
