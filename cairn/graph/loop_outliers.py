"""Which loop closures the rest of a pose graph contradicts: GNC over the graph with its chains folded.

Graduated non-convexity (Yang et al. 2020) with the truncated-least-squares loss decides each
loop closure's weight while the prior, the sequential edges and other known constraints stay
Gaussian. Between two keyframes that any loop or known non-sequential constraint touches, the
keyframes in the middle are held only by the sequential edges, so the chain between them is
folded into one edge -- the composed measurement with its compounded covariance (seed 000
eqs. 9-11 in the Pose2 tangent) -- which changes no loop's residual to first order and leaves
GNC a graph of the touched keyframes only.

Also: the Mahalanobis residuals of relative-pose constraints at given poses, vectorised, so a
conflict check costs no factor evaluation through GTSAM.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numba import njit

from cairn.frontends.pose2d import between, compose


# GNC's control parameter grows by this factor per outer step (1.4 in Yang et al.): on the shared
# logs' 13 retraction looks 2 gives the same verdicts as 1.4 at four fifths of the cost
GNC_STEP = 2.0


@dataclass(frozen=True)
class Constraint:
    """Relative pose of keyframe j in keyframe i with its information (3, 3), Pose2 tangent at the measurement."""

    i: int
    j: int
    measurement: np.ndarray
    information: np.ndarray


def pose2_logmap(poses: np.ndarray) -> np.ndarray:
    """GTSAM's Pose2.Logmap of poses (m, 3): the tangent (v_x, v_y, ω) whose exponential they are."""
    p = np.asarray(poses, float).reshape(-1, 3)
    w = p[:, 2]
    c1, s = np.cos(w) - 1.0, np.sin(w)
    # R(π/2) (Rᵀ t - t), scaled by ω / det with det = (c - 1)² + s²
    ux = c1 * p[:, 0] + s * p[:, 1]                 # (Rᵀ t - t) x: c x + s y - x
    uy = -s * p[:, 0] + c1 * p[:, 1]                # (Rᵀ t - t) y: -s x + c y - y
    det = c1 * c1 + s * s
    small = np.abs(w) < 1e-10
    scale = np.where(small, 0.0, w / np.where(small, 1.0, det))
    vx = np.where(small, p[:, 0], -scale * uy)
    vy = np.where(small, p[:, 1], scale * ux)
    return np.column_stack([vx, vy, w])


def between_chi2(i: np.ndarray, j: np.ndarray, measurements: np.ndarray, information: np.ndarray,
                 poses: np.ndarray) -> np.ndarray:
    """(m,) squared Mahalanobis residual of relative-pose constraints at keyframe poses (n, 3): eᵀ Λ e with
    e = Logmap(z⁻¹ (x_i⁻¹ x_j)), as GTSAM's BetweenFactorPose2 defines its error. Keyframes i, j (m,),
    measurements (m, 3), information (m, 3, 3)."""
    e = pose2_logmap(between(measurements, between(poses[i], poses[j])))
    return np.einsum("mi,mij,mj->m", e, information, e)


