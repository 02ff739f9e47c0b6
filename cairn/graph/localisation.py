"""Localisation in a stored map: odometry prediction, scan-to-map correction, Kalman fusion.

The robot's base pose in the map frame is tracked scan by scan (an extended Kalman
filter on SE(2) in (x, y, θ)):

* predict: x⁻ = x ⊕ δ with δ the increment since the last scan and its covariance Q;
  P⁻ = J₁ P J₁ᵀ + J₂ Q J₂ᵀ (seed 000 eqs. 10-11). δ is the odometry increment (α-model,
  or the robot's reported covariances) fused by Covariance Intersection with an ICP match
  of the scan against the previous scan, as the mapping pipeline forms its edges
  (``scan_to_scan``; without a good match, or switched off, the odometry alone). Wheel
  odometry can be decimetres off in one step, and a map match started that far off can
  settle in a wrong minimum along a corridor;
* correct: the scan matched against the map from x⁻ — point-to-line ICP against the
  occupied cells with Censi's covariance (seed 000 eq. 14) × ``covariance_inflation``,
  or X1SMSM (seed 004 §5) against map-scans ray-cast into the map (fixed sigmas: X1SMSM
  gives no covariance). ``matcher: auto`` takes ICP, and X1SMSM for a panoramic scan ICP
  could not match;
* fuse: the match z is a direct measurement of the pose, K = P⁻ (P⁻ + R)⁻¹,
  x = x⁻ + K (z ⊖ x⁻), P = (I − K) P⁻ — if the match is good enough (inliers, RMS) and
  within ``gate_chi2`` of the prediction; otherwise x = x⁻.

Without an initial pose the first scan is localised globally: hypotheses over the free
cells ranked by CAER and the best registered by X1SMSM (seed 004 §8), each refined by ICP.
Until a fix (ICP explains ``global_fix_inlier_ratio`` of the scan) the robot is carried by
odometry and the search is tried again every ``global_retry_scans`` scans; after
``lost_after_scans`` scans in a row without a usable map match it searches again.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from cairn.frontends.errors import CairnError, DegenerateMatch
from cairn.frontends.fusion import CiCriterion, covariance_intersection
from cairn.frontends.icp import IcpParams, match
from cairn.frontends.odometry import AlphaNoise, increment_with_covariance
from cairn.frontends.pose2d import compose, compose_jacobians, invert, wrap_angle
from cairn.frontends.scan import LaserScan, voxel_downsample
from cairn.frontends.submap import OrientedScan, assemble_reference, orient_scan
from cairn.frontends.x1smsm import X1smsmParams, close_scan, register_hypotheses, x1smsm_match
from cairn.graph.config import LocalisationConfig, LocalisationMatcher, SessionConfig
from cairn.graph.errors import GraphError
from cairn.graph.local_matching import inverse_psd
from cairn.graph.localisation_map import LocalisationMap
from cairn.graph.measurement_input import MeasurementInput
from cairn.graph.snapshot import Snapshot

log = logging.getLogger(__name__)

VOXEL_M = 0.05                 # the matched scan's downsampling cell
KEYFRAME_M, KEYFRAME_RAD = 0.25, 0.25   # scans kept for the session's own map rendering


class LocalisationFailed(GraphError):
    """The scan could not be matched against the map at all."""


@dataclass(frozen=True)
class MapMatch:
    """A scan matched against the map: base pose (3,) map frame, its covariance (3, 3), the match figures."""

    pose: np.ndarray
    covariance: np.ndarray
    matcher: str
    quality: dict
    usable: bool


def is_panoramic(scan: LaserScan) -> bool:
    """The scan's beams cover the full circle, 2π / n apart."""
    n = scan.ranges.size
    return abs(abs(scan.angle_increment) * n - 2 * math.pi) < 0.5 * abs(scan.angle_increment)


def match_scan(lmap: LocalisationMap, scan: LaserScan, base2laser: np.ndarray, guess: np.ndarray,
               cfg: LocalisationConfig, guess_sigma_m: float | None = None) -> MapMatch:
    """Match one scan against the map from the base pose ``guess`` (3,), map frame.

    ``auto``: ICP, and X1SMSM for a panoramic scan ICP could not match. X1SMSM compares ranges
    beam by beam, so where beams pass through glass or meet furniture the map does not have, it
    does not converge (the home world, cairn.bench.worlds: none of 59 scans), and it costs about a
    hundred ICP matches; ICP's nearest-wall residuals only lose those beams as outliers.
    """
    if cfg.matcher is LocalisationMatcher.x1smsm:
        return _match_x1smsm(lmap, scan, base2laser, guess, cfg, guess_sigma_m)
    try:
        m = _match_icp(lmap, scan, base2laser, guess, cfg)
    except CairnError:
        if cfg.matcher is LocalisationMatcher.icp or not is_panoramic(scan):
            raise
        m = None
    if m is not None and (m.usable or cfg.matcher is LocalisationMatcher.icp or not is_panoramic(scan)):
        return m
    return _match_x1smsm(lmap, scan, base2laser, guess, cfg, guess_sigma_m)


