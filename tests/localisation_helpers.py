"""Simulated floor plans rendered as stored maps, and drives through them, for the localisation tests."""
from __future__ import annotations

import math

import numpy as np

from cairn.bench.sim import simulate_scan
from cairn.graph.occupancy import OccupancyGrid
from cairn.graph.render import render_map_yaml, render_pgm

RESOLUTION_M = 0.05


def floor_grid(walls: np.ndarray, resolution_m: float = RESOLUTION_M, margin_m: float = 1.0) -> OccupancyGrid:
    """The floor plan's walls (s, 4) as occupied cells, everything else free (a surveyed map)."""
    walls = np.asarray(walls, float)
    pts = np.concatenate([np.linspace(w[:2], w[2:], int(np.hypot(*(w[2:] - w[:2])) / (resolution_m / 5)) + 2)
                          for w in walls])
    origin = np.floor((pts.min(axis=0) - margin_m) / resolution_m) * resolution_m
    shape = np.ceil((pts.max(axis=0) + margin_m - origin) / resolution_m).astype(int)[::-1]
    log_odds = np.full(tuple(shape), -4.0, np.float32)
    cells = np.floor((pts - origin) / resolution_m).astype(int)
    log_odds[cells[:, 1], cells[:, 0]] = 4.0
    return OccupancyGrid(log_odds, origin, resolution_m)


def floor_map_files(walls: np.ndarray) -> tuple[bytes, str]:
    """(PGM bytes, YAML text) of the floor plan: what a robot's map_server would load."""
    grid = floor_grid(walls)
    return render_pgm(grid), render_map_yaml(grid, "map.pgm")


def panoramic_scans(walls, laser_poses, stamps, rng, n_beams: int = 360, range_sigma_m: float = 0.01):
    """360° scans (n_beams over 2π) from each laser pose."""
    return [simulate_scan(walls, p, t, rng, n_beams=n_beams, fov_rad=2 * math.pi,
                          range_sigma_m=range_sigma_m) for p, t in zip(laser_poses, stamps)]


def position_rmse(poses: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(poses)[:, :2] - truth[:, :2]) ** 2, axis=1))))
