"""A vector map of walls from a snapshot: line landmarks and their GeoJSON.

Each keyframe's returned beams are cut into line segments in the laser frame
(frontends.lines), carried into the map frame by the keyframe's laser pose, and
associated in keyframe order into global landmarks (frontends.line_association).
It reads only the published snapshot, so it is deterministic and can run in a
request thread.

    landmarks = line_map_from_snapshot(snapshot)
    collection = to_geojson(landmarks)        # a GeoJSON FeatureCollection, map frame, m
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cairn.frontends.line_association import (AssociationParams, LineLandmark, LineMap, line_difference,
                                        segment_distance)
from cairn.frontends.lines import ExtractionParams, LineSegment, extract_segments, normalise_line, transform_segment
from cairn.frontends.pose2d import compose
from cairn.graph.snapshot import Snapshot

# Uncertainty of one keyframe's pose relative to the previous one, as the adjacent-frame gate
# sees it. The snapshot's marginals are absolute (they grow with distance from the anchor), so a
# small constant models the relative error of an optimised trajectory better.
POSE_SIGMA_XY_M = 0.02
POSE_SIGMA_THETA_RAD = math.radians(0.5)


@dataclass(frozen=True)
class LineMapParams:
    """Which landmarks a line map keeps: seen at least ``min_observations`` times or longer than
    ``min_length_m`` (m)."""

    min_observations: int = 2
    min_length_m: float = 0.5


ASSOCIATION_POSE_COV = np.diag([POSE_SIGMA_XY_M ** 2, POSE_SIGMA_XY_M ** 2, POSE_SIGMA_THETA_RAD ** 2])


def scan_segments(points_laser: np.ndarray, angle_increment: float, min_length_m: float = 0.0,
                  params: ExtractionParams = ExtractionParams()) -> list[LineSegment]:
    """Line segments of one keyframe's beam-ordered returns (m, 2), laser frame, m; those shorter
    than ``min_length_m`` dropped."""
    pts = np.asarray(points_laser, float).reshape(-1, 2)
    ranges = np.hypot(pts[:, 0], pts[:, 1])
    if min_length_m > params.min_length_m:
        params = replace(params, min_length_m=min_length_m)
    return extract_segments(pts, ranges, angle_increment, params)


def associate_segments(line_map: LineMap, segments: list[LineSegment], laser2map) -> dict[int, int]:
    """{segment index: landmark id} of one keyframe's segments (laser frame), seen from laser2map (3,)."""
    # Laser frame -> map frame for association: the segment is given in the laser frame, a2b = laser2map
    return line_map.observe([transform_segment(seg, laser2map) for seg in segments], ASSOCIATION_POSE_COV, laser2map)


def observe_keyframe(line_map: LineMap, points_laser: np.ndarray, angle_increment: float, laser2map,
                     params: ExtractionParams = ExtractionParams(), min_length_m: float = 0.0):
    """Segments of one keyframe's returns and their landmark ids.

    points_laser (m, 2) beam-ordered returns, laser frame, m; laser2map (3,).
    Returns (segments in the laser frame, {segment index: landmark id}).
    """
    segments = scan_segments(points_laser, angle_increment, min_length_m, params)
    return segments, associate_segments(line_map, segments, laser2map)


def line_map_from_snapshot(snapshot: Snapshot, params: ExtractionParams = ExtractionParams(),
                           association: AssociationParams = AssociationParams(),
                           keep: LineMapParams = LineMapParams()) -> list[LineLandmark]:
    """Line landmarks (map frame, m / rad) of a snapshot's keyframes, in id order.

    Keyframes are fed in order, so the same snapshot always gives the same landmarks and ids.
    """
    poses = np.asarray(snapshot.keyframe_poses, float).reshape(-1, 3)
    if poses.shape[0] != len(snapshot.keyframe_points):
        raise ValueError(f"{poses.shape[0]} keyframe poses but {len(snapshot.keyframe_points)} point sets")
    laser2map = compose(poses, np.broadcast_to(np.asarray(snapshot.base2laser, float), poses.shape))
    # Adjacent-frame association only: matching every segment against the whole map is
    # quadratic in Python; re-observed walls are fused afterwards, vectorised
    line_map = LineMap(replace(association, match_map=False))
    for pose, points in zip(laser2map, snapshot.keyframe_points):
        pts = np.asarray(points, float).reshape(-1, 2)
        observe_keyframe(line_map, pts, beam_increment(pts), pose, params)
    landmarks = merge_duplicates(line_map.landmarks, association)
    return [lm for lm in landmarks
            if lm.n_observations >= keep.min_observations or _length_m(lm) > keep.min_length_m]