def _scan_points_base(scan: LaserScan, base2laser: np.ndarray) -> np.ndarray:
    pts = voxel_downsample(scan.points(), VOXEL_M)
    c, s = math.cos(base2laser[2]), math.sin(base2laser[2])
    return np.column_stack([base2laser[0] + c * pts[:, 0] - s * pts[:, 1],
                            base2laser[1] + s * pts[:, 0] + c * pts[:, 1]])


def _icp_params(cfg: LocalisationConfig) -> IcpParams:
    return IcpParams(max_correspondence_m=cfg.max_correspondence_m, min_correspondence_m=cfg.min_correspondence_m,
                     range_sigma_m=cfg.range_sigma_m)


def _match_icp(lmap, scan, base2laser, guess, cfg) -> MapMatch:
    source = _scan_points_base(scan, base2laser)
    params = _icp_params(cfg)
    if source.shape[0] < params.min_inliers:
        raise LocalisationFailed(f"the scan has {source.shape[0]} returns; ICP needs {params.min_inliers}")
    # ICP: source = scan in the base frame, reference = the map's occupied cells; ref2src = base2map
    r = match(source, lmap.reference, np.asarray(guess, float), params)
    usable = bool(r.inlier_ratio >= cfg.min_inlier_ratio and r.rmse_m <= cfg.max_rmse_m and r.converged)
    quality = {"inlier_ratio": round(r.inlier_ratio, 4), "rmse_m": round(r.rmse_m, 5),
               "iterations": r.iterations, "converged": r.converged, "degenerate": r.degenerate}
    return MapMatch(r.pose, r.covariance * cfg.covariance_inflation, "icp", quality, usable)


def _x1_inputs(scan: LaserScan):
    """(ranges, angles, seen) on a panoramic grid: the scan itself, or closed by an arc (seed 004 §6.1)."""
    max_range = float(scan.range_max)
    r = np.where(scan.valid, scan.ranges, max_range)
    if is_panoramic(scan):
        return r, scan.angles, None, max_range
    ranges, angles, seen = close_scan(r, scan.angle_min, scan.angle_increment, max_range)
    return ranges, angles, seen, max_range


def _x1_params(lmap, cfg, max_range, xy_bound_m: float) -> X1smsmParams:
    return X1smsmParams(max_range_m=max_range, sigma_real_m=cfg.range_sigma_m,
                        sigma_map_m=0.5 * lmap.grid.resolution_m, xy_bound_m=xy_bound_m,
                        theta_bound_rad=math.pi / 4)


def _match_x1smsm(lmap, scan, base2laser, guess, cfg, guess_sigma_m) -> MapMatch:
    ranges, angles, seen, max_range = _x1_inputs(scan)
    laser2map = compose(guess, base2laser)
    params = _x1_params(lmap, cfg, max_range, max(0.2, 3 * (guess_sigma_m or 0.0)))
    res = x1smsm_match(ranges, angles, lmap.map_scan_function(max_range), laser2map, params, seen=seen,
                       inside_fn=lmap.inside)
    return _from_x1(res, base2laser, cfg)


def _from_x1(res, base2laser, cfg) -> MapMatch:
    base2map = compose(res.pose, invert(base2laser))
    cov = np.diag([cfg.x1smsm_sigma_m ** 2, cfg.x1smsm_sigma_m ** 2, cfg.x1smsm_sigma_rad ** 2])
    quality = {"mean_abs_m": round(res.mean_abs_m, 5), "converged": res.converged, "iterations": res.iterations,
               "map_scans": res.map_scans, "recoveries": res.recoveries}
    return MapMatch(base2map, cov, "x1smsm", quality, bool(res.converged))


# A pose no map match will be gated against: wherever in the map, any heading
UNKNOWN_POSE_COVARIANCE = np.diag([1e4, 1e4, math.pi ** 2])

# Map-scans one X1SMSM registration casts, about (measured: a 180-beam scan on a 28 x 16 m floor)
REGISTRATION_MAP_SCANS = 6400


