"""Camera spots: laser spots on a wall, imaged by a calibrated camera (seed 001 §2.5-2.7, §3.4.3).

A spot laser rides on the base at ``position_m`` with elevation ``elevation_m`` (Z_L), azimuth φ
(CCW from base x) and tilt β (downward positive, as in seed eq. 2.14). It lights the wall at range
l; a pinhole camera on the base images the spot at pixel (u, v). The walls are vertical planes over
map-frame lines ``x cos α + y sin α = ρ`` (frontends.lines' normal form); floor and ceiling are not
modelled, as in the seed.

Frames and units: map (x, y, z) m; base = pose (x m, y m, θ rad) in the map, z up; camera frame is
the optical frame (z along the optical axis, x right, y down); pixels px; ranges m.

Seed 001 writes (2.14) with φ from the y axis; here φ is from the base x axis (REP-103). With the
camera and laser both on the base, the spot in the base frame depends on l alone, so (u, v, l) is
one range along a known ray seen two ways: ``measure`` (3.24) is ``(u(l), v(l), l)`` with l(pose)
the laser ray's intersection with the spot's wall.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from cairn.frontends.errors import FrontendError


class SpotError(FrontendError):
    """A camera, laser or spot measurement is unusable; ``field`` names the bad input."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.reason = message


class UnknownLaser(SpotError):
    """A spot names a laser the rig does not have."""


def _finite(field_name: str, value, shape: tuple[int, ...] = ()) -> np.ndarray:
    arr = np.asarray(value, float)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise SpotError(field_name, f"must be finite with shape {shape}, got {value!r}")
    return arr


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)   # seed eq. (2.7)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)   # seed eq. (2.8)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Optical axes in a forward-looking body frame: z_opt = x_body, x_opt = -y_body, y_opt = -z_body
_OPTICAL2BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera on the base: intrinsics in px, pose in the base frame.

    fx_px, fy_px, cx_px, cy_px   focal lengths and principal point, px
    width_px, height_px          image size, px
    position_m                   (3,) optical centre in the base frame, m
    yaw_rad, pitch_rad           optical axis azimuth (CCW from base x) and tilt (down positive), rad
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    pitch_rad: float = 0.0
    camera2base_rotation: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise SpotError(name, f"must be a positive integer, got {getattr(self, name)!r}")
        for name in ("fx_px", "fy_px"):
            if not float(_finite(name, getattr(self, name))) > 0.0:
                raise SpotError(name, f"must be > 0, got {getattr(self, name)!r}")
        for name, limit in (("cx_px", self.width_px), ("cy_px", self.height_px)):
            if not 0.0 <= float(_finite(name, getattr(self, name))) <= limit:
                raise SpotError(name, f"must lie in the image [0, {limit}], got {getattr(self, name)!r}")
        _finite("position_m", self.position_m, (3,))
        _finite("yaw_rad", self.yaw_rad)
        if not abs(float(_finite("pitch_rad", self.pitch_rad))) < math.pi / 2:
            raise SpotError("pitch_rad", f"must be within (-pi/2, pi/2), got {self.pitch_rad!r}")
        # base <- camera: turn by yaw, tilt down by pitch (seed eq. 2.15's chain of Rot(z), Rot(y))
        rot = _rot_z(float(self.yaw_rad)) @ _rot_y(float(self.pitch_rad)) @ _OPTICAL2BODY
        object.__setattr__(self, "camera2base_rotation", rot)

    @classmethod
    def from_focal_length(cls, focal_length_m: float, pixel_pitch_m: float, width_px: int, height_px: int,
                          **pose) -> "PinholeCamera":
        """Square pixels, principal point at the image centre; ``pose``: position_m, yaw_rad, pitch_rad."""
        if not float(_finite("focal_length_m", focal_length_m)) > 0.0:
            raise SpotError("focal_length_m", f"must be > 0, got {focal_length_m!r}")
        if not float(_finite("pixel_pitch_m", pixel_pitch_m)) > 0.0:
            raise SpotError("pixel_pitch_m", f"must be > 0, got {pixel_pitch_m!r}")
        f_px = focal_length_m / pixel_pitch_m
        return cls(f_px, f_px, width_px / 2.0, height_px / 2.0, width_px, height_px, **pose)

    def base_to_camera(self, points_base) -> np.ndarray:
        """Points (..., 3) base frame -> camera optical frame, m (seed eqs. 2.11-2.12: bT_C inverted)."""
        return (np.asarray(points_base, float) - np.asarray(self.position_m, float)) @ self.camera2base_rotation

    def project(self, point_camera, jacobian: bool = False):
        """Pixel (u, v) of a camera-frame point (3,) (seed eqs. 2.9-2.10 plus the principal point).

        Returns uv (2,), or (uv, d(uv)/d(point) (2, 3)) with ``jacobian``.
        """
        xc, yc, zc = (float(c) for c in point_camera)
        if not zc > 0.0:
            raise SpotError("point_camera", f"is behind the camera (z = {zc:.4g} m)")
        uv = np.array([self.cx_px + self.fx_px * xc / zc, self.cy_px + self.fy_px * yc / zc])
        if not jacobian:
            return uv
        j = np.array([[self.fx_px / zc, 0.0, -self.fx_px * xc / zc ** 2],
                      [0.0, self.fy_px / zc, -self.fy_px * yc / zc ** 2]])
        return uv, j

    def ray(self, u_px: float, v_px: float) -> np.ndarray:
        """Unit direction (3,) in the base frame of the ray through pixel (u, v)."""
        d_cam = np.array([(u_px - self.cx_px) / self.fx_px, (v_px - self.cy_px) / self.fy_px, 1.0])
        d = self.camera2base_rotation @ d_cam
        return d / np.linalg.norm(d)

    def contains(self, u_px: float, v_px: float) -> bool:
        return 0.0 <= u_px < self.width_px and 0.0 <= v_px < self.height_px


