"""Scan-to-submap matching: the robust front end of every keyframe edge.

ICP from the odometry guess (restarted from perturbed guesses when its quality index is poor, seed
003's recovery, if ``scan_matching.recovery`` is on) and a basin check; a
correlative warm start (seed 002's yaw grid) when ICP fails or the guess is too
uncertain in heading; an odometry-consistency gate against slides. Counters
say which of these happened.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from cairn.frontends.correlative import build_likelihood_grid
from cairn.frontends.correlative import search as correlative_search
from cairn.frontends.errors import DegenerateMatch
from cairn.frontends.icp import IcpParams, IcpResult, ReferenceCloud, recover_from_local_minimum, score_match
from cairn.frontends.icp import match as icp_match
from cairn.frontends.pose2d import wrap_angle
from cairn.graph.config import ScanMatching

log = logging.getLogger(__name__)


def icp_params(sm: ScanMatching) -> IcpParams:
    """The ICP settings a session's scan matching asks for."""
    return IcpParams(max_iterations=sm.max_iterations, max_correspondence_m=sm.max_correspondence_m,
                     min_correspondence_m=sm.min_correspondence_m, range_sigma_m=sm.range_sigma_m,
                     min_support=sm.min_support)


def inverse_psd(cov: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric PSD matrix with its eigenvalues floored at 1e-12."""
    out = np.empty(np.shape(cov))
    _inverse_psd(np.ascontiguousarray(cov, dtype=float), out)
    return out


@njit(cache=True, nogil=True)
def _inverse_psd(cov, out):
    evals, evecs = np.linalg.eigh(0.5 * (cov + cov.T))
    out[:, :] = (evecs / np.maximum(evals, 1e-12)) @ evecs.T


@dataclass
class MatchCounters:
    ok: int = 0
    failed: int = 0
    recovered: int = 0
    degenerate: int = 0
    basin_refined: int = 0
    warm_started: int = 0
    odometry_gated: int = 0


class SubmapMatcher:
    """Matches base-frame scan points against the current local map (``reference``)."""

    def __init__(self, cfg: ScanMatching, icp: IcpParams):
        self.cfg = cfg
        self.icp = icp
        self.counters = MatchCounters()
        self.reference: ReferenceCloud | None = None
        self._grid = None

    def set_reference(self, reference: ReferenceCloud | None) -> None:
        """A new local map; its likelihood grid is built on demand."""
        self.reference = reference
        self._grid = None

    def match(self, points_base, guess, cov_guess) -> IcpResult | None:
        """Scan-to-submap match from the odometry guess; a correlative warm start when that fails
        or the guess is too uncertain in heading for ICP's basin (seed 002's yaw-grid warm start)."""
        sm = self.cfg
        result = self._icp_from(points_base, guess)
        ok = result is not None and self._acceptable(result)
        guess_failed = not ok
        sigma_theta = float(np.sqrt(max(cov_guess[2, 2], 0.0)))
        if not ok or sigma_theta > sm.warm_start_sigma_rad:
            warm = self._warm_start(points_base, guess, cov_guess, widen=not ok)
            if warm is not None and self._acceptable(warm) and (not ok or score_match(warm) < score_match(result)):
                result, ok = warm, True
                self.counters.warm_started += 1
        # A fit that contradicts the odometry far beyond its noise slid into a wrong minimum
        # (a corridor, a doorway): a tight fit near the guess, or no match at all. Not when ICP
        # could not start from the odometry at all: then the odometry is the suspect (a slip).
        if ok and not guess_failed and not self._agrees_with_odometry(result, guess, cov_guess):
            near = self._icp_near(points_base, guess)
            ok = near is not None and self._acceptable(near) and self._agrees_with_odometry(near, guess, cov_guess)
            result = near if ok else None
            self.counters.odometry_gated += 1
        if not ok:
            self.counters.failed += 1
            return None
        if result.degenerate:
            self.counters.degenerate += 1
        self.counters.ok += 1
        return result

    def _agrees_with_odometry(self, result: IcpResult, guess, cov_guess) -> bool:
        """Mahalanobis test of the match against the odometry increment, under both covariances."""
        err = result.pose - np.asarray(guess, float)
        err[2] = float(wrap_angle(err[2]))
        cov = np.asarray(cov_guess, float) + result.covariance * self.cfg.covariance_inflation
        return float(err @ inverse_psd(cov) @ err) <= self.cfg.odometry_gate_chi2

    def _icp_near(self, points_base, guess) -> IcpResult | None:
        """ICP from the guess with a tight association gate: the fit in the guess's own basin."""
        tight = replace(self.icp, max_correspondence_m=1.5 * self.icp.min_correspondence_m)
        try:
            return icp_match(points_base, self.reference, guess, tight)
        except DegenerateMatch:
            return None

    def _acceptable(self, result: IcpResult) -> bool:
        sm = self.cfg
        return result.inlier_ratio >= sm.min_inlier_ratio and result.rmse_m <= sm.max_rmse_m

    def _icp_from(self, points_base, guess) -> IcpResult | None:
        """ICP (with the recovery from local minima, when configured) and a basin check; None when it has
        too few pairs."""
        sm = self.cfg
        try:
            result = icp_match(points_base, self.reference, guess, self.icp)
            if sm.recovery:
                better = recover_from_local_minimum(
                    points_base, self.reference, result, self.icp, quality_threshold_m2=sm.recovery_quality_m2,
                    offset_m=0.5 * sm.max_correspondence_m, offset_rad=0.1)
                if better is not result:
                    self.counters.recovered += 1
                result = better
        except DegenerateMatch as exc:
            log.debug("scan match failed: %s", exc)
            return None
        # Basin check: a match that wandered far from a good guess may have slid along a
        # corridor into clutter; refine from the guess with a tight gate and keep the better
        step = result.pose - np.asarray(guess)
        if np.hypot(step[0], step[1]) > sm.basin_check_m or abs(wrap_angle(step[2])) > sm.basin_check_rad:
            near = self._icp_near(points_base, guess)
            if near is not None and score_match(near) < score_match(result):
                result = near
                self.counters.basin_refined += 1
        return result

    def _warm_start(self, points_base, guess, cov_guess, widen: bool) -> IcpResult | None:
        """Correlative search of the submap over the guess's 3-sigma window, then ICP.

        ``widen``: ICP already failed from the guess, so the odometry is likely worse than
        it claims (a slip): search at least ``warm_start_on_failure_m`` / ``_rad``.
        """
        sm = self.cfg
        if self._grid is None:
            self._grid = build_likelihood_grid(self.reference.points, resolution_m=0.05, sigma_m=0.05,
                                               margin_m=1.0)
        sig_xy = float(np.sqrt(max(cov_guess[0, 0], cov_guess[1, 1], 0.0)))
        sig_th = float(np.sqrt(max(cov_guess[2, 2], 0.0)))
        win_xy = float(np.clip(3.0 * sig_xy, 0.2, sm.warm_start_max_m))
        win_th = float(np.clip(3.0 * sig_th, np.radians(5.0), sm.warm_start_max_rad))
        if widen:
            win_xy = max(win_xy, sm.warm_start_on_failure_m)
            win_th = max(win_th, sm.warm_start_on_failure_rad)
        corr = correlative_search(points_base, self._grid, guess, win_xy, win_th)
        return self._icp_from(points_base, corr.pose)
