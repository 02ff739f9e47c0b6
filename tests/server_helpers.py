"""Wire-format batches from the simulator, for the server tests."""
from __future__ import annotations

import numpy as np

from cairn.bench.sim import SimRun, l_shaped_floor, simulate_run


def sim_run(n_scans: int = 60, seed: int = 0, noise: str = "low") -> SimRun:
    """A short deterministic drive through the L-shaped floor."""
    return simulate_run(l_shaped_floor(), n_scans, np.random.default_rng(seed), noise, n_beams=90)


def scan_json(scan) -> dict:
    return {"stamp": float(scan.stamp), "angle_min": float(scan.angle_min),
            "angle_increment": float(scan.angle_increment), "range_min": float(scan.range_min),
            "range_max": float(scan.range_max), "ranges": [float(r) for r in scan.ranges]}


def odometry_json(stamp: float, pose, covariance=None) -> dict:
    item = {"stamp": float(stamp), "x": float(pose[0]), "y": float(pose[1]), "theta": float(pose[2])}
    if covariance is not None:
        item["covariance"] = [float(v) for v in np.ravel(covariance)]
    return item


def sim_batches(run: SimRun, per_batch: int = 10, prefix: str = "b") -> list[dict]:
    """The run as batches of ``per_batch`` scans, each with the odometry at its scans' stamps."""
    batches = []
    for k, start in enumerate(range(0, len(run.scans), per_batch)):
        idx = range(start, min(start + per_batch, len(run.scans)))
        batches.append({
            "batch_id": f"{prefix}{k:04d}",
            "odometry": [odometry_json(run.stamps[i], run.odom_poses[i]) for i in idx],
            "scans": [scan_json(run.scans[i]) for i in idx],
        })
    return batches
