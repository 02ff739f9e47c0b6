"""Microbenchmark of the pose–line factor: time per error and per linearisation.

    .venv/bin/python tests/bench_line_factor.py
The factor is GTSAM's C++ BetweenFactorPose2 (graph.line_factors); the Python measurement model it
carries (``line_error``) and a relative-pose BetweenFactorPose2 are timed beside it.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from cairn.graph.line_factors import landmark_pose, line_error, landmark_line, pose_line_factor

N = 20000


def _per_call_us(fn, n: int = N) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - t0) / n


def main() -> None:
    pose, base2laser, measured = np.array([1.0, 2.0, 0.5]), np.array([0.1, 0.0, 0.0]), np.array([3.0, 0.3])
    landmark = landmark_pose(pose, base2laser, measured).retract(np.array([2.0, 0.01, 0.002]))
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2(*pose))
    values.insert(X(1), gtsam.Pose2(1.5, 2.0, 0.6))
    values.insert(L(0), landmark)
    line = pose_line_factor(X(0), L(0), measured, np.diag([1e-4, 1e-4]), base2laser, pose, landmark)
    between = gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(0.5, 0.0, 0.1),
                                       gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.01])))
    rho_alpha = landmark_line(landmark)
    print(f"pose-line factor        error {_per_call_us(lambda: line.error(values)):7.2f} us  "
          f"linearize {_per_call_us(lambda: line.linearize(values)):7.2f} us")
    print(f"BetweenFactorPose2      error {_per_call_us(lambda: between.error(values)):7.2f} us  "
          f"linearize {_per_call_us(lambda: between.linearize(values)):7.2f} us")
    print(f"line_error (Python)     error {_per_call_us(lambda: line_error(pose, base2laser, rho_alpha, measured)):7.2f} us")


if __name__ == "__main__":
    main()
