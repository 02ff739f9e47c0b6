"""Warming a process up before its first session: the compiled kernels, and one small simulated
session through the whole pipeline.

Loading the kernels (:mod:`cairn.graph.kernels`) is not all a first session would pay for: its
first iSAM2 update, batch optimisation, loop verification and map refinement page in GTSAM's
and the kernels' machine code and set up the allocators' pools (about 11 MiB on Linux, paid
once per process). A service warms up at start-up, so that those are the idle server's, as the
imports are, and its first session neither waits for them nor counts them; a benchmark warms up
before its clock starts. The heap the warm-up session freed is handed back to the system (glibc's
``malloc_trim``), so what is left is what stays paged in.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import math
import time

import numpy as np

from cairn.frontends.pose2d import between, compose
from cairn.frontends.raycast import SegmentMap, polygon_segments
from cairn.frontends.scan import LaserScan

log = logging.getLogger(__name__)

# One and a half laps of a square route in an 8 m room with a pillar, a scan every 0.2 m: keyframes,
# lines, loop closures, their retraction check, the map refinement and the map's rendering all run
# (about 0.4 s)
WARM_UP_SIDES = 6
_ROOM_M, _ROUTE_INSET_M, _STEP_M, _TURN_STEPS = 8.0, 2.0, 0.2, 6

_done: dict | None = None     # this process's warm-up, once done


def warm_up(sides: int = WARM_UP_SIDES) -> dict:
    """Load every compiled kernel, then map a simulated drive along ``sides`` sides of a square
    (:func:`warm_up_drive`) through a fresh pipeline (settled, its map rendered as a PNG) and drop
    it; once per process (a second call returns the first's figures).
    Returns {"kernels_s", "session_s", "keyframes", "loops"}."""
    global _done
    if _done is not None:
        return _done
    from cairn.graph.config import SessionConfig
    from cairn.graph.kernels import load_kernels
    from cairn.graph.occupancy import occupancy_from_snapshot
    from cairn.graph.pipeline import SlamPipeline
    from cairn.graph.render import render_png

    kernels_s = load_kernels()
    t0 = time.perf_counter()
    drive = warm_up_drive(sides)
    config = SessionConfig()
    pipeline = SlamPipeline(config)
    try:
        for stamp, odom, scan in drive:
            pipeline.add_odometry(stamp, odom)
            pipeline.add_scan(scan)
        pipeline.settle()
        snapshot = pipeline.snapshot()
        render_png(occupancy_from_snapshot(snapshot, config.map.resolution_m, config.map))
    finally:
        pipeline.close()
    status = snapshot.status
    del pipeline, drive, snapshot
    gc.collect()
    _trim_heap()
    out = {"kernels_s": round(kernels_s, 3), "session_s": round(time.perf_counter() - t0, 3),
           "keyframes": status["keyframes"], "loops": status["loop_closures"]["accepted"]}
    log.info("warmed up", extra=out)
    _done = out
    return out


def warm_up_drive(sides: int = WARM_UP_SIDES, seed: int = 0) -> list[tuple[float, np.ndarray, LaserScan]]:
    """(stamp s, odometry pose (3,), scan) of a drive along ``sides`` sides of a 4 m square route
    (round and on) inside an 8 m room with a 1 m pillar in its middle: straight steps of 0.2 m,
    turns on the spot at the corners, a 360° laser of 180 beams (1 cm range noise) and odometry
    2 % long with a slow heading drift."""
    rng = np.random.default_rng(seed)
    lo, hi = _ROUTE_INSET_M, _ROOM_M - _ROUTE_INSET_M
    corners = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    poses = []
    for c in range(sides):
        a, b = corners[c % 4], corners[(c + 1) % 4]
        heading = math.atan2(b[1] - a[1], b[0] - a[0])
        steps = int(round(np.hypot(*(b - a)) / _STEP_M))
        poses += [(*(a + (b - a) * i / steps), heading) for i in range(steps)]
        poses += [(*b, heading + 0.5 * math.pi * i / _TURN_STEPS) for i in range(_TURN_STEPS)]
    truth = np.array(poses)
    mid = 0.5 * _ROOM_M
    room = SegmentMap(np.vstack([polygon_segments([[0, 0], [_ROOM_M, 0], [_ROOM_M, _ROOM_M], [0, _ROOM_M]]),
                                 polygon_segments([[mid - 0.5, mid - 0.5], [mid + 0.5, mid - 0.5],
                                                   [mid + 0.5, mid + 0.5], [mid - 0.5, mid + 0.5]])]))
    angles = np.linspace(-math.pi, math.pi, 180, endpoint=False)
    ranges = room.cast(truth, angles, 20.0).ranges + rng.normal(0.0, 0.01, (len(truth), angles.size))
    odom = [truth[0]]
    for i in range(1, len(truth)):
        step = between(truth[i - 1], truth[i])
        odom.append(compose(odom[-1], step * np.array([1.02, 1.02, 1.0]) + np.array([0.0, 0.0, 0.002])))
    stamps = 0.2 * np.arange(len(truth))
    return [(float(t), o, LaserScan(float(t), float(angles[0]), float(angles[1] - angles[0]), 0.1, 20.0, r))
            for t, o, r in zip(stamps, odom, ranges)]


def _trim_heap() -> None:
    """Hand the heap's free pages back to the system, where the C library can (glibc)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):   # not glibc: nothing to hand back this way
        return
    trim(0)
