"""Camera-spot factors on a Pose2 (base2map): the direct (u, v, l) factor and spot-on-wall factors.

GTSAM has no factor for a beam meeting a wall, so both are CustomFactors (measured in
tests/bench_spot_factor.py). Jacobians use GTSAM's Pose2 convention: a right (body-frame)
perturbation x ⊕ δ = x Exp(δ), δ = (v, ω), so to first order t' = t + R(θ) v and θ' = θ + ω, i.e.
d(x, y, θ)/dδ = diag(R(θ), 1).

Direct factor (seed 001 eq. 3.24), one spot on a known wall line (ρ, α) of the map:

    e = h(x) - z,   h(x) = (u(l(x)), v(l(x)), l(x))        (frontends.spots.measure)

Spot-on-wall factor: the triangulated spot p (base plane, frontends.spots.triangulate) must lie
on the wall, a fixed line (ρ m, α rad) or a line landmark ``L(k)`` (graph.line_factors' Pose2, its (ρ, α)
by ``landmark_line``):

    P = t + R(θ) p,  e = n(α)·P - ρ
    ∂e/∂v = n(α)ᵀ R(θ),  ∂e/∂ω = n(α)ᵀ R(θ) J p  (J the +90° turn),  ∂e/∂ρ = -1,  ∂e/∂α = n'(α)·P
"""
from __future__ import annotations

import math
import time

import gtsam
import numpy as np

from cairn.frontends.spots import SpotMeasurement, SpotPoint, SpotRig, measure
from cairn.graph.line_factors import landmark_line

class FactorTimer:
    """Wall time spent evaluating Python factors (error and Jacobians), s."""

    def __init__(self):
        self.seconds = 0.0
        self.calls = 0


# Added in quadrature to a spot's along-normal sigma: wall roughness, the beam's calibration
FLOOR_SIGMA_WALL_M = 0.002


def _local(theta: float) -> np.ndarray:
    """d(x, y, θ)/dδ for GTSAM's right perturbation of a Pose2 (3, 3)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def spot_noise(sigma_px: float, sigma_range_m: float) -> gtsam.noiseModel.Base:
    """Diagonal noise of one spot (u px, v px, l m)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_px, sigma_px, sigma_range_m], float))


def spot_error(pose, rig: SpotRig, spot: SpotMeasurement, wall, jacobians: bool = False):
    """Error (3,) h(pose) - z of a spot on the wall (ρ m, α rad), and optionally dE/dδ (3, 3)."""
    if not jacobians:
        return measure(pose, rig, spot.laser_id, wall) - spot.z
    z, h = measure(pose, rig, spot.laser_id, wall, jacobian=True)
    return z - spot.z, h @ _local(float(pose[2]))


def spot_factor(pose_key: int, rig: SpotRig, spot: SpotMeasurement, wall, noise: gtsam.noiseModel.Base,
                timer: FactorTimer | None = None) -> gtsam.CustomFactor:
    """The direct measurement factor of one spot on a known map wall (ρ, α) on a Pose2 base2map."""
    wall = np.asarray(wall, float).copy()

    def evaluate(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        t0 = time.perf_counter()
        p = values.atPose2(this.keys()[0])
        pose = (p.x(), p.y(), p.theta())
        if H is None:
            e = spot_error(pose, rig, spot, wall)
        else:
            e, H[0] = spot_error(pose, rig, spot, wall, jacobians=True)
        if timer is not None:
            timer.seconds += time.perf_counter() - t0
            timer.calls += 1
        return e

    return gtsam.CustomFactor(noise, [pose_key], evaluate)


def spot_wall_error(pose, point_base_xy, line, jacobians: bool = False):
    """Signed distance (1,) m of the base-plane spot from the line (ρ, α), map frame.

    Returns e, or (e, de/dδ (1, 3), de/d(ρ, α) (1, 2)) with ``jacobians``.
    """
    x, y, th = (float(v) for v in pose)
    px, py = (float(v) for v in point_base_xy)
    rho, alpha = float(line[0]), float(line[1])
    c, s, ca, sa = math.cos(th), math.sin(th), math.cos(alpha), math.sin(alpha)
    big_px, big_py = x + c * px - s * py, y + s * px + c * py
    e = np.array([ca * big_px + sa * big_py - rho])
    if not jacobians:
        return e
    # n(α)ᵀ R(θ) = n(α - θ)ᵀ; R(θ) J p = (-(s px + c py), c px - s py)
    rjp_x, rjp_y = -(s * px + c * py), c * px - s * py
    h_pose = np.array([[math.cos(alpha - th), math.sin(alpha - th), ca * rjp_x + sa * rjp_y]])
    h_line = np.array([[-1.0, -sa * big_px + ca * big_py]])
    return e, h_pose, h_line


def spot_wall_noise(spot: SpotPoint, pose, line,
                    floor_sigma_m: float = FLOOR_SIGMA_WALL_M) -> gtsam.noiseModel.Base:
    """Isotropic noise of the spot's distance from the line: its covariance along the wall's normal.

    The normal is turned into the base frame at ``pose`` (the estimate when the factor is made);
    σ² = n_bᵀ Σ_xy n_b + floor².
    """
    n_base = np.array([math.cos(float(line[1]) - float(pose[2])), math.sin(float(line[1]) - float(pose[2]))])
    sigma = math.sqrt(float(n_base @ spot.covariance_xy @ n_base) + floor_sigma_m ** 2)
    return gtsam.noiseModel.Isotropic.Sigma(1, sigma)


def spot_on_wall_factor(pose_key: int, spot: SpotPoint, wall, noise: gtsam.noiseModel.Base,
                        timer: FactorTimer | None = None) -> gtsam.CustomFactor:
    """A triangulated spot on a fixed map wall (ρ, α): localisation against a known wall map."""
    point, wall = spot.point_xy.copy(), np.asarray(wall, float).copy()

    def evaluate(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        t0 = time.perf_counter()
        p = values.atPose2(this.keys()[0])
        pose = (p.x(), p.y(), p.theta())
        if H is None:
            e = spot_wall_error(pose, point, wall)
        else:
            e, H[0], _ = spot_wall_error(pose, point, wall, jacobians=True)
        if timer is not None:
            timer.seconds += time.perf_counter() - t0
            timer.calls += 1
        return e

    return gtsam.CustomFactor(noise, [pose_key], evaluate)


def spot_on_line_factor(pose_key: int, line_key: int, spot: SpotPoint, noise: gtsam.noiseModel.Base,
                        timer: FactorTimer | None = None) -> gtsam.CustomFactor:
    """A triangulated spot on a line landmark (graph.line_factors' Pose2, map frame): between a Pose2 and the wall."""
    point = spot.point_xy.copy()

    def evaluate(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        t0 = time.perf_counter()
        p = values.atPose2(this.keys()[0])
        pose = (p.x(), p.y(), p.theta())
        line, d_line = landmark_line(values.atPose2(this.keys()[1]), jacobian=True)
        if H is None:
            e = spot_wall_error(pose, point, line)
        else:
            e, H[0], h_line = spot_wall_error(pose, point, line, jacobians=True)
            H[1] = h_line @ d_line
        if timer is not None:
            timer.seconds += time.perf_counter() - t0
            timer.calls += 1
        return e

    return gtsam.CustomFactor(noise, [pose_key, line_key], evaluate)


__all__ = ["FLOOR_SIGMA_WALL_M", "spot_error", "spot_factor", "spot_noise", "spot_on_line_factor",
           "spot_on_wall_factor", "spot_wall_error", "spot_wall_noise"]
