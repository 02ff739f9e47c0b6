"""Camera spots in the pose graph: anchoring each spot to a keyframe, putting it on a wall, its factor.

A spot is measured at its own stamp, usually between keyframes. It hangs from the keyframe of the
last scan at or before that stamp, at the offset ``rel`` (the scan's pose in its keyframe, then
odometry up to the spot's stamp), so its factor is on that keyframe's ``X(k)``:

    pose = X(k) ∘ rel,   H_X = H_pose · Ad(rel⁻¹)      (right perturbation: X Exp(δ) rel = X rel Exp(Ad(rel⁻¹) δ))

The wall it lies on is found at the current estimate: the triangulated spot (frontends.spots) is
carried into the map and the one known wall within the gate is taken (``spots.walls`` of the
session config); then the factor is seed 001's direct measurement model h(x) on (u, v, l). Without
a known wall map, and with line landmarks on, the spot-on-line factor ties it to the landmark it
falls on. A spot with no wall stays in the record (``GET /spots``) without a factor.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from cairn.frontends.pose2d import compose
from cairn.frontends.spots import SpotMeasurement, SpotPoint, SpotRig, nearest_wall, triangulate, wall_lines
from cairn.graph.config import SpotConfig
from cairn.graph.line_factors import landmark_line
from cairn.graph.spot_factors import FactorTimer, spot_error, spot_noise, spot_wall_error, spot_wall_noise


@dataclass(frozen=True)
class SpotRecord:
    """One processed spot.

    node, rel        the keyframe it hangs from and the base pose at its stamp in that keyframe (3,)
    point            the triangulated spot, base frame at its stamp
    wall             index into the session's ``spots.walls`` it was put on, or None
    landmark         line landmark id it was put on, or None
    """

    stamp: float
    measurement: SpotMeasurement
    sigma_px: float
    sigma_range_m: float
    node: int
    rel: np.ndarray
    point: SpotPoint
    wall: int | None
    landmark: int | None

    @property
    def has_factor(self) -> bool:
        return self.wall is not None or self.landmark is not None

    def to_map(self, keyframe_pose) -> dict:
        """The spot in the map frame at the keyframe's estimate: point (3,) m, covariance (3, 3) m²."""
        base2map = compose(np.asarray(keyframe_pose, float), self.rel)
        c, s = math.cos(base2map[2]), math.sin(base2map[2])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        point = rot @ self.point.point_base + np.array([base2map[0], base2map[1], 0.0])
        m = self.measurement
        return {"stamp": self.stamp, "laser_id": m.laser_id, "u": m.u_px, "v": m.v_px, "range": m.range_m,
                "point": point.tolist(), "covariance": (rot @ self.point.covariance @ rot.T).tolist(),
                "wall": self.wall, "landmark": self.landmark, "factor": self.has_factor}


def _offset_pose(values: gtsam.Values, key: int, rel: gtsam.Pose2):
    """(x, y, θ) of X(key) ∘ rel, and Ad(rel⁻¹) (3, 3) to carry a Jacobian back onto X(key)."""
    p = values.atPose2(key).compose(rel)
    return (p.x(), p.y(), p.theta()), rel.inverse().AdjointMap()


