"""Seed 001's baselines for ``cairn bench spots``: its EKF (eqs. 3.1-3.9) and UKF (eqs. 3.10-3.16).

State [x m, y m, z m, θ rad] (seed eq. 3.19), motion model (3.21) with additive process noise
W ~ N(0, Q) (3.20). A measurement update takes a stacked measurement z (m,), its model h(x) (m,)
and, for the EKF, its Jacobian H (m, 4) at the prior (3.9); R (m, m) its noise covariance.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

Model = Callable[[np.ndarray], np.ndarray]


def motion(state, v_mps: float, omega_radps: float, tau_s: float) -> np.ndarray:
    """x_{k+1} = f(x_k) (seed eq. 3.21): (x + τv cos θ, y + τv sin θ, z, θ + τω)."""
    x, y, z, th = (float(s) for s in state)
    return np.array([x + tau_s * v_mps * np.cos(th), y + tau_s * v_mps * np.sin(th), z, th + tau_s * omega_radps])


def motion_jacobian(state, v_mps: float, omega_radps: float, tau_s: float) -> np.ndarray:
    """A = ∂f/∂x (4, 4) (seed eq. 3.22)."""
    th = float(state[3])
    a = np.eye(4)
    a[0, 3], a[1, 3] = -tau_s * v_mps * np.sin(th), tau_s * v_mps * np.cos(th)
    return a


class ExtendedKalmanFilter:
    """Seed eqs. (3.3)-(3.9): linearise f and h at the current estimate."""

    def __init__(self, x0, p0, q):
        self.x = np.asarray(x0, float).copy()
        self.p = np.asarray(p0, float).copy()
        self.q = np.asarray(q, float)

    def predict(self, f: Model, a: np.ndarray) -> None:
        """Time update (3.3)-(3.4), A = ∂f/∂x at the posterior (3.8)."""
        self.x = f(self.x)
        self.p = a @ self.p @ a.T + self.q

    def update(self, z, h: Model, h_jac: Callable[[np.ndarray], np.ndarray], r) -> None:
        """Measurement update (3.5)-(3.7), H = ∂h/∂x at the prior (3.9); (3.6) in Joseph form."""
        h_mat = h_jac(self.x)
        s = h_mat @ self.p @ h_mat.T + r
        k = np.linalg.solve(s, h_mat @ self.p).T            # K = P Hᵀ S⁻¹ (3.7)
        self.x = self.x + k @ (np.asarray(z, float) - h(self.x))
        i_kh = np.eye(len(self.x)) - k @ h_mat
        self.p = i_kh @ self.p @ i_kh.T + k @ r @ k.T
        self.p = 0.5 * (self.p + self.p.T)


class UnscentedKalmanFilter:
    """Seed eqs. (3.10)-(3.16), scaled unscented transform with α, β, κ (Table: 0.05, 2, 0).

    The seed's step (3.15) passes the propagated sigma points ζ through h; here they are
    redrawn from the prior (x̂⁻, P⁻), so that the measurement update sees the process noise Q
    added to P⁻ (the additive-noise UKF of Wan and van der Merwe the seed cites). The weights
    W_i = 1 / (2(n + λ)) are the standard ones (the seed prints n + κ).
    """

    def __init__(self, x0, p0, q, alpha: float = 0.05, beta: float = 2.0, kappa: float = 0.0):
        self.x = np.asarray(x0, float).copy()
        self.p = np.asarray(p0, float).copy()
        self.q = np.asarray(q, float)
        n = len(self.x)
        self.lam = alpha ** 2 * (n + kappa) - n                               # λ (3.10)
        self.wm = np.full(2 * n + 1, 1.0 / (2.0 * (n + self.lam)))
        self.wc = self.wm.copy()
        self.wm[0] = self.lam / (n + self.lam)
        self.wc[0] = self.lam / (n + self.lam) + (1.0 - alpha ** 2 + beta)

    def sigma_points(self, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """χ (2n+1, n): x, x ± columns of √((n + λ) P) (3.10)."""
        n = len(x)
        scaled = (n + self.lam) * 0.5 * (p + p.T)
        try:
            root = np.linalg.cholesky(scaled)
        except np.linalg.LinAlgError:   # P lost definiteness to rounding: the symmetric square root
            w, v = np.linalg.eigh(scaled)
            root = v @ np.diag(np.sqrt(np.clip(w, 0.0, None)))
        return np.vstack([x, x + root.T, x - root.T])

    def _moments(self, points: np.ndarray, extra=None) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mean and covariance of transformed points (3.12)-(3.13)."""
        mean = self.wm @ points
        dev = points - mean
        cov = (self.wc[:, None] * dev).T @ dev
        return mean, cov if extra is None else cov + extra

    def predict(self, f: Model) -> None:
        """Time update (3.15): ζ = f(χ), x̂⁻ and P⁻ = Σ W ζζᵀ + Q."""
        zeta = np.array([f(chi) for chi in self.sigma_points(self.x, self.p)])
        self.x, self.p = self._moments(zeta, self.q)

    def update(self, z, h: Model, r) -> None:
        """Measurement update (3.16) from sigma points of the prior."""
        chi = self.sigma_points(self.x, self.p)
        eta = np.array([h(c) for c in chi])                                  # η = h(χ)
        z_hat, p_zz = self._moments(eta, r)
        p_xz = (self.wc[:, None] * (chi - self.x)).T @ (eta - z_hat)
        k = np.linalg.solve(p_zz, p_xz.T).T                                  # K = P_xz P_zz⁻¹
        self.x = self.x + k @ (np.asarray(z, float) - z_hat)
        self.p = self.p - k @ p_zz @ k.T
        self.p = 0.5 * (self.p + self.p.T)


__all__ = ["ExtendedKalmanFilter", "UnscentedKalmanFilter", "motion", "motion_jacobian"]
