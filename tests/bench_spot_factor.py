"""Microbenchmark of the spot factors: time per error and per linearisation (Python CustomFactors).

    .venv/bin/python tests/bench_spot_factor.py
Compared with GTSAM's C++ BetweenFactorPose2 on the same values.
"""
from __future__ import annotations

import math
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from cairn.bench.spots import ROOM_WALLS, SIGMA_PX, SIGMA_RANGE_M, first_wall, seed_rig
from cairn.frontends.spots import SpotMeasurement, measure, triangulate, wall_lines
from cairn.graph.spot_factors import FactorTimer, spot_factor, spot_noise, spot_on_line_factor, spot_on_wall_factor, spot_wall_noise

N = 20000


def _per_call_us(fn, n: int = N) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - t0) / n


def main() -> None:
    rig, lines = seed_rig(), wall_lines(ROOM_WALLS)
    pose = np.array([0.2, 0.3, math.radians(45.0)])
    wall_index, _ = first_wall(pose, rig, "laser0", lines)
    wall = lines[wall_index]
    spot = SpotMeasurement("laser0", *measure(pose, rig, "laser0", wall))
    point = triangulate(rig, "laser0", spot.u_px, spot.v_px, SIGMA_PX, spot.range_m, SIGMA_RANGE_M)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2(0.21, 0.31, math.radians(45.5)))
    values.insert(X(1), gtsam.Pose2(0.25, 0.35, math.radians(48.0)))
    values.insert(L(0), wall + [0.01, 0.002])
    timer = FactorTimer()
    factors = {
        "spot (u, v, l) CustomFactor": spot_factor(X(0), rig, spot, wall, spot_noise(SIGMA_PX, SIGMA_RANGE_M), timer),
        "spot-on-wall CustomFactor": spot_on_wall_factor(X(0), point, wall, spot_wall_noise(point, pose, wall)),
        "spot-on-line CustomFactor": spot_on_line_factor(X(0), L(0), point, spot_wall_noise(point, pose, wall)),
        "BetweenFactorPose2": gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(0.05, 0.0, 0.05),
                                                       gtsam.noiseModel.Diagonal.Sigmas(np.array([0.002, 0.002, 0.01]))),
    }
    for name, factor in factors.items():
        print(f"{name:<28} error {_per_call_us(lambda: factor.error(values)):7.2f} us  "
              f"linearize {_per_call_us(lambda: factor.linearize(values)):7.2f} us")
    print(f"(u, v, l) evaluate inside the factor: {1e6 * timer.seconds / timer.calls:.2f} us per call "
          f"over {timer.calls} calls")


if __name__ == "__main__":
    main()
