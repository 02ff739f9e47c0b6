"""What a run on an exact-truth world is scored by, beyond the trajectory: wall error and NEES.

*Wall error*: every return of every keyframe (the points a map is drawn from), placed by the
estimated keyframe poses after the ATE's SE(2) alignment (the estimate's frame carried onto the
truth's), and its distance to the nearest true surface (segment or circle). The median and the
90th percentile are the figures. The same returns placed by the *true* poses give the floor: what
range noise, mixed pixels and stray returns alone make of it.

*NEES* (normalised estimation error squared) of each edge of the pose graph against the truth:
for a relative-pose edge i→j with measurement z and information Λ (GTSAM's tangent space at z),
e = Log(z⁻¹ ∘ (x_i⁻¹ ∘ x_j)) with the true poses, NEES = eᵀ Λ e. For an honest covariance its mean
is the edge's dimension: 3, or 2 for an edge that leaves a direction free (a corridor loop; the
dimension counts the information's eigen-directions with sigma under 10 m or rad). For a line
factor, the error of the measured laser-frame line (ρ, α) against the true wall seen from the
true pose (graph.line_factors.line_error) under the factor's covariance (the segment's plus the
floor), dimension 2.
"""
from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from cairn.bench.world_geometry import Geometry, nearest_primitive
from cairn.frontends.pose2d import between, compose, invert, transform_points

FREE_SIGMA = 10.0        # an information eigen-direction with a larger sigma (m or rad) is left free
OUTLIER_QUANTILE = 0.99  # an edge beyond this chi-square quantile of its dimension is an outlier
SAMPLES_PER_SEGMENT = 9  # points along a sighting's segment that vote for its true wall


# -- wall error ------------------------------------------------------------------------

@dataclass(frozen=True)
class WallError:
    """Distance of the map's returns to the true surfaces: median and 90th percentile, m."""

    returns: int
    median_m: float
    p90_m: float

    def as_dict(self) -> dict:
        return {"returns": self.returns, "median_m": self.median_m, "p90_m": self.p90_m}


def map_returns(keyframe_poses, keyframe_points, base2laser) -> np.ndarray:
    """Every keyframe's returns (laser frame) placed by its base pose (k, 3) ∘ base2laser: (n, 2), m."""
    laser_poses = compose(np.asarray(keyframe_poses, float), np.broadcast_to(base2laser, (len(keyframe_poses), 3)))
    parts = [transform_points(lp, pts) for lp, pts in zip(laser_poses, keyframe_points) if len(pts)]
    return np.concatenate(parts) if parts else np.zeros((0, 2))


def wall_error(geometry: Geometry, keyframe_poses, keyframe_points, base2laser) -> WallError:
    """Wall error of the returns placed by ``keyframe_poses`` (k, 3), already in the truth's frame."""
    pts = map_returns(keyframe_poses, keyframe_points, base2laser)
    if not len(pts):
        return WallError(0, math.nan, math.nan)
    d, _ = nearest_primitive(geometry, pts)
    return WallError(len(pts), float(np.median(d)), float(np.percentile(d, 90)))


# -- NEES of pose edges -------------------------------------------------------------------

def pose2_log(poses) -> np.ndarray:
    """GTSAM's Pose2 Logmap of poses (n, 3): tangent vectors (n, 3) (v_x, v_y, ω)."""
    p = np.atleast_2d(np.asarray(poses, float))
    x, y, w = p[:, 0], p[:, 1], p[:, 2]
    c1, s = np.cos(w) - 1.0, np.sin(w)
    det = c1 * c1 + s * s
    # p = R(π/2) (Rᵀ t - t); v = w / det * p   (GTSAM Pose2::Logmap)
    ux, uy = (c1 + 1.0) * x + s * y - x, -s * x + (c1 + 1.0) * y - y
    small = np.abs(w) < 1e-10
    scale = np.where(small, 0.0, w / np.where(small, 1.0, det))
    vx, vy = np.where(small, x, -scale * uy), np.where(small, y, scale * ux)
    return np.column_stack([vx, vy, w])


def edge_nees(i, j, measurement, information, true_poses) -> tuple[np.ndarray, np.ndarray]:
    """NEES (m,) and dimension (m,) of relative-pose edges i→j (m,) with measurements (m, 3) and
    information (m, 3, 3), against true keyframe poses (k, 3)."""
    i, j = np.asarray(i, int), np.asarray(j, int)
    z = np.asarray(measurement, float).reshape(-1, 3)
    info = np.asarray(information, float).reshape(-1, 3, 3)
    truth = between(true_poses[i], true_poses[j])
    e = pose2_log(compose(invert(z), truth))
    nees = np.einsum("ni,nij,nj->n", e, 0.5 * (info + info.transpose(0, 2, 1)), e)
    dof = (np.linalg.eigvalsh(info) > FREE_SIGMA ** -2).sum(axis=1)
    return nees, dof


def pose_edge_rows(edges, true_keyframe_poses) -> list[dict]:
    """One row per relative-pose edge of a snapshot (graph.snapshot.Edge / FactorRecord): kind, NEES, dim."""
    edges = list(edges)
    if not edges:
        return []
    nees, dof = edge_nees([e.i for e in edges], [e.j for e in edges], [e.measurement for e in edges],
                          [e.information for e in edges], np.asarray(true_keyframe_poses, float))
    return [{"kind": e.kind, "nees": float(n), "dof": int(d)} for e, n, d in zip(edges, nees, dof)]


# -- NEES of line factors -------------------------------------------------------------------