@dataclass(frozen=True)
class SpotLaser:
    """A spot laser's mounting on the base (seed 001 §2.7, Table 1).

    position_m   (2,) emitter in the base plane, m
    elevation_m  Z_L, emitter height above the base origin, m
    phi_rad      φ, beam azimuth CCW from base x, rad
    beta_rad     β, beam tilt below horizontal, rad, in (-π/2, π/2)
    camera_id    the camera that images this laser's spot
    """

    position_m: tuple[float, float]
    elevation_m: float
    phi_rad: float
    beta_rad: float
    camera_id: str
    origin_base: np.ndarray = field(init=False, repr=False, compare=False)      # (3,) emitter, base frame, m
    direction_base: np.ndarray = field(init=False, repr=False, compare=False)   # (3,) unit beam direction

    def __post_init__(self):
        _finite("position_m", self.position_m, (2,))
        _finite("elevation_m", self.elevation_m)
        _finite("phi_rad", self.phi_rad)
        if not abs(float(_finite("beta_rad", self.beta_rad))) < math.pi / 2:
            raise SpotError("beta_rad", f"must be within (-pi/2, pi/2), got {self.beta_rad!r}")
        cb = math.cos(self.beta_rad)
        object.__setattr__(self, "origin_base", np.array([*self.position_m, self.elevation_m], float))
        # (cos β cos φ, cos β sin φ, -sin β): azimuth φ, tilted down by β
        object.__setattr__(self, "direction_base", np.array(
            [cb * math.cos(self.phi_rad), cb * math.sin(self.phi_rad), -math.sin(self.beta_rad)]))

    def spot_base(self, range_m: float) -> np.ndarray:
        """(3,) the spot at range l along the beam, base frame, m."""
        return self.origin_base + range_m * self.direction_base


@dataclass(frozen=True)
class SpotRig:
    """The cameras and spot lasers on one base, by id."""

    cameras: Mapping[str, PinholeCamera]
    lasers: Mapping[str, SpotLaser]

    def __post_init__(self):
        for laser_id, laser in self.lasers.items():
            if laser.camera_id not in self.cameras:
                raise SpotError(f"lasers.{laser_id}.camera_id", f"no camera {laser.camera_id!r} in the rig")

    def laser(self, laser_id: str) -> SpotLaser:
        if laser_id not in self.lasers:
            raise UnknownLaser("laser_id", f"no laser {laser_id!r}; the rig has {sorted(self.lasers)}")
        return self.lasers[laser_id]

    def camera_of(self, laser_id: str) -> PinholeCamera:
        return self.cameras[self.laser(laser_id).camera_id]