def localise_globally(lmap: LocalisationMap, scan: LaserScan, base2laser: np.ndarray,
                      cfg: LocalisationConfig) -> MapMatch:
    """Seed 004 §8: hypotheses over free space ranked by CAER, the best registered by X1SMSM, then ICP."""
    returns, needed = int(scan.valid.sum()), _icp_params(cfg).min_inliers
    if returns < needed:
        raise LocalisationFailed(f"the scan has {returns} returns; global localisation needs {needed}")
    ranges, angles, seen, max_range = _x1_inputs(scan)
    spacing = cfg.global_spacing_m
    hyps = lmap.hypotheses(spacing, cfg.global_headings)
    # Its cost is about N (2 hypotheses + REGISTRATION_MAP_SCANS top) map-scan rays (N the panoramic
    # beams): over the budget, the hypothesis grid gets coarser until it fits
    while len(hyps) and ranges.size * (2 * len(hyps) + REGISTRATION_MAP_SCANS * cfg.global_top) > cfg.max_global_rays:
        spacing *= 2.0
        hyps = lmap.hypotheses(spacing, cfg.global_headings)
        log.info("global localisation over its ray budget: hypotheses %.2f m apart", spacing)
    if len(hyps) == 0:
        raise LocalisationFailed("the map has no free cell clear of walls to put a hypothesis on")
    # Hypotheses are laser poses; registration may move each by about the grid spacing
    params = _x1_params(lmap, cfg, max_range, spacing)
    registered = register_hypotheses(ranges, angles, lmap.map_scan_function(max_range), hyps, params,
                                     top=cfg.global_top, seen=seen, inside_fn=lmap.inside)
    found = [_from_x1(res, base2laser, cfg) for res in registered]
    if cfg.matcher is LocalisationMatcher.x1smsm:
        return found[0]
    # Each registered hypothesis refined by ICP; the best usable ICP match wins (where glass or moved
    # furniture spoil the ranges the least CAER is not always the place), else the least CAER
    refined = []
    for f in found:
        try:
            m = _match_icp(lmap, scan, base2laser, f.pose, cfg)
        except CairnError:
            continue
        if m.usable:
            refined.append(m)
    if refined:
        return max(refined, key=lambda m: (m.quality["inlier_ratio"], -m.quality["rmse_m"]))
    return found[0]


def kalman_fuse(x_pred, p_pred, z, r) -> tuple[np.ndarray, np.ndarray, float]:
    """Fuse a prediction (3,), (3, 3) with a direct pose measurement (3,), (3, 3); returns x, P, χ² of z."""
    innovation = np.asarray(z, float) - x_pred
    innovation[2] = wrap_angle(innovation[2])
    s = p_pred + r
    s_inv = np.linalg.inv(s)
    chi2 = float(innovation @ s_inv @ innovation)
    k = p_pred @ s_inv
    x = x_pred + k @ innovation
    x[2] = wrap_angle(x[2])
    p = (np.eye(3) - k) @ p_pred
    return x, 0.5 * (p + p.T), chi2


@dataclass
class _Counters:
    scans_processed: int = 0
    scan_matches: int = 0          # predictions fused with a scan-to-scan match
    matches_used: int = 0
    matches_poor: int = 0
    matches_gated: int = 0
    match_failures: int = 0
    spots_ignored: int = 0
    global_localisations: int = 0
    global_fix_scan: int | None = None   # the scan (0-based) of the last global localisation that was a fix
    relocalisations: int = 0             # times the robot was taken as lost and searched for again
    timings_s: dict = field(default_factory=lambda: {"matching": 0.0})