def merge_duplicates(landmarks: list[LineLandmark], association: AssociationParams = AssociationParams()
                     ) -> list[LineLandmark]:
    """Fuse landmarks that are one wall: the association's gates pass between them.

    Frame-to-frame association starts a second landmark when a wall is seen again from
    elsewhere (through a doorway, after a room, after the previous frame lost it); both then
    describe the same line. Each group of landmarks linked by passing pairs is fused in id
    order: the lowest id survives with the fused (ρ, α), the union of the extents and the
    summed observations. Repeated until nothing merges (fused extents may meet new neighbours).
    """
    out = list(landmarks)
    floor = np.diag([association.floor_sigma_rho_m ** 2, association.floor_sigma_alpha_rad ** 2])
    while len(out) > 1:
        parent = list(range(len(out)))

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i, j in _candidate_pairs(out, association):
            ri, rj = root(i), root(j)
            if ri != rj and _same_wall(out[ri], out[rj], association, floor):
                parent[max(ri, rj)] = min(ri, rj)
        groups: dict[int, list[int]] = {}
        for i in range(len(out)):
            groups.setdefault(root(i), []).append(i)
        if len(groups) == len(out):
            break
        fused = []
        for members in groups.values():
            lm = out[members[0]]
            for k in members[1:]:
                lm = _fuse(lm, out[k])
            fused.append(lm)
        out = sorted(fused, key=lambda lm: lm.id)
    return out


def _candidate_pairs(landmarks: list[LineLandmark], association: AssociationParams) -> list[tuple[int, int]]:
    """Pairs (i < j) whose normals pass the angle gate and whose lines are close (vectorised).

    For nearly parallel lines, |ρ_i - ρ_j| bounds how far apart they are near the origin's foot
    point; the exact eq. (15) distance and the Mahalanobis gate run on these pairs only.
    """
    alpha = np.array([lm.alpha for lm in landmarks])
    rho = np.array([lm.rho for lm in landmarks])
    normals = np.column_stack([np.cos(alpha), np.sin(alpha)])
    cos_d = normals @ normals.T
    signed = np.where(cos_d < 0.0, -1.0, 1.0)   # -1: the same line with its normal flipped (ρ near 0)
    close = (np.abs(cos_d) >= math.cos(association.max_angle_rad)) & (
        np.abs(rho[:, None] - signed * rho[None, :]) <= association.max_distance_m + 1e-9)
    # Extents overlapping (within the gap) along the first landmark's direction
    i, j = np.nonzero(np.triu(close, k=1))
    ends = np.stack([lm.endpoints for lm in landmarks])             # (n, 2, 2)
    tangents = np.column_stack([-normals[:, 1], normals[:, 0]])     # (n, 2)
    s_i = np.sort(np.einsum("kpd,kd->kp", ends[i], tangents[i]), axis=1)
    s_j = np.sort(np.einsum("kpd,kd->kp", ends[j], tangents[i]), axis=1)
    gap = np.maximum(s_i[:, 0], s_j[:, 0]) - np.minimum(s_i[:, 1], s_j[:, 1])
    keep = gap <= association.max_gap_m
    return list(zip(i[keep].tolist(), j[keep].tolist()))


def _same_wall(a: LineLandmark, b: LineLandmark, association: AssociationParams, floor: np.ndarray) -> bool:
    seg_a, seg_b = a.as_segment(), b.as_segment()
    if max(segment_distance(seg_a, seg_b, association.max_gap_m),
           segment_distance(seg_b, seg_a, association.max_gap_m)) > association.max_distance_m:
        return False
    innovation = line_difference(seg_b, seg_a)
    if abs(innovation[1]) > association.max_angle_rad:
        return False
    cov = _flipped_cov(a, b) + a.covariance + floor
    return float(innovation @ np.linalg.solve(cov, innovation)) <= association.gate_chi2


