"""Segment-to-landmark association through a global look-up table (seed 000 §3.2, eq. 15, Table 1).

Each frame's segments (already in the map frame) are first matched to the
*previous* frame's segments by a segment distance (eq. 15); a match inherits the
previous segment's global landmark id, so ids chain through the frames as in
Table 1. A segment the previous frame cannot explain is tried against the map's
landmarks (a wall seen again after an occlusion), and otherwise becomes a new
landmark. Every candidate must also pass a Mahalanobis gate on (ρ, α) whose
covariance adds the segment's, the reference's and the pose uncertainty.

    line_map = LineMap()
    ids = line_map.observe(segments_in_map, pose_cov, sensor_pose)   # {segment index: landmark id}
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cairn.frontends.errors import FrontendError
from cairn.frontends.lines import LineSegment, line_pose_jacobian, normalise_line
from cairn.frontends.pose2d import wrap_angle

CHI2_2DOF_99 = 9.21   # 99 % quantile of χ² with 2 degrees of freedom


@dataclass(frozen=True)
class AssociationParams:
    """Gates of :class:`LineMap`; lengths in m, angles in rad.

    max_distance_m       eq. 15 threshold: largest distance of a segment's endpoints from the other's line
    max_angle_rad        largest angle between the two lines
    max_gap_m            largest gap between the two extents along the line (0 = must overlap)
    gate_chi2            Mahalanobis gate on the (ρ, α) difference
    floor_sigma_rho_m,   added in quadrature to the gate's covariance for what the range noise
    floor_sigma_alpha_rad  does not model (rough walls, a corner point in a fit)
    match_map            try the map's landmarks when the previous frame has no match
    """

    max_distance_m: float = 0.3
    max_angle_rad: float = math.radians(10.0)
    max_gap_m: float = 0.5
    gate_chi2: float = CHI2_2DOF_99
    floor_sigma_rho_m: float = 0.02
    floor_sigma_alpha_rad: float = math.radians(1.0)
    match_map: bool = True


@dataclass
class LineLandmark:
    """A wall in the map frame: its line, extent, observation count and (ρ, α) covariance."""

    id: int
    rho: float
    alpha: float
    endpoints: np.ndarray = field(repr=False)
    n_observations: int
    covariance: np.ndarray = field(repr=False)

    def as_segment(self) -> LineSegment:
        return LineSegment(self.rho, self.alpha, self.endpoints.copy(), self.covariance.copy(),
                           self.n_observations)


class LineMap:
    """Global line landmarks and the association look-up table that feeds them.

    ``lookup_table[k]`` maps frame k's segment indices to global landmark ids (Table 1).
    Deterministic: the same frames in the same order give the same ids.
    """

    def __init__(self, params: AssociationParams = AssociationParams()):
        self.params = params
        self._landmarks: dict[int, LineLandmark] = {}
        self.lookup_table: list[dict[int, int]] = []
        self._previous: list[LineSegment] = []
        self._floor = np.diag([params.floor_sigma_rho_m ** 2, params.floor_sigma_alpha_rad ** 2])

    @property
    def landmarks(self) -> list[LineLandmark]:
        """Landmarks in id order."""
        return [self._landmarks[i] for i in sorted(self._landmarks)]

    def landmark(self, landmark_id: int) -> LineLandmark:
        return self._landmarks[landmark_id]

    def __len__(self) -> int:
        return len(self._landmarks)

    def observe(self, segments: list[LineSegment], pose_cov: np.ndarray | None = None,
                sensor_pose=(0.0, 0.0, 0.0)) -> dict[int, int]:
        """Associate one frame's segments (map frame) and update the map; returns {segment index: id}.

        pose_cov     (3, 3) uncertainty of the frame's pose (x m, y m, θ rad) relative to the frame
                     the references were seen from (the previous frame's, for adjacent matching);
                     None for none
        sensor_pose  (3,) the sensor's pose in the map frame; the pose's rotation error turns the
                     lines about it
        """
        pose = np.asarray(sensor_pose, float)
        if pose.shape != (3,):
            raise FrontendError(f"sensor_pose must be (x, y, theta), got shape {pose.shape}")
        p_cov = np.zeros((3, 3)) if pose_cov is None else np.asarray(pose_cov, float)
        if p_cov.shape != (3, 3):
            raise FrontendError(f"pose_cov must be (3, 3), got shape {p_cov.shape}")
        previous_ids = self.lookup_table[-1] if self.lookup_table else {}
        table: dict[int, int] = {}
        for j, seg in enumerate(segments):
            jac = line_pose_jacobian(seg.rho, seg.alpha, pose)
            meas_cov = seg.covariance + jac @ p_cov @ jac.T
            # Adjacent-frame matching, seed 000 eq. (15)
            best = self._best_match(seg, meas_cov, [(previous_ids[i], prev) for i, prev in
                                                    enumerate(self._previous) if i in previous_ids])
            if best is None and self.params.match_map:
                best = self._best_match(seg, meas_cov, [(lm.id, lm.as_segment()) for lm in self.landmarks])
            if best is None:
                table[j] = self._new_landmark(seg, meas_cov)
            else:
                table[j] = best
                self._update(self._landmarks[best], seg, meas_cov)
        self.lookup_table.append(table)
        self._previous = list(segments)
        return table

    # Steps

    def _best_match(self, seg: LineSegment, meas_cov: np.ndarray,
                    refs: list[tuple[int, LineSegment]]) -> int | None:
        """Landmark id of the reference passing both gates with the smallest Mahalanobis distance."""
        best_id, best_d2 = None, math.inf
        p = self.params
        for lm_id, ref in refs:
            if segment_distance(ref, seg, p.max_gap_m) > p.max_distance_m:
                continue
            d_rho, d_alpha = _line_difference(seg, ref)
            if abs(d_alpha) > p.max_angle_rad:
                continue
            cov = meas_cov + ref.covariance + self._floor
            # innovation' cov^-1 innovation for the 2 x 2 case
            a, b, d = float(cov[0, 0]), float(0.5 * (cov[0, 1] + cov[1, 0])), float(cov[1, 1])
            det = a * d - b * b
            if not det > 0.0:
                continue
            d2 = (d * d_rho * d_rho - 2.0 * b * d_rho * d_alpha + a * d_alpha * d_alpha) / det
            if d2 <= p.gate_chi2 and d2 < best_d2:
                best_id, best_d2 = lm_id, d2
        return best_id

    def _new_landmark(self, seg: LineSegment, meas_cov: np.ndarray) -> int:
        lm_id = len(self._landmarks)
        self._landmarks[lm_id] = LineLandmark(lm_id, seg.rho, seg.alpha, seg.endpoints.copy(), 1,
                                              meas_cov.copy())
        return lm_id

    def _update(self, lm: LineLandmark, seg: LineSegment, meas_cov: np.ndarray) -> None:
        """Fuse the segment's (ρ, α) into the landmark (information form) and extend its extent."""
        d_rho, d_alpha = _line_difference(seg, lm.as_segment())
        # 2 x 2 information fusion in closed form: cov = (L⁻¹ + M⁻¹)⁻¹, delta = cov M⁻¹ innovation
        la, lb, ld = _inverse_2x2(lm.covariance)
        ma, mb, md = _inverse_2x2(meas_cov)
        ca, cb, cd = _inverse_2x2(np.array([[la + ma, lb + mb], [lb + mb, ld + md]]))
        g0, g1 = ma * d_rho + mb * d_alpha, mb * d_rho + md * d_alpha
        raw_rho = lm.rho + ca * g0 + cb * g1
        rho, alpha = normalise_line(raw_rho, lm.alpha + cb * g0 + cd * g1)
        cov = np.array([[ca, cb], [cb, cd]])
        if raw_rho < 0.0:   # ρ changed sign: so do the covariance's cross terms
            cov[0, 1] = cov[1, 0] = -cb
        lm.rho, lm.alpha, lm.covariance = rho, alpha, cov
        # Extent: the union of old and new endpoints along the (updated) line
        c, sn = math.cos(alpha), math.sin(alpha)
        along = [-sn * x + c * y for x, y in lm.endpoints.tolist() + seg.endpoints.tolist()]
        lo, hi = min(along), max(along)
        lm.endpoints = np.array([[rho * c - lo * sn, rho * sn + lo * c], [rho * c - hi * sn, rho * sn + hi * c]])
        lm.n_observations += 1


def _inverse_2x2(m) -> tuple[float, float, float]:
    """(a, b, d) of the inverse [[a, b], [b, d]] of a symmetric 2 x 2 matrix."""
    a, b, d = float(m[0, 0]), 0.5 * float(m[0, 1] + m[1, 0]), float(m[1, 1])
    det = a * d - b * b
    return d / det, -b / det, a / det


def line_difference(seg: LineSegment, ref: LineSegment) -> np.ndarray:
    """(Δρ m, Δα rad) of seg minus ref, with seg written in ref's orientation (ρ may go negative)."""
    return np.array(_line_difference(seg, ref))


def _line_difference(seg: LineSegment, ref: LineSegment) -> tuple[float, float]:
    d_alpha = (seg.alpha - ref.alpha + math.pi) % (2.0 * math.pi) - math.pi
    rho = seg.rho
    if abs(d_alpha) > math.pi / 2:   # the same line with its normal flipped (it passes near the origin)
        d_alpha = (d_alpha + 2.0 * math.pi) % (2.0 * math.pi) - math.pi
        rho = -rho
    return rho - ref.rho, d_alpha


def segment_distance(ref: LineSegment, seg: LineSegment, max_gap_m: float = 0.0) -> float:
    """Seed 000 eq. (15)'s dist(): the larger distance of seg's endpoints from ref's line, m.

    Infinite when the two extents, projected on ref's line, are further apart than ``max_gap_m``.
    """
    c, s = math.cos(ref.alpha), math.sin(ref.alpha)
    (r0x, r0y), (r1x, r1y) = ref.endpoints.tolist()
    (s0x, s0y), (s1x, s1y) = seg.endpoints.tolist()
    # along the line: t = (-sin α, cos α); across it: n = (cos α, sin α)
    a0, a1 = -s * r0x + c * r0y, -s * r1x + c * r1y
    b0, b1 = -s * s0x + c * s0y, -s * s1x + c * s1y
    if max(min(a0, a1), min(b0, b1)) - min(max(a0, a1), max(b0, b1)) > max_gap_m:
        return math.inf
    return max(abs(c * s0x + s * s0y - ref.rho), abs(c * s1x + s * s1y - ref.rho))


__all__ = ["AssociationParams", "CHI2_2DOF_99", "LineLandmark", "LineMap", "line_difference",
           "segment_distance"]
