"""Line landmarks in the pose graph: a wall as a Pose2 variable and GTSAM's BetweenFactorPose2.

The measurement model (``line_error``): a landmark is the map-frame line (ρ, α), normal form
``x cos α + y sin α = ρ`` as in frontends.lines, and a keyframe ``X(i)`` (base2map) sees it as one
segment's line, measured in the laser frame:

    laser2map = x ∘ base2laser = (p, φ),   p = t + R(θ) b,   φ = θ + β
    h(x, l)   = (ρ - n(α)·p,  α - φ)                      the line seen from the laser
    e         = (h_ρ - z_ρ,  wrap(h_α - z_α))             with h flipped (-h_ρ, h_α + π) when its
                                                          normal points against z's (|Δα| > π/2)

In the graph, so that GTSAM's C++ factor carries it (a Python CustomFactor cost Intel's replay
about 2 s), the landmark ``L(k)`` is a Pose2 ``(a, θ_L)``: a point a on the wall, its x axis along
the wall and its y axis the normal, α = θ_L + π/2. A sighting is the Pose2 Z = base2laser ∘ W, W
the measured wall's foot point from the laser with the same axes, and the factor is
BetweenFactorPose2(X(i), L(k), Z), whose error is E = Log(Z⁻¹ X(i)⁻¹ L(k)): the landmark seen from
the measured wall. With E = (E_x, E_y, E_θ) (E_x the along-wall offset of a from the foot point):

    e_α = E_θ,   e_ρ = E_y - E_θ E_x / 2 + O(E_θ²)        (the y row of Pose2's Logmap)

So at the estimate that makes the factor, (e_ρ, e_α) = A E with A = [[0, 1, -E_x/2], [0, 0, 1]],
and the factor's information is Aᵀ Σ⁻¹ A (Σ the segment's covariance plus the floor) with
1/ALONG_WALL_SIGMA_M² along the wall: to first order it is ``line_error`` under Σ. Away from that
estimate it errs by ΔE_x E_θ / 2, so the anchor must not slide along the wall to soak up residuals:
the landmark's first sighting holds it at that sighting's foot point (ANCHOR_SIGMA_M along the wall,
a gauge that moves with the keyframe, where a prior in the map frame would resist the corrections
of loop closures: ACES high seed 3 went from 0.15 to 0.90 m with one). ΔE_x is then how far the
keyframes that saw a wall move along it relative to each other after the factors are made
(centimetres to decimetres: 0.5 m at E_θ = 1° is 4 mm).
The landmark's direction is fixed by its Pose2, so the flip is decided once, when the factor is
made (tests/test_line_factors.py checks the factor against ``line_error``).
"""
from __future__ import annotations

import math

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
# No sighting measures where along its wall a landmark's anchor is, so the factors leave that free,
# except the first sighting's, which holds the anchor at its foot point (a gauge, not a measurement)
ALONG_WALL_SIGMA_M = 1e3
ANCHOR_SIGMA_M = 0.01


