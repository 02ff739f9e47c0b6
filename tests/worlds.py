"""Synthetic worlds and scans shared by the estimation-core tests (built on cairn.bench.sim)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from cairn.bench.sim import SimRun, l_shaped_floor, ring_corridor, simulate_run, simulate_scan
from cairn.frontends.pose2d import compose, invert

# Room A of the L-shaped floor (x 0-6, y 2-8), seen through its two doorways:
# walls on every side but no symmetry a matcher could confuse.
ROOM_WALLS = l_shaped_floor().walls
ROOM_LASER = np.array([3.0, 5.0, 0.4])          # laser pose in the map frame, m / rad

# A straight corridor 2 m wide, far longer than the laser's 30 m reach
CORRIDOR_WALLS = np.array([[-100.0, 0.0, 100.0, 0.0], [100.0, 2.0, -100.0, 2.0]])
SINGLE_WALL = np.array([[-100.0, 0.0, 100.0, 0.0]])
CORRIDOR_LASER = np.array([0.0, 1.0, 0.5])       # heading 0.5 rad off the corridor axis

FULL_CIRCLE = dict(n_beams=720, fov_rad=2 * np.pi)  # a 0.5-degree 360-degree laser
DEFAULT_INCREMENT_RAD = np.pi / 180                 # simulate_scan's default: 180 beams over 180 degrees


def scan_points(walls: np.ndarray, laser2map, rng: np.random.Generator, **scan_options) -> np.ndarray:
    """Returned beams (n, 2), laser frame, m, of a simulated scan from ``laser2map`` (3,)."""
    return simulate_scan(walls, laser2map, 0.0, rng, **scan_options).points()


def scan_pair(walls: np.ndarray, ref2map, ref2src, rng: np.random.Generator, **scan_options):
    """Points (laser frame) of a reference scan at ``ref2map`` and of a source scan displaced by ``ref2src``."""
    ref = scan_points(walls, ref2map, rng, **scan_options)
    src = scan_points(walls, compose(ref2map, ref2src), rng, **scan_options)
    return ref, src


def ring_laps(seed: int = 2, n_scans: int = 266) -> SimRun:
    """198 m (1.3 laps) round the 50 x 30 m ring corridor at medium noise, a scan every 0.8 m.

    Seed 2's odometry ends 5.6 m out (ATE); its corridors are bare walls but for door frames.
    """
    return simulate_run(ring_corridor(), n_scans, np.random.default_rng(seed), "medium",
                        scan_period_s=1.6, turn_rate_rad_s=0.3, max_range_m=30.0)


@lru_cache(maxsize=None)
def settled_ring(corridor_constraints: bool = True, corridor_searches: bool = True, seed: int = 2,
                 n_scans: int = 266, lines: bool = False):
    """``ring_laps(seed)`` (its first ``n_scans``) through a pipeline, defaults but
    ``refinement.corridor_constraints``, ``loop_closure.corridor_searches`` and ``lines.enabled`` (off:
    the walls as landmarks would hold the corridors on their own), then settled: (run, pipeline, ATE
    before settling). Cached: the tests that share it only read it."""
    from cairn.clients.evaluate import aligned_ate_rmse
    from cairn.graph.config import SessionConfig
    from cairn.graph.pipeline import SlamPipeline

    run = ring_laps(seed, n_scans)
    pipeline = SlamPipeline(SessionConfig(refinement={"corridor_constraints": corridor_constraints},
                                          loop_closure={"corridor_searches": corridor_searches},
                                          lines={"enabled": lines}))
    feed_run(pipeline, run)
    before = aligned_ate_rmse(run.true_poses, pipeline.snapshot().poses)
    pipeline.settle()
    return run, pipeline, before


def align_to_first(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``estimate`` (n, 3) moved rigidly so its first pose coincides with ``truth[0]``."""
    correction = compose(truth[0], invert(estimate[0]))
    return compose(np.broadcast_to(correction, estimate.shape), estimate)


def position_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance (n,) m between corresponding positions after aligning the first poses."""
    aligned = align_to_first(estimate, truth)
    return np.hypot(*(aligned[:, :2] - truth[:, :2]).T)


def feed_run(pipeline, run: SimRun, odometry_lead: int = 0) -> None:
    """Feed a simulated run's odometry and scans in stamp order.

    ``odometry_lead`` k > 0 sends each odometry message k scans ahead of the
    scan with the same stamp; k < 0 sends it k scans behind (scans wait).
    """
    n = len(run.scans)
    events = [(i + (0.5 if odometry_lead < 0 else 0.0) - odometry_lead, 0, i) for i in range(n)]
    events += [(i + 0.25, 1, i) for i in range(n)]
    for _, kind, i in sorted(events):
        if kind == 0:
            pipeline.add_odometry(float(run.stamps[i]), run.odom_poses[i])
        else:
            pipeline.add_scan(run.scans[i])
