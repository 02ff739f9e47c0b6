"""Pose alignment to a line map: global fitness (seed 000 eq. 16) minimised by PSO (eqs. 17-18).

A scan's segments (sensor frame) are associated with map lines; for a candidate
sensor pose (x, y, θ) in the map frame, the fitness is the sum over associated
pairs of the distances of the segment's two endpoints, carried into the map by
the pose, from the map line (eq. 16). A particle swarm searches a box around an
initial guess; :func:`local_align` minimises the same fitness with a local method
(scipy) for comparison, as seed 000 Fig. 6 does.

    problem = AlignmentProblem.from_association(segments, line_map.landmarks, ids)
    result = pso_align(problem, guess, np.random.default_rng(0))
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import Enum
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy.optimize import minimize

from cairn.frontends.errors import FrontendError
from cairn.frontends.pose2d import wrap_angle


@dataclass(frozen=True)
class AlignmentProblem:
    """Associated pairs: segment endpoints (k, 2, 2) in the sensor frame, m, and map lines (k, 2) as (ρ m, α rad)."""

    endpoints: np.ndarray
    lines: np.ndarray

    def __post_init__(self):
        e, ln = np.asarray(self.endpoints, float), np.asarray(self.lines, float)
        if e.ndim != 3 or e.shape[1:] != (2, 2):
            raise FrontendError(f"endpoints must be (k, 2, 2), got shape {e.shape}")
        if ln.shape != (e.shape[0], 2):
            raise FrontendError(f"lines must be ({e.shape[0]}, 2) like the endpoints, got shape {ln.shape}")
        object.__setattr__(self, "endpoints", e)
        object.__setattr__(self, "lines", ln)

    @classmethod
    def from_association(cls, segments: Sequence, landmarks: Sequence,
                         association: Mapping[int, int]) -> AlignmentProblem:
        """From sensor-frame segments, map landmarks (anything with ``id``, ``rho``, ``alpha``) and {segment: id}."""
        by_id = {lm.id: lm for lm in landmarks}
        pairs = [(segments[j], by_id[i]) for j, i in sorted(association.items()) if i in by_id]
        return cls(np.array([s.endpoints for s, _ in pairs]).reshape(-1, 2, 2),
                   np.array([(lm.rho, lm.alpha) for _, lm in pairs]).reshape(-1, 2))

    def __len__(self) -> int:
        return self.lines.shape[0]

    def fitness(self, poses: np.ndarray) -> np.ndarray:
        """Eq. (16) at poses (p, 3) or (3,), map frame; returns (p,) or a scalar, m.

        With the line a x + b y + c = 0 as (cos α, sin α, -ρ), sqrt(a² + b²) = 1 and each
        term is |n · (R(θ) e + t) - ρ| for both endpoints e.
        """
        q = np.asarray(poses, float)
        single = q.ndim == 1
        q = q.reshape(-1, 3)
        c, s = np.cos(q[:, 2]), np.sin(q[:, 2])                   # (p,)
        ex, ey = self.endpoints[..., 0], self.endpoints[..., 1]   # (k, 2)
        # Endpoints in the map frame, (p, k, 2)
        mx = q[:, 0, None, None] + c[:, None, None] * ex - s[:, None, None] * ey
        my = q[:, 1, None, None] + s[:, None, None] * ex + c[:, None, None] * ey
        nx, ny, rho = np.cos(self.lines[:, 1]), np.sin(self.lines[:, 1]), self.lines[:, 0]
        dist = np.abs(nx[None, :, None] * mx + ny[None, :, None] * my - rho[None, :, None])
        total = dist.sum(axis=(1, 2))
        return float(total[0]) if single else total


@dataclass(frozen=True)
class PsoParams:
    """Swarm settings (seed 000 eqs. 17-18, Shi & Eberhart's decreasing inertia).

    search_halfwidth  (x m, y m, θ rad) of the box searched around the initial guess
    v_max_fraction    speed clamp per dimension, as a fraction of the box width
    patience          stop after this many iterations without a gBest gain over ``tolerance``
    """

    n_particles: int = 20
    max_iterations: int = 150
    inertia_start: float = 0.9
    inertia_end: float = 0.4
    c1: float = 1.5
    c2: float = 1.5
    v_max_fraction: float = 0.2
    search_halfwidth: tuple[float, float, float] = (0.5, 0.5, math.radians(20.0))
    tolerance: float = 1e-6
    patience: int = 25


@dataclass(frozen=True)
class AlignResult:
    """A minimiser's answer: pose (3,) map frame, its fitness (m), fitness evaluations, iterations, wall time (s)."""

    pose: np.ndarray
    fitness: float
    evaluations: int
    iterations: int
    time_s: float


def pso_minimise(fitness: Callable[[np.ndarray], np.ndarray], lower: np.ndarray, upper: np.ndarray,
                 rng: np.random.Generator, params: PsoParams = PsoParams(),
                 seed_position: np.ndarray | None = None) -> tuple[np.ndarray, float, int, int]:
    """Minimise a vectorised fitness (p, d) -> (p,) over the box [lower, upper] with a particle swarm.

    Returns (gBest, its fitness, evaluations, iterations). ``seed_position`` (d,) starts one particle.
    """
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    width = upper - lower
    n, d = params.n_particles, lower.size
    x = lower + rng.random((n, d)) * width
    if seed_position is not None:
        x[0] = np.clip(seed_position, lower, upper)
    v_max = params.v_max_fraction * width
    v = (rng.random((n, d)) * 2.0 - 1.0) * v_max
    f = fitness(x)
    p_best, p_best_f = x.copy(), f.copy()
    g = int(p_best_f.argmin())
    g_best, g_best_f = p_best[g].copy(), float(p_best_f[g])
    evaluations, stale, it = n, 0, 0
    for it in range(1, params.max_iterations + 1):
        w = params.inertia_start + (params.inertia_end - params.inertia_start) * (it - 1) / max(
            params.max_iterations - 1, 1)
        # Velocity, seed 000 eq. (17): inertia, cognitive (pBest) and social (gBest) terms, clamped
        r1, r2 = rng.random((n, d)), rng.random((n, d))
        v = w * v + params.c1 * r1 * (p_best - x) + params.c2 * r2 * (g_best - x)
        v = np.clip(v, -v_max, v_max)
        # Position, eq. (18), kept in the box (a particle at a wall loses that speed component)
        x = x + v
        out = (x < lower) | (x > upper)
        x = np.clip(x, lower, upper)
        v[out] = 0.0
        f = fitness(x)
        evaluations += n
        better = f < p_best_f
        p_best[better], p_best_f[better] = x[better], f[better]
        g = int(p_best_f.argmin())
        if p_best_f[g] < g_best_f - params.tolerance:
            stale = 0
        else:
            stale += 1
        if p_best_f[g] < g_best_f:
            g_best, g_best_f = p_best[g].copy(), float(p_best_f[g])
        if stale >= params.patience:
            break
    return g_best, g_best_f, evaluations, it


def pso_align(problem: AlignmentProblem, initial_pose, rng: np.random.Generator,
              params: PsoParams = PsoParams()) -> AlignResult:
    """The sensor pose (map frame) minimising eq. (16), searched by PSO around ``initial_pose`` (3,)."""
    start = time.perf_counter()
    guess = np.asarray(initial_pose, float)
    half = np.asarray(params.search_halfwidth, float)
    pose, value, evaluations, iterations = pso_minimise(problem.fitness, guess - half, guess + half, rng,
                                                        params, seed_position=guess)
    pose = np.array([pose[0], pose[1], float(wrap_angle(pose[2]))])
    return AlignResult(pose, value, evaluations, iterations, time.perf_counter() - start)


class LocalMethod(str, Enum):
    """scipy.optimize.minimize methods for :func:`local_align`."""

    nelder_mead = "Nelder-Mead"
    bfgs = "BFGS"
    powell = "Powell"


def local_align(problem: AlignmentProblem, initial_pose, method: LocalMethod = LocalMethod.nelder_mead,
                step: tuple[float, float, float] = (0.1, 0.1, math.radians(5.0)),
                max_evaluations: int = 3000) -> AlignResult:
    """The same fitness minimised from ``initial_pose`` by a local method (scipy.optimize.minimize).

    Nelder-Mead's first simplex spans ``step`` (x m, y m, θ rad) from the guess, not scipy's
    5 % of each coordinate, which would make the search depend on where the map's origin is.
    """
    start = time.perf_counter()
    guess = np.asarray(initial_pose, float)
    method = LocalMethod(method)
    options: dict = {"maxiter": max_evaluations}
    if method is LocalMethod.nelder_mead:
        simplex = np.vstack([guess, guess + np.diag(np.asarray(step, float))])
        options.update(initial_simplex=simplex, maxfev=max_evaluations, xatol=1e-5, fatol=1e-7)
    elif method is LocalMethod.powell:
        options.update(maxfev=max_evaluations, xtol=1e-5, ftol=1e-7)
    res = minimize(problem.fitness, guess, method=method.value, options=options)
    pose = np.array([res.x[0], res.x[1], float(wrap_angle(res.x[2]))])
    return AlignResult(pose, float(res.fun), int(res.nfev), int(res.get("nit", 0)),
                       time.perf_counter() - start)


__all__ = ["AlignResult", "AlignmentProblem", "LocalMethod", "PsoParams", "local_align", "pso_align",
           "pso_minimise"]
