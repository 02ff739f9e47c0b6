"""Microbenchmark of the pose–line factor: time per error and per linearisation (Python CustomFactor).

    .venv/bin/python tests/bench_line_factor.py
Compared with GTSAM's C++ BetweenFactorPose2 on the same values.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from graph.line_factors import landmark_from_observation, measurement_noise, pose_line_factor

N = 20000


def _per_call_us(fn, n: int = N) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - t0) / n


def main() -> None:
    pose, base2laser, measured = np.array([1.0, 2.0, 0.5]), np.array([0.1, 0.0, 0.0]), np.array([3.0, 0.3])
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2(*pose))
    values.insert(X(1), gtsam.Pose2(1.5, 2.0, 0.6))
    values.insert(L(0), landmark_from_observation(pose, base2laser, measured) + [0.01, 0.002])
    line = pose_line_factor(X(0), L(0), measured, base2laser, measurement_noise(np.diag([1e-4, 1e-4])))
    between = gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(0.5, 0.0, 0.1),
                                       gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.01])))
    print(f"pose-line CustomFactor  error {_per_call_us(lambda: line.error(values)):7.2f} us  "
          f"linearize {_per_call_us(lambda: line.linearize(values)):7.2f} us")
    print(f"BetweenFactorPose2      error {_per_call_us(lambda: between.error(values)):7.2f} us  "
          f"linearize {_per_call_us(lambda: between.linearize(values)):7.2f} us")


if __name__ == "__main__":
    main()