class LocalisationPipeline:
    """One localisation session: odometry and scans in, the base pose in the stored map's frame out.

    Same interface as :class:`cairn.graph.pipeline.SlamPipeline` (add_odometry / add_scan / snapshot /
    status), so the server's workers run either; deterministic for a given call sequence.
    """

    def __init__(self, config: SessionConfig, lmap: LocalisationMap):
        if config.localisation is None:
            raise GraphError("a localisation pipeline needs the config's localisation section")
        self.config, self.cfg, self.map = config, config.localisation, lmap
        c = config
        self._base2laser = np.array([c.base2laser.x, c.base2laser.y, c.base2laser.theta])
        self._noise = AlphaNoise(**c.odometry_noise.model_dump())
        self._input = MeasurementInput(c.wheels, c.max_odometry_wait_s, self._process)
        self._x: np.ndarray | None = None           # base2map
        self._p: np.ndarray | None = None
        self._last_odom = None                      # (pose, uncertainty) at the last processed scan
        self._last_scan: OrientedScan | None = None   # its matching points, base frame
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._covs: list[np.ndarray] = []
        self._kf_index: list[int] = []
        self._kf_points: list[np.ndarray] = []
        self._last_quality: dict = {}
        self._version = 0
        self._searching = False         # global localisation has not found a certain fix yet
        self._searched_at = 0           # scans processed when it was last tried
        self._unmatched = 0             # scans in a row without a usable map match
        self.counters = _Counters()

    # ------------------------------------------------------------------ input
    def add_odometry(self, stamp: float, pose, covariance=None, transition=None) -> None:
        """odom2base (3,) at ``stamp``; covariance (3, 3) or None; see SlamPipeline.add_odometry."""
        self._input.add_odometry(stamp, pose, covariance, transition)

    def add_wheel_ticks(self, stamp: float, left_ticks: float, right_ticks: float) -> None:
        self._input.add_wheel_ticks(stamp, left_ticks, right_ticks)

    def add_imu(self, stamp: float, yaw_rate: float) -> None:
        self._input.add_imu(stamp, yaw_rate)

    def add_scan(self, scan: LaserScan) -> None:
        self._input.add_scan(scan)

    def add_spot(self, *args, **kwargs) -> None:
        """Camera spots are not used in localisation; counted only."""
        self.counters.spots_ignored += 1

    # ------------------------------------------------------------- processing
    def _process(self, scan: LaserScan, odom: np.ndarray, odom_unc) -> None:
        self._input.odometry.prune(scan.stamp)
        t0 = time.perf_counter()
        current = (orient_scan(scan.points(max_range_m=self.config.map.max_range_m), scan.angle_increment,
                               self._base2laser, VOXEL_M) if self.cfg.scan_to_scan else None)
        if self._x is None:
            self._start(scan)
        elif self._searching and self.counters.scans_processed - self._searched_at >= self.cfg.global_retry_scans:
            self._search(scan)
        else:
            # Predict with the increment since the last scan (seed 000 eqs. 10-11)
            delta, q = increment_with_covariance(*self._last_odom, odom, odom_unc, self._noise)
            delta, q = self._with_scan_match(current, delta, q)
            j1, j2 = compose_jacobians(self._x, delta)
            x_pred = compose(self._x, delta)
            p_pred = j1 @ self._p @ j1.T + j2 @ q @ j2.T
            if self._searching:     # no fix yet: odometry alone until the next global try
                self._x = x_pred
            else:
                self._x, self._p = self._correct(scan, x_pred, p_pred)
                self._check_lost()
        self.counters.timings_s["matching"] += time.perf_counter() - t0
        self._last_odom = (np.asarray(odom, float), odom_unc)
        self._last_scan = current
        self._record(scan)

    def _with_scan_match(self, current: OrientedScan | None, delta: np.ndarray, q: np.ndarray):
        """The odometry increment fused with the scan matched against the previous scan (CI, seed 000)."""
        previous = self._last_scan
        if previous is None or current is None:
            return delta, q
        params = _icp_params(self.cfg)
        if min(previous.size, current.size) < params.min_inliers:
            return delta, q
        try:
            r = match(current.points, assemble_reference(np.zeros((1, 3)), [previous], 0.5 * VOXEL_M), delta, params)
        except DegenerateMatch:
            return delta, q
        gates = self.config.scan_matching     # the mapping pipeline's acceptance of a scan match
        if r.inlier_ratio < gates.min_inlier_ratio or r.rmse_m > gates.max_rmse_m:
            return delta, q
        self.counters.scan_matches += 1
        fused = covariance_intersection(delta, inverse_psd(q), r.pose, r.information / self.cfg.covariance_inflation,
                                        CiCriterion.trace)
        return fused.mean, fused.covariance

    def _start(self, scan: LaserScan) -> None:
        cfg = self.cfg
        p0 = np.diag([cfg.initial_sigma_m ** 2, cfg.initial_sigma_m ** 2, cfg.initial_sigma_rad ** 2])
        if cfg.initial_pose is not None:
            x0 = np.array([cfg.initial_pose.x, cfg.initial_pose.y, cfg.initial_pose.theta])
            self._x, self._p = self._correct(scan, x0, p0)
            return
        self._search(scan)

    def _search(self, scan: LaserScan) -> None:
        """Global localisation on this scan; a fix ends the search, anything less leaves it on."""
        cfg = self.cfg
        self.counters.global_localisations += 1
        self._searching, self._searched_at = True, self.counters.scans_processed
        try:
            found = localise_globally(self.map, scan, self._base2laser, cfg)
        except CairnError as exc:
            log.warning("global localisation failed: %s", exc)
            self.counters.match_failures += 1
            if self._x is None:
                self._x, self._p = np.zeros(3), UNKNOWN_POSE_COVARIANCE.copy()
            return
        self._last_quality = {"matcher": found.matcher, **found.quality}
        self._x, self._p = found.pose, found.covariance
        fixed = (found.quality.get("inlier_ratio", 0.0) >= cfg.global_fix_inlier_ratio if found.matcher == "icp"
                 else found.usable)
        if fixed:
            self._searching = False
            self.counters.global_fix_scan = self.counters.scans_processed
        else:
            # Not certain: carried by odometry from the best guess, with an uncertainty that no map
            # match will be gated against, until the next try
            self._p = UNKNOWN_POSE_COVARIANCE.copy()

    def _check_lost(self) -> None:
        """After ``lost_after_scans`` scans in a row without a usable map match, search globally again."""
        limit = self.cfg.lost_after_scans
        if limit and self._unmatched >= limit:
            log.warning("no usable map match for %d scans: localising globally again", self._unmatched)
            self.counters.relocalisations += 1
            self._unmatched = 0
            self._searching = True
            self._searched_at = self.counters.scans_processed - self.cfg.global_retry_scans   # at the next scan
            self._p = UNKNOWN_POSE_COVARIANCE.copy()

    def _correct(self, scan: LaserScan, x_pred: np.ndarray, p_pred: np.ndarray):
        """Match the scan from the prediction and fuse it if it is good and consistent."""
        sigma = math.sqrt(max(p_pred[0, 0], p_pred[1, 1]))
        try:
            m = match_scan(self.map, scan, self._base2laser, x_pred, self.cfg, sigma)
        except CairnError as exc:
            log.debug("scan %s not matched: %s", scan.stamp, exc)
            self.counters.match_failures += 1
            self._unmatched += 1
            return x_pred, p_pred
        self._last_quality = {"matcher": m.matcher, **m.quality}
        if not m.usable:
            self.counters.matches_poor += 1
            self._unmatched += 1
            return x_pred, p_pred
        x, p, chi2 = kalman_fuse(x_pred, p_pred, m.pose, m.covariance)
        if chi2 > self.cfg.gate_chi2:
            self.counters.matches_gated += 1
            self._unmatched += 1
            return x_pred, p_pred
        self.counters.matches_used += 1
        self._unmatched = 0
        return x, p

    def _record(self, scan: LaserScan) -> None:
        self._stamps.append(scan.stamp)
        self._poses.append(self._x.copy())
        self._covs.append(self._p.copy())
        self.counters.scans_processed += 1
        if self._kf_index:
            last = self._poses[self._kf_index[-1]]
            d = self._x - last
            if math.hypot(d[0], d[1]) < KEYFRAME_M and abs(float(wrap_angle(d[2]))) < KEYFRAME_RAD:
                return
        self._kf_index.append(len(self._stamps) - 1)
        self._kf_points.append(scan.points(max_range_m=self.config.map.max_range_m))

    # ----------------------------------------------------------------- output
    def status(self) -> dict:
        c = self.counters
        return {
            "mode": "localisation",
            "map_id": self.cfg.map_id,
            "odometry_received": self._input.odometry_received,
            "scans_received": self._input.scans_received,
            "scans_processed": c.scans_processed,
            "scans_pending": self._input.scans_pending,
            "scans_without_odometry": self._input.scans_without_odometry,
            "keyframes": len(self._kf_index),
            "last_stamp": self._stamps[-1] if self._stamps else None,
            "localisation": {"scan_matches": c.scan_matches, "matches_used": c.matches_used,
                             "matches_poor": c.matches_poor, "matches_gated": c.matches_gated,
                             "match_failures": c.match_failures, "global_localisations": c.global_localisations,
                             "global_fix_scan": c.global_fix_scan, "searching": self._searching,
                             "relocalisations": c.relocalisations,
                             "last_match": self._last_quality},
            "spots_ignored": c.spots_ignored,
            "timings_s": {k: round(v, 4) for k, v in c.timings_s.items()},
        }

    def snapshot(self, with_covariance: bool = False) -> Snapshot:
        """Every processed scan's pose (and covariance: the filter always has it), scans for maps."""
        self._version += 1
        if not self._stamps:
            s = Snapshot.empty(self._base2laser)
            return Snapshot(**{**s.__dict__, "version": self._version, "status": self.status()})
        return Snapshot(version=self._version, stamps=np.asarray(self._stamps), poses=np.asarray(self._poses),
                        covariances=np.asarray(self._covs), keyframe_index=np.asarray(self._kf_index, dtype=int),
                        keyframe_points=tuple(self._kf_points), base2laser=self._base2laser.copy(),
                        status=self.status())