def _flipped_cov(ref: LineLandmark, other: LineLandmark) -> np.ndarray:
    """other's (ρ, α) covariance written in ref's orientation (cross terms flip with ρ)."""
    if abs(math.remainder(other.alpha - ref.alpha, 2 * math.pi)) > math.pi / 2:
        return np.diag([-1.0, 1.0]) @ other.covariance @ np.diag([-1.0, 1.0])
    return other.covariance


def _fuse(a: LineLandmark, b: LineLandmark) -> LineLandmark:
    """Information-form fusion of b's line into a's, extents united along the fused line."""
    innovation = line_difference(b.as_segment(), a.as_segment())
    cov_b = _flipped_cov(a, b)
    cov = np.linalg.inv(np.linalg.inv(a.covariance) + np.linalg.inv(cov_b))
    delta = cov @ np.linalg.solve(cov_b, innovation)
    raw_rho = a.rho + float(delta[0])
    rho, alpha = normalise_line(raw_rho, a.alpha + float(delta[1]))
    if raw_rho < 0.0:
        cov = np.diag([-1.0, 1.0]) @ cov @ np.diag([-1.0, 1.0])
    n = np.array([math.cos(alpha), math.sin(alpha)])
    t = np.array([-n[1], n[0]])
    s = np.concatenate([a.endpoints @ t, b.endpoints @ t])
    ends = rho * n + np.array([s.min(), s.max()])[:, None] * t
    return LineLandmark(min(a.id, b.id), rho, alpha, ends, a.n_observations + b.n_observations,
                        0.5 * (cov + cov.T))


def beam_increment(points: np.ndarray) -> float:
    """The scan's angular step (rad) estimated from beam-ordered points (n, 2).

    Snapshots keep only returned beams, so consecutive bearings differ by whole multiples of
    the step; the smallest positive difference is the step itself.
    """
    if points.shape[0] < 2:
        return 0.0
    steps = np.abs(np.diff(np.unwrap(np.arctan2(points[:, 1], points[:, 0]))))
    steps = steps[steps > 1e-9]
    return float(steps.min()) if steps.size else 0.0


def to_geojson(landmarks: list[LineLandmark]) -> dict:
    """A GeoJSON FeatureCollection: one LineString per landmark, map frame, metres.

    Properties: id, rho (m), alpha (rad), endpoints [[x, y], [x, y]] (m), observations,
    covariance of (ρ, α) as a 2x2 nested list (m², m·rad, rad²).
    """
    features = []
    for lm in landmarks:
        ends = [[float(v) for v in p] for p in np.asarray(lm.endpoints, float)]
        features.append({
            "type": "Feature",
            "id": int(lm.id),
            "geometry": {"type": "LineString", "coordinates": ends},
            "properties": {
                "id": int(lm.id), "rho": float(lm.rho), "alpha": float(lm.alpha), "endpoints": ends,
                "observations": int(lm.n_observations),
                "covariance": [[float(v) for v in row] for row in np.asarray(lm.covariance, float)],
            },
        })
    return {"type": "FeatureCollection",
            "properties": {"frame": "map", "units": "m", "angle_units": "rad", "landmarks": len(features)},
            "features": features}


def landmark_endpoints(landmarks: list[LineLandmark]) -> np.ndarray:
    """(n, 2, 2) endpoints of the landmarks, map frame, m (for drawing)."""
    if not landmarks:
        return np.zeros((0, 2, 2))
    return np.stack([np.asarray(lm.endpoints, float) for lm in landmarks])


def _length_m(lm: LineLandmark) -> float:
    return float(np.hypot(*(lm.endpoints[1] - lm.endpoints[0])))


__all__ = ["ASSOCIATION_POSE_COV", "associate_segments", "observe_keyframe", "scan_segments", "LineMapParams", "merge_duplicates", "POSE_SIGMA_THETA_RAD", "POSE_SIGMA_XY_M", "beam_increment",
           "landmark_endpoints", "line_map_from_snapshot", "to_geojson"]
