"""``cairn bench corridors``: laps of the simulator's bare ring corridor, ATE per drive, noise level and seed.

A building type neither shared log covers: a 50 × 30 m corridor round a closed block
(:func:`clients.sim.ring_corridor`), plain walls with door frames the only features along it,
a scan every 0.8 m, odometry drifting as ``noisy_odometry.py``'s levels do. Two drives: 1.3 laps
(266 scans, 198 m; the robot turns a corner after coming back) and 1.2 laps (228 scans, 182 m;
back in its first corridor, it never reaches a corner again). Each run goes through a fresh
pipeline with the given config, settles as a server does when the session goes idle, and is
scored against the simulator's truth (SE(2)-aligned ATE, the same measure as ``score.py``).
"""
from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

DRIVES = {"1.3": 266, "1.2": 228}     # laps -> scans


def ring_run(laps: str, level: str, seed: int):
    """The simulated drive (``clients.sim.SimRun``): ``DRIVES[laps]`` scans round the ring."""
    from clients.sim import ring_corridor, simulate_run

    return simulate_run(ring_corridor(), DRIVES[laps], np.random.default_rng(seed), level,
                        scan_period_s=1.6, turn_rate_rad_s=0.3, max_range_m=30.0)


def corridor_case(laps: str, level: str, seed: int, config: dict[str, Any] | None = None) -> dict[str, Any]:
    """One run: its ATE before and after settling, the odometry's, loop closures, wall time."""
    # Imported here: gtsam loads only for this command
    from clients.evaluate import aligned_ate_rmse
    from graph.config import SessionConfig
    from graph.pipeline import SlamPipeline

    run = ring_run(laps, level, seed)
    t0 = time.perf_counter()
    pipeline = SlamPipeline(SessionConfig.model_validate(dict(config or {})))
    for i, scan in enumerate(run.scans):
        pipeline.add_odometry(float(run.stamps[i]), run.odom_poses[i])
        pipeline.add_scan(scan)
    before = aligned_ate_rmse(run.true_poses, pipeline.snapshot().poses)
    pipeline.settle()
    wall_s = time.perf_counter() - t0
    loops = pipeline.status()["loop_closures"]
    return {"laps": laps, "level": level, "seed": seed,
            "ate_m": aligned_ate_rmse(run.true_poses, pipeline.snapshot().poses), "before_settle_m": before,
            "odometry_ate_m": aligned_ate_rmse(run.true_poses, run.odom_poses),
            "loops_accepted": loops["accepted"], "corridor_searches": loops["ill_conditioned"], "wall_s": wall_s}


def bench_corridors(drives=("1.3", "1.2"), levels=("medium", "high"), seeds=(1, 2, 3, 4),
                    config: dict[str, Any] | None = None,
                    emit: Callable[[str], None] = print) -> dict[str, Any]:
    """Every drive × level × seed; a row per run, then the mean ATE per drive and level."""
    emit(f"{'laps':>4} {'level':<7} {'seed':>4} {'ate m':>7} {'before':>7} {'odom m':>7} {'loops':>5} "
         f"{'corr.':>5} {'wall s':>6}")
    rows = []
    for laps in drives:
        for level in levels:
            for seed in seeds:
                r = corridor_case(laps, level, seed, config)
                rows.append(r)
                emit(f"{laps:>4} {level:<7} {seed:>4} {r['ate_m']:7.3f} {r['before_settle_m']:7.3f} "
                     f"{r['odometry_ate_m']:7.2f} {r['loops_accepted']:5d} {r['corridor_searches']:5d} "
                     f"{r['wall_s']:6.1f}")
    summary = {}
    for laps in drives:
        for level in levels:
            ates = [r["ate_m"] for r in rows if r["laps"] == laps and r["level"] == level]
            summary[f"{laps}/{level}"] = {"mean_ate_m": float(np.mean(ates)), "max_ate_m": float(np.max(ates))}
            emit(f"{laps} laps {level}: mean ATE {np.mean(ates):.3f} m, max {np.max(ates):.3f} m over {len(ates)}")
    return {"runs": rows, "summary": summary}


__all__ = ["DRIVES", "bench_corridors", "corridor_case", "ring_run"]