@dataclass(frozen=True)
class SpotMeasurement:
    """One spot: the laser that made it, its pixel centre (u, v) px and the laser's range l m."""

    laser_id: str
    u_px: float
    v_px: float
    range_m: float

    def check(self, rig: SpotRig) -> None:
        """Raise SpotError naming the field unless the spot fits the rig (known laser, pixel inside, l > 0)."""
        camera = rig.camera_of(self.laser_id)
        if not 0.0 <= float(_finite("u_px", self.u_px)) < camera.width_px:
            raise SpotError("u_px", f"{self.u_px!r} is outside the image [0, {camera.width_px})")
        if not 0.0 <= float(_finite("v_px", self.v_px)) < camera.height_px:
            raise SpotError("v_px", f"{self.v_px!r} is outside the image [0, {camera.height_px})")
        if not float(_finite("range_m", self.range_m)) > 0.0:
            raise SpotError("range_m", f"must be > 0, got {self.range_m!r}")

    @property
    def z(self) -> np.ndarray:
        """(3,) the measurement vector (u px, v px, l m) of seed eq. (3.24)."""
        return np.array([self.u_px, self.v_px, self.range_m], float)


def wall_point(pose, laser: SpotLaser, range_m: float) -> np.ndarray:
    """(3,) map-frame spot from the pose (x, y, θ) and the beam (seed eq. 2.14, φ from base x)."""
    x, y, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    p = laser.spot_base(range_m)
    return np.array([x + c * p[0] - s * p[1], y + s * p[0] + c * p[1], p[2]])


def beam_range(pose, laser: SpotLaser, wall, jacobian: bool = False):
    """Range l m at which the beam from ``pose`` meets the vertical wall (ρ m, α rad), map frame.

    With n = (cos α, sin α), o and d the beam's origin and direction in the base plane:
    n·(t + R(θ)(o + l d)) = ρ, so l = (ρ - n·(t + R o)) / (n·R d). With ``jacobian``, also
    dl/d(x, y, θ) (3,). Raises SpotError("wall") if the beam runs parallel to or away from the wall.
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    rho, alpha = float(wall[0]), float(wall[1])
    nx, ny, c, s = math.cos(alpha), math.sin(alpha), math.cos(th), math.sin(th)
    (ox, oy, _), (dx, dy, _) = laser.origin_base, laser.direction_base
    # n·R(θ) v and n·R'(θ) v, R' = dR/dθ
    nr_x, nr_y = nx * c + ny * s, -nx * s + ny * c
    a = rho - nx * x - ny * y - (nr_x * ox + nr_y * oy)
    b = nr_x * dx + nr_y * dy
    if abs(b) < 1e-9 or a / b <= 0.0:
        raise SpotError("wall", f"the beam does not reach the wall (rho={rho:.3f} m, alpha={alpha:.3f} rad)")
    l = a / b
    if not jacobian:
        return l
    # dl = (da - l db) / b with da = -n·dt - n·R' o dθ, db = n·R' d dθ; n·R' v = nr_y vx - nr_x vy
    dl = np.array([-nx, -ny, -(nr_y * ox - nr_x * oy) - l * (nr_y * dx - nr_x * dy)]) / b
    return l, dl


def measure(pose, rig: SpotRig, laser_id: str, wall, jacobian: bool = False):
    """The predicted spot (u px, v px, l m) from the pose and the spot's wall (seed eq. 3.24).

    Returns z (3,), or (z, dz/d(x, y, θ) (3, 3)) with ``jacobian``; the Jacobian is rank 1 since
    (u, v) follow l along the fixed beam: dz = (d(uv)/dl, 1) dl (seed eq. 3.25, for this geometry).
    """
    laser, camera = rig.laser(laser_id), rig.camera_of(laser_id)
    l, dl = beam_range(pose, laser, wall, jacobian=True)
    # World -> body -> camera (seed eqs. 2.11-2.15): the spot in the base frame needs no pose
    uv, duv_dp = camera.project(camera.base_to_camera(laser.spot_base(l)), jacobian=True)
    z = np.array([uv[0], uv[1], l])
    if not jacobian:
        return z
    dz_dl = np.append(duv_dp @ (camera.camera2base_rotation.T @ laser.direction_base), 1.0)
    return z, np.outer(dz_dl, dl)


@dataclass(frozen=True)
class SpotPoint:
    """A triangulated spot: position on the beam, base frame, and its first-order covariance.

    range_m, sigma_range_m   along-beam distance l and its standard deviation, m
    point_base               (3,) m;  covariance (3, 3) m², rank 1 along the beam
    """

    range_m: float
    sigma_range_m: float
    point_base: np.ndarray
    covariance: np.ndarray

    @property
    def point_xy(self) -> np.ndarray:
        return self.point_base[:2]

    @property
    def covariance_xy(self) -> np.ndarray:
        """(2, 2) covariance of the spot's base-plane position, m²."""
        return self.covariance[:2, :2]