@dataclass(frozen=True)
class LineSighting:
    """One pose–line factor as the pipeline made it: keyframe ``node`` saw a wall as the laser-frame
    line ``measured`` (ρ m, α rad) with covariance (2, 2), plus the floor sigmas (ρ m, α rad)."""

    node: int
    landmark: int
    measured: np.ndarray
    covariance: np.ndarray
    floor_sigmas: tuple


class LineSightingLog:
    """Records the line sightings a pose graph receives, by wrapping its ``add_line_observation``.

    The pipeline keeps no record of its line factors' measurements (FactorRecord covers only
    relative-pose edges), so they are taken as they go in.
    """

    def __init__(self, graph):
        self.sightings: list[LineSighting] = []
        original = graph.add_line_observation
        signature = inspect.signature(original)

        def record(*args, **kwargs):
            a = signature.bind(*args, **kwargs)
            a.apply_defaults()
            self.sightings.append(LineSighting(int(a.arguments["i"]), int(a.arguments["k"]),
                                               np.array(a.arguments["measured"], float),
                                               np.array(a.arguments["covariance"], float),
                                               tuple(float(v) for v in a.arguments["floor_sigmas"])))
            return original(*args, **kwargs)

        graph.add_line_observation = record


def true_wall_line(segment: np.ndarray) -> np.ndarray:
    """Map-frame (ρ ≥ 0, α) of the line through a segment (4,)."""
    x0, y0, x1, y1 = (float(v) for v in segment)
    alpha = math.atan2(x1 - x0, -(y1 - y0))             # a normal: the direction turned +90°
    rho = math.cos(alpha) * x0 + math.sin(alpha) * y0
    if rho < 0:
        rho, alpha = -rho, alpha + math.pi
    return np.array([rho, math.remainder(alpha, 2 * math.pi)])


def line_rows(sightings, keyframe_points, true_keyframe_poses, base2laser, geometry: Geometry,
              angle_increment_rad: float, min_length_m: float) -> list[dict]:
    """One row per line sighting: NEES of its measured line against the true wall, dimension 2.

    The sighting's segment is found again among the keyframe's extracted segments (the pipeline's
    own extraction, deterministic); its true wall is the plan line (collinear plan segments are
    one line) nearest to most of ``SAMPLES_PER_SEGMENT`` points along it, placed by the true laser
    pose. A sighting whose segment is not found again has no row.
    """
    from cairn.graph.line_factors import line_error
    from cairn.graph.line_map import scan_segments

    if not sightings:
        return []
    walls = Geometry(geometry.segments, geometry.glass, np.zeros((0, 3)))
    base2laser = np.asarray(base2laser, float)
    segments_of: dict[int, list] = {}
    found, samples = [], []
    t = np.linspace(0.0, 1.0, SAMPLES_PER_SEGMENT)[:, None]
    for s in sightings:
        if s.node not in segments_of:
            segments_of[s.node] = scan_segments(keyframe_points[s.node], angle_increment_rad, min_length_m)
        seg = next((g for g in segments_of[s.node]
                    if abs(g.rho - s.measured[0]) < 1e-9 and abs(g.alpha - s.measured[1]) < 1e-9), None)
        if seg is None:
            continue
        along = seg.endpoints[0] + t * (seg.endpoints[1] - seg.endpoints[0])
        found.append(s)
        samples.append(transform_points(compose(true_keyframe_poses[s.node], base2laser), along))
    if not found:
        return []
    _, index = nearest_primitive(walls, np.concatenate(samples))
    # Collinear plan segments (a wall broken by doors, pallets side by side) vote as one line
    lines = np.array([true_wall_line(seg) for seg in walls.segments])
    # One key per line whatever the segments' directions: normal angle in [0, π), signed ρ
    angle = np.mod(lines[:, 1], np.pi)
    signed = np.where(np.isclose(np.mod(lines[:, 1], 2 * np.pi), angle), lines[:, 0], -lines[:, 0])
    key = np.round(np.column_stack([signed / 1e-3, angle / 1e-4])).astype(np.int64)
    line_id = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)
    rows = []
    for s, idx in zip(found, index.reshape(len(found), SAMPLES_PER_SEGMENT)):
        votes = line_id[idx]
        wall = int(idx[votes == np.bincount(votes).argmax()][0])
        e = line_error(true_keyframe_poses[s.node], base2laser, lines[wall], s.measured)
        cov = s.covariance + np.diag(np.square(s.floor_sigmas))
        rows.append({"kind": "line", "nees": float(e @ np.linalg.solve(cov, e)), "dof": 2})
    return rows


# -- summaries ---------------------------------------------------------------------------------

def summarise_nees(rows) -> dict[str, dict]:
    """Per edge kind: edges, mean dimension, mean NEES, mean NEES over mean dimension (1 = honest),
    median NEES over its chi-square median, share beyond the 99 % chi-square quantile."""
    out = {}
    for kind in sorted({r["kind"] for r in rows}):
        nees = np.array([r["nees"] for r in rows if r["kind"] == kind])
        dof = np.array([r["dof"] for r in rows if r["kind"] == kind])
        ok = dof > 0
        if not ok.any():
            continue
        nees, dof = nees[ok], dof[ok]
        out[kind] = {"edges": int(len(nees)), "dof": float(dof.mean()), "mean_nees": float(nees.mean()),
                     "ratio": float(nees.sum() / dof.sum()),
                     "median_ratio": float(np.median(nees / chi2.median(dof))),
                     "outliers": float(np.mean(nees > chi2.ppf(OUTLIER_QUANTILE, dof)))}
    return out


__all__ = ["LineSighting", "LineSightingLog", "WallError", "edge_nees", "line_rows", "map_returns", "pose2_log",
           "pose_edge_rows", "summarise_nees", "true_wall_line", "wall_error"]
