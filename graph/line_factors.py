"""Line landmarks in the pose graph: a (ρ, α) variable and a pose–line factor.

GTSAM has no 2D line type, so a landmark ``L(k)`` is a Point2 holding (ρ m, α rad) of the
wall in the map frame (normal form ``x cos α + y sin α = ρ``, as in frontends.lines). The
factor ties a keyframe ``X(i)`` (base2map) to a landmark through one segment measured in
the laser frame:

    laser2map = x ∘ base2laser = (p, φ),   p = t + R(θ) b,   φ = θ + β
    h(x, l)   = (ρ - n(α)·p,  α - φ)                      the line seen from the laser
    e         = (h_ρ - z_ρ,  wrap(h_α - z_α))             with h flipped (-h_ρ, h_α + π) when its
                                                          normal points against z's (|Δα| > π/2)

The flip is decided against the measurement, not by the sign of h_ρ, so the error stays smooth
for walls passing near the laser. Jacobians use GTSAM's Pose2 convention: a right (body-frame)
perturbation x ⊕ δ = x Exp(δ), δ = (v, ω), so to first order t' = t + R(θ) v, θ' = θ + ω and
p' = p + R(θ) v + ω R(θ) J b (J the +90° turn):

    ∂h_ρ/∂v = -n(α)ᵀ R(θ),   ∂h_ρ/∂ω = -n(α)ᵀ R(θ) J b,   ∂h_α/∂ω = -1
    ∂h_ρ/∂ρ = 1,             ∂h_ρ/∂α = -t(α)·p  (t = n turned +90°),   ∂h_α/∂α = 1

A flip negates the ρ row.
"""
from __future__ import annotations

import math
import time

import gtsam
import numpy as np

# Added in quadrature to a segment's range-noise covariance: what it does not model
# (rough walls, a corner point in the fit, the pose's own error within the scan).
# The same as graph.config.LineLandmarks' defaults (tests/test_line_factors.py checks it); 2 cm / 1°
# weighted the walls about twice as hard as the scan-matching edges at the optimum (normalised
# residuals) and bent ACES's map
FLOOR_SIGMA_RHO_M = 0.04
FLOOR_SIGMA_ALPHA_RAD = 0.035
HUBER_SCALE = 1.345          # in sigmas: 95 % efficiency on Gaussian residuals


class FactorTimer:
    """Wall time spent evaluating pose–line factors (error and Jacobians), s."""

    def __init__(self):
        self.seconds = 0.0
        self.calls = 0


def line_error(pose, base2laser, landmark, measured, jacobians: bool = False):
    """Error (2,) of a landmark seen from a pose, and optionally its Jacobians.

    pose        (3,) base2map x m, y m, θ rad
    base2laser  (3,) laser pose in the base frame
    landmark    (2,) map-frame (ρ m, α rad)
    measured    (2,) laser-frame (ρ m, α rad) of the segment
    Returns e, or (e, H_pose (2, 3), H_landmark (2, 2)) with ``jacobians``.
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    bx, by, bth = float(base2laser[0]), float(base2laser[1]), float(base2laser[2])
    rho, alpha = float(landmark[0]), float(landmark[1])
    c, s = math.cos(th), math.sin(th)
    # Laser position in the map: p = t + R(θ) b
    px, py = x + c * bx - s * by, y + s * bx + c * by
    ca, sa = math.cos(alpha), math.sin(alpha)
    h_rho = rho - ca * px - sa * py
    h_alpha = alpha - th - bth
    d_alpha = math.remainder(h_alpha - float(measured[1]), 2 * math.pi)
    sign = 1.0
    if abs(d_alpha) > math.pi / 2:    # the same line with its normal flipped
        sign = -1.0
        d_alpha = math.remainder(d_alpha + math.pi, 2 * math.pi)
    e = np.array([sign * h_rho - float(measured[0]), d_alpha])
    if not jacobians:
        return e
    # n(α)ᵀ R(θ) = n(α - θ)ᵀ; R(θ) J b = (-(s bx + c by), c bx - s by)
    nr_x, nr_y = math.cos(alpha - th), math.sin(alpha - th)
    rjb_x, rjb_y = -(s * bx + c * by), c * bx - s * by
    h_pose = np.array([[-sign * nr_x, -sign * nr_y, -sign * (ca * rjb_x + sa * rjb_y)],
                       [0.0, 0.0, -1.0]])
    h_landmark = np.array([[sign, -sign * (-sa * px + ca * py)],
                           [0.0, 1.0]])
    return e, h_pose, h_landmark


def measurement_noise(covariance, floor_sigma_rho_m: float = FLOOR_SIGMA_RHO_M,
                      floor_sigma_alpha_rad: float = FLOOR_SIGMA_ALPHA_RAD,
                      huber_scale: float | None = HUBER_SCALE) -> gtsam.noiseModel.Base:
    """Gaussian (ρ, α) noise from a segment's covariance (2, 2) plus the floor, Huber-robust unless None."""
    cov = np.asarray(covariance, float) + np.diag([floor_sigma_rho_m ** 2, floor_sigma_alpha_rad ** 2])
    noise = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
    if huber_scale is None:
        return noise
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_scale), noise)


def pose_line_factor(pose_key: int, landmark_key: int, measured, base2laser,
                     noise: gtsam.noiseModel.Base, timer: FactorTimer | None = None) -> gtsam.CustomFactor:
    """A CustomFactor between a Pose2 (base2map) and a Point2 landmark (ρ, α), map frame."""
    z = np.asarray(measured, float).copy()
    b = np.asarray(base2laser, float).copy()

    def evaluate(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        t0 = time.perf_counter()
        p = values.atPose2(this.keys()[0])
        pose = (p.x(), p.y(), p.theta())
        landmark = values.atPoint2(this.keys()[1])
        if H is None:
            e = line_error(pose, b, landmark, z)
        else:
            e, H[0], H[1] = line_error(pose, b, landmark, z, jacobians=True)
        if timer is not None:
            timer.seconds += time.perf_counter() - t0
            timer.calls += 1
        return e

    return gtsam.CustomFactor(noise, [pose_key, landmark_key], evaluate)


def landmark_from_observation(pose, base2laser, measured) -> np.ndarray:
    """Map-frame (ρ, α) of a laser-frame line (ρ, α) seen from pose (base2map): the initial value."""
    x, y, th = (float(v) for v in pose)
    bx, by, bth = (float(v) for v in base2laser)
    c, s = math.cos(th), math.sin(th)
    px, py = x + c * bx - s * by, y + s * bx + c * by
    alpha = float(measured[1]) + th + bth
    rho = float(measured[0]) + math.cos(alpha) * px + math.sin(alpha) * py
    if rho < 0.0:
        rho, alpha = -rho, alpha + math.pi
    return np.array([rho, math.remainder(alpha, 2 * math.pi)])


def normalised_landmark(value) -> np.ndarray:
    """(ρ ≥ 0, α in [-π, π]) of an optimised landmark value (the optimiser may leave ρ < 0)."""
    rho, alpha = float(value[0]), float(value[1])
    if rho < 0.0:
        rho, alpha = -rho, alpha + math.pi
    return np.array([rho, math.remainder(alpha, 2 * math.pi)])


__all__ = ["FLOOR_SIGMA_ALPHA_RAD", "FLOOR_SIGMA_RHO_M", "FactorTimer", "HUBER_SCALE",
           "landmark_from_observation", "line_error", "measurement_noise", "normalised_landmark",
           "pose_line_factor"]
