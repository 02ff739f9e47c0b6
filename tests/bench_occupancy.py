"""Benchmark of graph.occupancy.build_occupancy_grid (not collected by pytest).

    .venv/bin/python tests/bench_occupancy.py [--scans 900] [--beams 180] [--repeat 3]

Two workloads at 0.05 m: "uniform" ranges drawn in [0.5, 30] m (mean 15 m, a
worst case far longer than indoor beams), and a simulated building from
cairn.bench.sim (real indoor range statistics).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cairn.graph.config import MapConfig  # noqa: E402
from cairn.graph.occupancy import build_occupancy_grid  # noqa: E402


def uniform_workload(n_scans: int, n_beams: int, rng: np.random.Generator):
    """Poses in a 40 m square, beams over 180 deg with ranges uniform in [0.5, 30] m."""
    poses = np.column_stack([rng.uniform(0, 40, n_scans), rng.uniform(0, 40, n_scans),
                             rng.uniform(-np.pi, np.pi, n_scans)])
    angles = -np.pi / 2 + np.arange(n_beams) * np.pi / n_beams
    points = []
    for _ in range(n_scans):
        r = rng.uniform(0.5, 30.0, n_beams)
        points.append(np.column_stack([r * np.cos(angles), r * np.sin(angles)]))
    return poses, points


def sim_workload(n_scans: int, n_beams: int, rng: np.random.Generator):
    from cairn.bench.sim import rooms_floorplan, simulate_run
    from cairn.frontends.pose2d import compose
    run = simulate_run(rooms_floorplan(rng), n_scans, rng, "none", n_beams=n_beams)
    laser = compose(run.true_poses, np.broadcast_to(run.base2laser, run.true_poses.shape))
    return laser, [s.points() for s in run.scans]


def time_build(poses, points, cfg: MapConfig, repeat: int) -> tuple[float, tuple[int, int]]:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        grid = build_occupancy_grid(poses, points, cfg.resolution_m, cfg)
        best = min(best, time.perf_counter() - t0)
    return best, grid.shape


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=900)
    parser.add_argument("--beams", type=int, default=180)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    cfg = MapConfig(resolution_m=0.05, max_range_m=30.0)
    for name, make in [("uniform 0.5-30 m", uniform_workload), ("simulated building", sim_workload)]:
        poses, points = make(args.scans, args.beams, np.random.default_rng(0))
        mean_range = np.mean([np.hypot(*p.T).mean() for p in points if len(p)])
        seconds, shape = time_build(poses, points, cfg, args.repeat)
        print(f"{name:20s} {args.scans} scans x {args.beams} beams, mean range {mean_range:5.1f} m, "
              f"grid {shape[0]}x{shape[1]} @ {cfg.resolution_m} m: {seconds:.3f} s (best of {args.repeat})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
