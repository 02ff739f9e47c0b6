"""Loading every compiled kernel, the frontends' and the graph's, before a measurement needs one
(see ``cairn.frontends.kernels``): a service at start-up, a benchmark before its clock starts."""
from __future__ import annotations

import time

import numpy as np

from cairn.frontends import kernels as frontend_kernels
from cairn.graph.local_matching import inverse_psd
from cairn.graph.loop_outliers import fold_chain


def load_kernels() -> float:
    """Compile or load every kernel once; returns the seconds it took."""
    t0 = time.perf_counter()
    frontend_kernels.load_kernels()
    cov = np.diag([0.01, 0.01, 0.001])
    inverse_psd(cov)
    fold_chain(np.tile([0.1, 0.0, 0.01], (3, 1)), np.stack([cov] * 3))
    return time.perf_counter() - t0