def direct_spot_factor(pose_key: int, rel, rig: SpotRig, spot: SpotMeasurement, wall_line,
                       noise: gtsam.noiseModel.Base, timer: FactorTimer | None = None) -> gtsam.CustomFactor:
    """Seed 001 eq. (3.24) on X(k) ∘ rel: h(pose) - (u, v, l) for a spot on the wall (ρ, α)."""
    rel = gtsam.Pose2(*map(float, rel))
    wall_line = np.asarray(wall_line, float).copy()

    def evaluate(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        t0 = time.perf_counter()
        pose, adjoint = _offset_pose(values, this.keys()[0], rel)
        if H is None:
            e = spot_error(pose, rig, spot, wall_line)
        else:
            e, h_pose = spot_error(pose, rig, spot, wall_line, jacobians=True)
            H[0] = h_pose @ adjoint
        if timer is not None:
            timer.seconds += time.perf_counter() - t0
            timer.calls += 1
        return e

    return gtsam.CustomFactor(noise, [pose_key], evaluate)


def offset_spot_on_line_factor(pose_key: int, line_key: int, rel, point_base_xy, noise: gtsam.noiseModel.Base,
                               timer: FactorTimer | None = None) -> gtsam.CustomFactor:
    """The triangulated spot (base plane at X(k) ∘ rel) on the line landmark L (a Pose2, graph.line_factors)."""
    rel = gtsam.Pose2(*map(float, rel))
    point = np.asarray(point_base_xy, float).copy()

    def evaluate(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        t0 = time.perf_counter()
        pose, adjoint = _offset_pose(values, this.keys()[0], rel)
        line, d_line = landmark_line(values.atPose2(this.keys()[1]), jacobian=True)
        if H is None:
            e = spot_wall_error(pose, point, line)
        else:
            e, h_pose, h_line = spot_wall_error(pose, point, line, jacobians=True)
            H[0] = h_pose @ adjoint
            H[1] = h_line @ d_line
        if timer is not None:
            timer.seconds += time.perf_counter() - t0
            timer.calls += 1
        return e

    return gtsam.CustomFactor(noise, [pose_key, line_key], evaluate)


class SpotAssociator:
    """The session's rig and known walls; turns a spot at an estimated pose into a record and a factor."""

    def __init__(self, config: SpotConfig):
        self.config = config
        self.rig = config.rig()
        self.walls = np.asarray(config.walls, float).reshape(-1, 4)
        self.wall_lines = wall_lines(self.walls) if len(self.walls) else np.zeros((0, 2))
        self.timer = FactorTimer()

    @property
    def enabled(self) -> bool:
        return bool(self.rig.lasers)

    def check(self, spot: SpotMeasurement) -> None:
        """Raise SpotError naming the field unless the spot fits the rig."""
        spot.check(self.rig)

    def observe(self, stamp: float, spot: SpotMeasurement, sigma_px: float | None, sigma_range_m: float | None,
                node: int, pose_key: int, rel, base2map, landmarks: dict[int, tuple[int, np.ndarray]]
                ) -> tuple[SpotRecord, gtsam.NonlinearFactor | None]:
        """Record one spot seen from ``base2map`` (its estimated pose) and make its factor, if it has a wall.

        node / pose_key: the keyframe it hangs from and its graph key; rel (3,) its offset in it;
        landmarks {id: (graph key, (ρ, α))}: the line landmarks in the graph, map frame.
        """
        c = self.config
        sigma_px = float(sigma_px or c.sigma_px)
        sigma_range_m = float(sigma_range_m or c.sigma_range_m)
        point = triangulate(self.rig, spot.laser_id, spot.u_px, spot.v_px, sigma_px, spot.range_m, sigma_range_m)
        point_map = compose(np.asarray(base2map, float), np.array([*point.point_xy, 0.0]))[:2]
        wall = landmark = None
        factor = None
        huber = gtsam.noiseModel.mEstimator.Huber.Create(c.huber_scale)
        if len(self.walls):
            i = nearest_wall(point_map, self.walls, c.wall_gate_m)
            if i >= 0:
                wall = i
                noise = gtsam.noiseModel.Robust.Create(huber, spot_noise(sigma_px, sigma_range_m))
                factor = direct_spot_factor(pose_key, rel, self.rig, spot, self.wall_lines[i], noise, self.timer)
        elif landmarks:
            k = _nearest_line(point_map, {i: line for i, (_, line) in landmarks.items()}, c.wall_gate_m)
            if k is not None:
                landmark = k
                line_key, line = landmarks[k]
                noise = gtsam.noiseModel.Robust.Create(huber, spot_wall_noise(point, base2map, line))
                factor = offset_spot_on_line_factor(pose_key, line_key, rel, point.point_xy, noise, self.timer)
        record = SpotRecord(stamp, spot, sigma_px, sigma_range_m, node, np.asarray(rel, float), point, wall, landmark)
        return record, factor


def _nearest_line(point_map_xy, landmarks: dict[int, np.ndarray], gate_m: float,
                  same_wall_rad: float = math.radians(5.0)) -> int | None:
    """The line landmark nearest the point within ``gate_m``; None if none is, or if the ones that are
    disagree in direction by more than ``same_wall_rad`` (a corner: which wall is ambiguous).

    A long wall is several landmarks (bounded spans), all within the gate and parallel: one wall.
    """
    ids = np.fromiter(landmarks.keys(), int)
    lines = np.asarray(list(landmarks.values()), float).reshape(-1, 2)
    dist = np.abs(np.cos(lines[:, 1]) * point_map_xy[0] + np.sin(lines[:, 1]) * point_map_xy[1] - lines[:, 0])
    near = np.flatnonzero(dist <= gate_m)
    if len(near) == 0:
        return None
    # directions modulo π (a normal may point either way)
    spread = np.abs(np.remainder(lines[near, 1] - lines[near[0], 1] + np.pi / 2, np.pi) - np.pi / 2)
    if spread.max() > same_wall_rad:
        return None
    return int(ids[near[np.argmin(dist[near])]])