def fold_chain(measurements: np.ndarray, covariances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One edge for a chain of relative poses (m, 3) with covariances (m, 3, 3) in the tangent at
    each measurement: the composed pose and its covariance at it (Σ ← Ad(z⁻¹) Σ Ad(z⁻¹)ᵀ + Σ_z)."""
    z, cov = np.empty((1, 3)), np.empty((1, 3, 3))
    _fold(np.ascontiguousarray(measurements, dtype=float), np.ascontiguousarray(covariances, dtype=float),
          np.array([0, measurements.shape[0]]), z, cov)
    return z[0], cov[0]


@njit(cache=True, nogil=True)
def _fold(steps, covs, bounds, out_z, out_cov):
    """Each run steps[bounds[s]:bounds[s + 1]] composed into out_z[s], its covariance into out_cov[s]."""
    ad = np.empty((3, 3))
    for seg in range(bounds.shape[0] - 1):
        a, b = bounds[seg], bounds[seg + 1]
        x, y, th = steps[a, 0], steps[a, 1], steps[a, 2]
        cov = covs[a].copy()
        for k in range(a + 1, b):
            zx, zy, zt = steps[k, 0], steps[k, 1], steps[k, 2]
            c, s = math.cos(zt), math.sin(zt)
            # Ad(z⁻¹) with z⁻¹ = (-Rᵀ t, -θ): [[c, s, y'], [-s, c, -x'], [0, 0, 1]]
            xi, yi = -(c * zx + s * zy), -(-s * zx + c * zy)
            ad[0, 0], ad[0, 1], ad[0, 2] = c, s, yi
            ad[1, 0], ad[1, 1], ad[1, 2] = -s, c, -xi
            ad[2, 0], ad[2, 1], ad[2, 2] = 0.0, 0.0, 1.0
            cov = ad @ cov @ ad.T + covs[k]
            ct, st = math.cos(th), math.sin(th)
            x, y = x + ct * zx - st * zy, y + st * zx + ct * zy
            th = (th + zt + math.pi) % (2.0 * math.pi) - math.pi
        out_z[seg, 0], out_z[seg, 1], out_z[seg, 2] = x, y, th
        out_cov[seg] = 0.5 * (cov + cov.T)


def _inverse_psd(m: np.ndarray) -> np.ndarray:
    """Inverse of symmetric PSD matrices (..., 3, 3), eigenvalues floored at 1e-12."""
    evals, evecs = np.linalg.eigh(0.5 * (m + np.swapaxes(m, -1, -2)))
    return (evecs / np.maximum(evals, 1e-12)[..., None, :]) @ np.swapaxes(evecs, -1, -2)


def loop_inliers(poses: np.ndarray, prior: tuple[np.ndarray, np.ndarray], known: list[Constraint],
                 loops: list[Constraint], inlier_chi2: float) -> tuple[np.ndarray, np.ndarray]:
    """GNC's verdict on each loop, and the poses it reached.

    poses (n, 3) the current estimate, the start; prior (pose (3,), sigmas (3,)) on keyframe 0;
    known: sequential edges (i, i + 1) and other known inliers (a keyframe made off an old one,
    graph.revisit, has its edge from that one instead); loops: the candidates. A loop whose residual at GNC's optimum stays beyond ``inlier_chi2`` (weight
    < 0.5) is an outlier. Returns (inlier (len(loops),) bool, poses (n, 3)): GNC's optimum at
    the keyframes it kept, the others carried along rigidly with the keyframe before them.
    """
    n = poses.shape[0]
    chain = {c.i: c for c in known if c.j == c.i + 1}
    other = [c for c in known if c.j != c.i + 1]
    touched = {0, n - 1}
    for c in other + loops:
        touched.update((c.i, c.j))
    # a keyframe made off an old one has no edge from the one before: a chain ends there
    gaps = [k for k in range(n - 1) if k not in chain]
    touched.update(gaps)
    touched.update(k + 1 for k in gaps)
    kept = sorted(touched)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*map(float, prior[0])),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.asarray(prior[1], float))))
    known_indices = [0]
    identity = Constraint(0, 1, np.zeros(3), np.eye(3))     # stands in for a missing link; never folded
    links = [chain.get(k, identity) for k in range(n - 1)]
    steps = np.array([c.measurement for c in links]).reshape(-1, 3)
    step_covs = _inverse_psd(np.array([c.information for c in links]).reshape(-1, 3, 3))
    bounds = np.asarray(kept, dtype=np.int64)
    folded, folded_cov = np.empty((len(kept) - 1, 3)), np.empty((len(kept) - 1, 3, 3))
    _fold(np.ascontiguousarray(steps), np.ascontiguousarray(step_covs), bounds, folded, folded_cov)
    folded_info = _inverse_psd(folded_cov)
    for s, (a, b) in enumerate(zip(kept[:-1], kept[1:])):
        if b == a + 1 and a not in chain:
            continue
        graph.add(_between(a, b, folded[s], folded_info[s]))
        known_indices.append(graph.size() - 1)
    for c in other:
        graph.add(_between(c.i, c.j, c.measurement, c.information))
        known_indices.append(graph.size() - 1)
    first_loop = graph.size()
    for c in loops:
        graph.add(_between(c.i, c.j, c.measurement, c.information))
    start = gtsam.Values()
    for k in kept:
        start.insert(X(k), gtsam.Pose2(*map(float, poses[k])))
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS)
    params.setLambdaStep(GNC_STEP)
    params.setKnownInliers(known_indices)
    gnc = gtsam.GncLMOptimizer(graph, start, params)
    gnc.setInlierCostThresholds(0.5 * inlier_chi2)         # a factor's error is half its chi2
    result = gnc.optimize()
    inlier = np.asarray(gnc.getWeights())[first_loop:] >= 0.5
    # Every keyframe moved with the kept keyframe before it
    moved = np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(k)) for k in kept)])
    anchor = np.searchsorted(kept, np.arange(n), side="right") - 1
    out = compose(moved[anchor], between(poses[np.asarray(kept)][anchor], poses))
    return inlier, out


def _between(i: int, j: int, measurement, information) -> gtsam.BetweenFactorPose2:
    info = np.asarray(information, float)
    return gtsam.BetweenFactorPose2(X(i), X(j), gtsam.Pose2(*map(float, measurement)),
                                    gtsam.noiseModel.Gaussian.Information(0.5 * (info + info.T)))