def line_error(pose, base2laser, landmark, measured) -> np.ndarray:
    """Error (2,) of a landmark seen from a pose: the measurement model the factor carries.

    pose        (3,) base2map x m, y m, θ rad
    base2laser  (3,) laser pose in the base frame
    landmark    (2,) map-frame (ρ m, α rad)
    measured    (2,) laser-frame (ρ m, α rad) of the segment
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
    return np.array([sign * h_rho - float(measured[0]), d_alpha])


def pose_line_factor(pose_key: int, landmark_key: int, measured, covariance, base2laser, base2map,
                     landmark: gtsam.Pose2, floor_sigma_rho_m: float = FLOOR_SIGMA_RHO_M,
                     floor_sigma_alpha_rad: float = FLOOR_SIGMA_ALPHA_RAD,
                     huber_scale: float | None = HUBER_SCALE, anchors: bool = False) -> gtsam.BetweenFactorPose2:
    """GTSAM's C++ BetweenFactorPose2 between a keyframe and a line landmark, measuring ``line_error``.

    measured (ρ, α) laser frame with covariance (2, 2); base2map and ``landmark`` are the current
    estimates, which fix the linear map from the factor's error to (e_ρ, e_α) (module docstring).
    ``anchors``: the landmark's first sighting, which also holds its anchor along the wall.
    """
    rho, alpha = float(measured[0]), float(measured[1])
    base, b2l = _pose2(base2map), _pose2(base2laser)
    cov = np.asarray(covariance, float) + np.diag([floor_sigma_rho_m ** 2, floor_sigma_alpha_rad ** 2])
    cov = 0.5 * (cov + cov.T)
    predicted_alpha = landmark.theta() + math.pi / 2 - base.compose(b2l).theta()
    if abs(math.remainder(predicted_alpha - alpha, 2 * math.pi)) > math.pi / 2:
        # The landmark's normal is the measured line's, flipped: the same line as (-ρ, α + π)
        rho, alpha = -rho, alpha + math.pi
        cov = cov * np.array([[1.0, -1.0], [-1.0, 1.0]])
    z = b2l.compose(_wall(rho, alpha))
    along = float(z.localCoordinates(base.between(landmark))[0])      # E_x: the factor's error at the estimates
    # (e_ρ, e_α) = A E to first order, E the between error; the along-wall part carries no information
    a = np.array([[0.0, 1.0, -0.5 * along], [0.0, 0.0, 1.0]])
    along_sigma = ANCHOR_SIGMA_M if anchors else ALONG_WALL_SIGMA_M
    information = a.T @ np.linalg.inv(cov) @ a + np.diag([along_sigma ** -2, 0.0, 0.0])
    noise = gtsam.noiseModel.Gaussian.Information(information)
    if huber_scale is not None:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_scale), noise)
    return gtsam.BetweenFactorPose2(pose_key, landmark_key, z, noise)


def landmark_pose(base2map, base2laser, measured) -> gtsam.Pose2:
    """A landmark's initial value from one sighting: the wall's foot point from the laser, map frame,
    x along the wall, y its normal ``α`` (measured (ρ, α) laser frame)."""
    return _pose2(base2map).compose(_pose2(base2laser)).compose(_wall(float(measured[0]), float(measured[1])))


def _wall(rho: float, alpha: float) -> gtsam.Pose2:
    """The line (ρ, α) as a Pose2 of its frame: at its foot point from the origin, x along it, y its normal."""
    return gtsam.Pose2(rho * math.cos(alpha), rho * math.sin(alpha), alpha - math.pi / 2)


def _pose2(xyt) -> gtsam.Pose2:
    return gtsam.Pose2(*(float(v) for v in xyt))


def landmark_line(landmark: gtsam.Pose2, jacobian: bool = False):
    """Map-frame (ρ ≥ 0, α) of a landmark value, and optionally d(ρ, α)/dδ (2, 3) for GTSAM's right
    perturbation of the Pose2 (a' = a + R(θ) v, θ' = θ + ω)."""
    alpha = landmark.theta() + math.pi / 2
    c, s = math.cos(alpha), math.sin(alpha)
    rho = c * landmark.x() + s * landmark.y()
    # n(α)ᵀ R(θ) = (0, 1); dρ/dω = t(α)·a, t = n turned +90°
    d = np.array([[0.0, 1.0, -s * landmark.x() + c * landmark.y()], [0.0, 0.0, 1.0]])
    if rho < 0.0:
        rho, alpha = -rho, alpha + math.pi
        d[0] = -d[0]
    line = np.array([rho, math.remainder(alpha, 2 * math.pi)])
    return (line, d) if jacobian else line


__all__ = ["ALONG_WALL_SIGMA_M", "ANCHOR_SIGMA_M", "FLOOR_SIGMA_ALPHA_RAD", "FLOOR_SIGMA_RHO_M", "HUBER_SCALE",
           "landmark_line", "landmark_pose", "line_error", "pose_line_factor"]