def triangulate(rig: SpotRig, laser_id: str, u_px: float, v_px: float, sigma_px: float,
                range_m: float | None = None, sigma_range_m: float | None = None,
                iterations: int = 5) -> SpotPoint:
    """The spot where the camera ray through (u, v) meets the laser beam, fused with the range l if given.

    The spot lies on the calibrated beam p(s) = o + s d. Start: the beam point closest to the
    camera ray; then Gauss-Newton on s over the pixel residuals (σ_px each) and the range residual
    (σ_range), whose information J^T W J gives σ_s² to first order; cov = σ_s² d dᵀ.
    """
    laser, camera = rig.laser(laser_id), rig.camera_of(laser_id)
    if not float(sigma_px) > 0.0:
        raise SpotError("sigma_px", f"must be > 0, got {sigma_px!r}")
    o, d = laser.origin_base, laser.direction_base
    c, r = np.asarray(camera.position_m, float), camera.ray(u_px, v_px)
    # Closest approach of o + s d and c + t r: solve [d, -r] (s, t) = c - o in least squares
    (s, _), *_ = np.linalg.lstsq(np.column_stack([d, -r]), c - o, rcond=None)
    s = float(s) if range_m is None else float(range_m)
    if range_m is not None and not float(sigma_range_m or 0.0) > 0.0:
        raise SpotError("sigma_range_m", f"must be > 0 with a range, got {sigma_range_m!r}")
    for _ in range(iterations):
        uv, duv_dp = camera.project(camera.base_to_camera(o + s * d), jacobian=True)
        j_uv = duv_dp @ (camera.camera2base_rotation.T @ d)
        info = float(j_uv @ j_uv) / sigma_px ** 2
        grad = float(j_uv @ (np.array([u_px, v_px]) - uv)) / sigma_px ** 2
        if range_m is not None:
            info += 1.0 / sigma_range_m ** 2
            grad += (range_m - s) / sigma_range_m ** 2
        if not info > 0.0:
            raise SpotError("u_px", "the pixel does not constrain the spot along the beam")
        s += grad / info
    if not s > 0.0:
        raise SpotError("u_px", f"the camera ray meets the beam behind the laser (l = {s:.4g} m)")
    var = 1.0 / info
    return SpotPoint(s, math.sqrt(var), o + s * d, var * np.outer(d, d))


def wall_lines(walls) -> np.ndarray:
    """(k, 2) normal-form lines (ρ ≥ 0 m, α rad) of wall segments (k, 4) (x0, y0, x1, y1), map frame."""
    walls = np.asarray(walls, float).reshape(-1, 4)
    d = walls[:, 2:] - walls[:, :2]
    n = np.column_stack([-d[:, 1], d[:, 0]]) / np.hypot(d[:, 0], d[:, 1])[:, None]
    rho = np.einsum("ij,ij->i", n, walls[:, :2])
    n[rho < 0] *= -1.0
    return np.column_stack([np.abs(rho), np.arctan2(n[:, 1], n[:, 0])])


def nearest_wall(point_map_xy, walls, gate_m: float) -> int:
    """Index of the one wall segment (k, 4) within ``gate_m`` of a map-frame point (2,), else -1.

    -1 also when two walls are within the gate (a spot near a corner is ambiguous).
    """
    walls = np.asarray(walls, float).reshape(-1, 4)
    a, ab = walls[:, :2], walls[:, 2:] - walls[:, :2]
    t = np.clip(np.einsum("ij,ij->i", np.asarray(point_map_xy, float) - a, ab)
                / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    dist = np.hypot(*(a + t[:, None] * ab - point_map_xy).T)
    near = np.flatnonzero(dist <= gate_m)
    return int(near[0]) if len(near) == 1 else -1


__all__ = ["PinholeCamera", "SpotError", "SpotLaser", "SpotMeasurement", "SpotPoint", "SpotRig", "UnknownLaser",
           "beam_range", "measure", "nearest_wall", "triangulate", "wall_lines", "wall_point"]
