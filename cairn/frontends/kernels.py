"""Loading the compiled (numba) kernels before the first measurement needs them.

Each kernel is compiled on its first call and cached on disk (``__pycache__``), so a fresh
install compiles for a minute once, and every later process loads them in about a second. A
service calls :func:`load_kernels` at start-up, so that no session's first scans wait for it;
benchmarks call it before their clocks start.
"""
from __future__ import annotations

import logging
import time

import numpy as np

log = logging.getLogger(__name__)


def load_kernels() -> float:
    """Run every compiled frontend kernel once on a small synthetic scan; returns the seconds it took
    (``cairn.graph.kernels.load_kernels`` adds the graph's)."""
    from cairn.frontends.correlative import build_likelihood_grid, coarse_grid, search
    from cairn.frontends.fusion import covariance_intersection
    from cairn.frontends.icp import match
    from cairn.frontends.lines import extract_segments, fit_line, line_covariance, normalise_line
    from cairn.frontends.point_grid import PointGrid
    from cairn.frontends.raycast import GridMap
    from cairn.frontends.submap import assemble_reference, merged_reference, orient_scan

    log.info("loading compiled kernels (the first start after an install compiles them, about a minute)")
    t0 = time.perf_counter()
    # A 4 x 3 m room seen from inside, 181 beams over 360°
    angles = np.linspace(-np.pi, np.pi, 181)
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        ranges = np.minimum(np.where(c != 0, 2.0 / np.abs(c), np.inf), np.where(s != 0, 1.5 / np.abs(s), np.inf))
    points = np.column_stack([ranges * c, ranges * s])
    scan = orient_scan(points, angles[1] - angles[0], np.zeros(3), 0.05)
    reference = assemble_reference(np.zeros((2, 3)), [scan, scan], 0.025)
    match(scan.points, reference, np.array([0.02, -0.01, 0.01]))
    PointGrid.build(points).query(points, 0.1)
    grid = build_likelihood_grid(reference.points, 0.05, 0.05, 1.0)
    search(scan.points, grid, np.zeros(3), 0.2, 0.05)
    search(scan.points, grid, np.zeros(3), 0.2, 0.05, coarse=coarse_grid(grid, 4))
    merged_reference(reference.points, reference.normals, reference.planar, 0.05)
    extract_segments(points, ranges, angles[1] - angles[0])
    rho, alpha = fit_line(points[:20])
    normalise_line(-rho, alpha)
    line_covariance(points[:20], rho, alpha, 0.01)
    info = np.diag([100.0, 100.0, 1000.0])
    covariance_intersection(np.zeros(3), info, np.full(3, 0.01), 0.5 * info)
    walls = np.ones((20, 20), bool)
    walls[1:-1, 1:-1] = False
    GridMap(walls, np.zeros(2), 0.1).cast(np.array([1.0, 1.0, 0.0]), angles, 5.0)
    seconds = time.perf_counter() - t0
    log.info("compiled kernels loaded", extra={"seconds": round(seconds, 3)})
    return seconds
