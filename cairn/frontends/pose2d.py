"""SE(2) helpers on (x, y, theta) arrays, REP-103 convention (theta CCW, rad).

Names carry frames: ``compose(a2b, b2c) -> a2c``, ``invert(a2b) -> b2a``,
``between(w2a, w2b) -> a2b``.
"""
from __future__ import annotations

import math

import numpy as np


def wrap_angle(theta):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def compose(a2b, b2c) -> np.ndarray:
    """Pose of c in a from b in a and c in b; inputs (3,) or (n, 3)."""
    a2b, b2c = np.asarray(a2b, float), np.asarray(b2c, float)
    if a2b.ndim == 1 and b2c.ndim == 1:      # one pose: scalar arithmetic, a tenth of the array ops' cost
        x, y, t = a2b.tolist()
        u, v, w = b2c.tolist()
        c, s = math.cos(t), math.sin(t)
        return np.array([x + c * u - s * v, y + s * u + c * v, (t + w + math.pi) % (2.0 * math.pi) - math.pi])
    x, y, t = a2b[..., 0], a2b[..., 1], a2b[..., 2]
    c, s = np.cos(t), np.sin(t)
    return np.stack(
        [x + c * b2c[..., 0] - s * b2c[..., 1],
         y + s * b2c[..., 0] + c * b2c[..., 1],
         wrap_angle(t + b2c[..., 2])], axis=-1)


def invert(a2b) -> np.ndarray:
    """Pose of a in b."""
    a2b = np.asarray(a2b, float)
    if a2b.ndim == 1:
        x, y, t = a2b.tolist()
        c, s = math.cos(t), math.sin(t)
        return np.array([-c * x - s * y, s * x - c * y, (-t + math.pi) % (2.0 * math.pi) - math.pi])
    x, y, t = a2b[..., 0], a2b[..., 1], a2b[..., 2]
    c, s = np.cos(t), np.sin(t)
    return np.stack([-c * x - s * y, s * x - c * y, wrap_angle(-t)], axis=-1)


def between(w2a, w2b) -> np.ndarray:
    """Pose of b in a, from both in a common frame w."""
    return compose(invert(w2a), w2b)


def transform_points(a2b, points_b) -> np.ndarray:
    """Points (n, 2) given in frame b, expressed in frame a."""
    a2b = np.asarray(a2b, float)
    c, s = np.cos(a2b[2]), np.sin(a2b[2])
    pts = np.asarray(points_b, float)
    return np.column_stack([a2b[0] + c * pts[:, 0] - s * pts[:, 1],
                            a2b[1] + s * pts[:, 0] + c * pts[:, 1]])


def rotation(theta: float) -> np.ndarray:
    """2x2 rotation matrix."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def compose_jacobians(a2b, b2c) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of compose(a2b, b2c) w.r.t. a2b and b2c (seed 000 eq. 10).

    Both in the (x, y, theta) parametrisation, so a chain's covariance is
    ``J1 P_ab J1^T + J2 P_bc J2^T`` (seed 000 eq. 11).
    """
    t = float(np.asarray(a2b)[2])
    dx, dy = float(b2c[0]), float(b2c[1])
    c, s = np.cos(t), np.sin(t)
    j1 = np.array([[1.0, 0.0, -s * dx - c * dy],
                   [0.0, 1.0, c * dx - s * dy],
                   [0.0, 0.0, 1.0]])
    j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return j1, j2
