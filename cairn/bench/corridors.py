"""``cairn bench corridors``: drives round the simulator's bare corridors, ATE per drive, noise level and seed.

A building type neither shared log covers: long corridors of plain walls, door frames the only
features along them (:func:`cairn.bench.sim.ring_corridor`, a corridor round a closed block, and
:func:`cairn.bench.sim.dead_end_corridor`), a scan every 0.8 m, odometry drifting as
``noisy_odometry.py``'s levels do. Drives:

- ``1.3``: 1.3 laps of a 50 × 30 m ring (266 scans, 198 m); the robot turns a corner after coming back;
- ``1.2``: 1.2 laps of it (228 scans, 182 m); back in its first corridor, it never reaches a corner again;
- ``narrow-1.3`` and ``narrow-2.2``: 1.3 and 2.2 laps of a 50 × 8 m ring (175 and 297 scans), whose
  two long corridors run parallel 6 m apart: a search across a corridor can land in the other one;
- ``dead-end``: twice out and back along a 70 m corridor closed at both ends, rooms off one side
  (:func:`cairn.bench.sim.dead_end_corridor`; 340 scans, 272 m): every revisit is in the corridor itself.

Each run goes through a fresh pipeline with the given config, settles as a server does when the
session goes idle, and is scored against the simulator's truth (SE(2)-aligned ATE, the same measure
as ``score.py``).
"""
from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

# drive -> (floor plan, scans); the rings are 50 m wide with 2 m corridors
DRIVES = {"1.3": ("ring", 266), "1.2": ("ring", 228), "narrow-1.3": ("narrow", 175), "narrow-2.2": ("narrow", 297),
          "dead-end": ("dead-end", 340)}


def drive_run(drive: str, level: str, seed: int):
    """The simulated drive (``cairn.bench.sim.SimRun``) of ``DRIVES[drive]``."""
    from cairn.bench.sim import dead_end_corridor, ring_corridor, simulate_run

    plan_name, n_scans = DRIVES[drive]
    plan = {"ring": lambda: ring_corridor(), "narrow": lambda: ring_corridor(height_m=8.0),
            "dead-end": lambda: dead_end_corridor()}[plan_name]()
    return simulate_run(plan, n_scans, np.random.default_rng(seed), level,
                        scan_period_s=1.6, turn_rate_rad_s=0.3, max_range_m=30.0)


def corridor_case(drive: str, level: str, seed: int, config: dict[str, Any] | None = None) -> dict[str, Any]:
    """One run: its ATE before and after settling, the odometry's, loop closures, wall time."""
    # Imported here: gtsam loads only for this command
    from cairn.clients.evaluate import aligned_ate_rmse
    from cairn.graph.config import SessionConfig
    from cairn.graph.pipeline import SlamPipeline

    run = drive_run(drive, level, seed)
    t0 = time.perf_counter()
    pipeline = SlamPipeline(SessionConfig.model_validate(dict(config or {})))
    for i, scan in enumerate(run.scans):
        pipeline.add_odometry(float(run.stamps[i]), run.odom_poses[i])
        pipeline.add_scan(scan)
    before = aligned_ate_rmse(run.true_poses, pipeline.snapshot().poses)
    pipeline.settle()
    wall_s = time.perf_counter() - t0
    loops = pipeline.status()["loop_closures"]
    return {"drive": drive, "level": level, "seed": seed,
            "ate_m": aligned_ate_rmse(run.true_poses, pipeline.snapshot().poses), "before_settle_m": before,
            "odometry_ate_m": aligned_ate_rmse(run.true_poses, run.odom_poses),
            "loops_accepted": loops["accepted"], "loops_retracted": loops["retracted"],
            "corridor_searches": loops["ill_conditioned"], "wall_s": wall_s}


def bench_corridors(drives=tuple(DRIVES), levels=("medium", "high"), seeds=(1, 2, 3, 4),
                    config: dict[str, Any] | None = None,
                    emit: Callable[[str], None] = print) -> dict[str, Any]:
    """Every drive × level × seed; a row per run, then the mean ATE per drive and level."""
    emit(f"{'drive':<10} {'level':<7} {'seed':>4} {'ate m':>7} {'before':>7} {'odom m':>7} {'loops':>5} "
         f"{'corr.':>5} {'wall s':>6}")
    rows = []
    for drive in drives:
        for level in levels:
            for seed in seeds:
                r = corridor_case(drive, level, seed, config)
                rows.append(r)
                emit(f"{drive:<10} {level:<7} {seed:>4} {r['ate_m']:7.3f} {r['before_settle_m']:7.3f} "
                     f"{r['odometry_ate_m']:7.2f} {r['loops_accepted']:5d} {r['corridor_searches']:5d} "
                     f"{r['wall_s']:6.1f}")
    summary = {}
    for drive in drives:
        for level in levels:
            ates = [r["ate_m"] for r in rows if r["drive"] == drive and r["level"] == level]
            summary[f"{drive}/{level}"] = {"mean_ate_m": float(np.mean(ates)), "max_ate_m": float(np.max(ates))}
            emit(f"{drive} {level}: mean ATE {np.mean(ates):.3f} m, max {np.max(ates):.3f} m over {len(ates)}")
    return {"runs": rows, "summary": summary}


__all__ = ["DRIVES", "bench_corridors", "corridor_case", "drive_run"]
