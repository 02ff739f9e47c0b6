"""Simulated drives through exact-truth worlds: a laser with a real sensor's flaws, drifting odometry.

A :class:`World` is a geometry (cairn.bench.world_geometry) with the laser a robot there would carry,
the laser's mounting on the base, how the robot moves, and named drives (routes of waypoints).
:func:`simulate_drive` drives one of them: true poses from the route (turn in place, then
straight, as cairn.bench.sim drives), a scan per pose ray-cast against the geometry with range noise,
dropouts, mixed pixels at depth edges, stray returns and glass, and wheel odometry drifting as the
referee's ``noisy_odometry.py`` levels make it (:func:`cairn.bench.sim.drift_odometry`, the same
alpha model, scale and heading bias).

    run = simulate_drive(WORLDS["office"], "loops", "medium", seed=1)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cairn.bench.sim import NoiseLevel, drift_odometry, drive_route
from cairn.bench.world_geometry import Geometry, GlassModel, cast_rays
from cairn.frontends.errors import CairnError
from cairn.frontends.pose2d import compose, wrap_angle
from cairn.frontends.scan import LaserScan


STRAY_REACH_M = 8.0     # stray returns come from things near the laser: within this, m


class WorldError(CairnError):
    """A world, drive or level is unknown or cannot be simulated as asked."""


@dataclass(frozen=True)
class LaserSpec:
    """A 2D laser and its flaws.

    Beam i points at ``-(n_beams - 1) * increment / 2 + i * increment`` (laser frame, symmetric about x).
    Range noise is Gaussian, sigma = ``range_sigma_m + range_sigma_per_m * r``. A beam drops out
    with probability ``dropout + far_dropout * (r / max_range_m)²`` (dark or far surfaces); at a
    depth edge (neighbouring beams more than ``edge_m`` apart) a beam returns a range between the
    two with probability ``mixed_pixel`` (the spot straddles both); with probability ``stray`` a
    beam returns short, anywhere before its surface (dust, a leg, foliage). A beam with no return
    reports ``max_range_m``.
    """

    name: str
    n_beams: int
    increment_rad: float
    max_range_m: float
    range_min_m: float = 0.05
    range_sigma_m: float = 0.01
    range_sigma_per_m: float = 0.0
    dropout: float = 0.005
    far_dropout: float = 0.0
    mixed_pixel: float = 0.0
    edge_m: float = 0.3
    stray: float = 0.0
    glass: GlassModel = GlassModel()

    @property
    def angle_min_rad(self) -> float:
        return -0.5 * (self.n_beams - 1) * self.increment_rad

    @property
    def angles_rad(self) -> np.ndarray:
        """(n_beams,) beam angles, laser frame, rad."""
        return self.angle_min_rad + self.increment_rad * np.arange(self.n_beams)

    @property
    def fov_deg(self) -> float:
        """Angular span from the first beam to the last, deg; 360 for a full circle."""
        if self.increment_rad * self.n_beams >= 2 * math.pi - 1e-9:
            return 360.0
        return math.degrees(self.increment_rad * (self.n_beams - 1))


@dataclass(frozen=True)
class Drive:
    """A route driven once through its waypoints (m, map frame); ``revisits``: it passes places it
    has seen before (loops can close)."""

    name: str
    route: np.ndarray = field(repr=False)
    revisits: bool
    description: str = ""


@dataclass(frozen=True)
class Motion:
    """How the robot moves: straight at ``speed_mps``, turning in place at ``turn_rate_rad_s``, a
    scan every ``scan_period_s``."""

    speed_mps: float = 0.5
    turn_rate_rad_s: float = 0.4
    scan_period_s: float = 0.8


@dataclass(frozen=True)
class World:
    """A floor plan whose geometry is the truth, the laser used in it, and its drives (first: default)."""

    name: str
    description: str
    geometry: Geometry = field(repr=False)
    laser: LaserSpec
    drives: dict = field(repr=False)
    motion: Motion = Motion()
    base2laser: tuple = (0.1, 0.0, 0.0)
    size_m: tuple = ()            # (width, height) of the plan, m


@dataclass(frozen=True)
class WorldRun:
    """One simulated drive.

    stamps      (n,) s, strictly increasing
    true_poses  (n, 3) base pose in the map frame (x m, y m, θ rad): the truth
    odom_poses  (n, 3) base pose as the wheels report it (odom frame = map frame at the first pose)
    scans       n LaserScans, laser frame
    """

    world: World
    drive: Drive
    level: str
    seed: int
    stamps: np.ndarray
    true_poses: np.ndarray
    odom_poses: np.ndarray
    scans: tuple

    @property
    def base2laser(self) -> np.ndarray:
        return np.asarray(self.world.base2laser, float)


# -- motion ------------------------------------------------------------------------

def route_duration_s(route: np.ndarray, motion: Motion) -> float:
    """Time to drive the route once, turns at its inner waypoints included, s."""
    legs = np.diff(np.asarray(route, float), axis=0)
    length = np.hypot(legs[:, 0], legs[:, 1])
    legs = legs[length > 1e-9]
    heading = np.arctan2(legs[:, 1], legs[:, 0])
    turns = np.abs(wrap_angle(np.diff(heading)))
    return float(length.sum() / motion.speed_mps + turns.sum() / motion.turn_rate_rad_s)


def route_length_m(route: np.ndarray) -> float:
    legs = np.diff(np.asarray(route, float), axis=0)
    return float(np.hypot(legs[:, 0], legs[:, 1]).sum())


def drive_poses(drive: Drive, motion: Motion, max_scans: int | None = None) -> np.ndarray:
    """True base poses (n, 3), map frame, one per scan period along the route, driven once."""
    n = int(route_duration_s(drive.route, motion) / motion.scan_period_s) + 1
    if max_scans is not None:
        n = min(n, max_scans)
    return drive_route(drive.route, True, n, motion.scan_period_s, motion.speed_mps, motion.turn_rate_rad_s)


# -- laser -------------------------------------------------------------------------

def simulate_world_scan(geometry: Geometry, laser: LaserSpec, laser2map, stamp: float,
                        rng: np.random.Generator) -> LaserScan:
    """One scan from the laser pose (3,), map frame, with the laser's flaws (see :class:`LaserSpec`)."""
    n = laser.n_beams
    true_r = cast_rays(geometry, laser2map, laser.angles_rad, laser.max_range_m, rng, laser.glass)
    hit = np.isfinite(true_r)
    r = np.where(hit, true_r, np.nan)
    # Mixed pixels: a spot straddling a depth edge returns a blend of the two ranges. The edge lies
    # between beams i and i + 1, and either one's spot may straddle it: the side is drawn, so the
    # scan has no handedness (always the first beam would bias a matcher's heading on every edge).
    if laser.mixed_pixel > 0:
        nxt = np.roll(r, -1)
        edge = hit & np.roll(hit, -1) & (np.abs(nxt - r) > laser.edge_m)
        edge[-1] = False
        blend = edge & (rng.random(n) < laser.mixed_pixel)
        w = rng.random(n)
        mixed = w * r + (1 - w) * nxt                   # edge i's blend, from the unmixed ranges
        first = rng.random(n) < 0.5
        on_first = blend & first                        # the beam before the edge
        on_next = np.flatnonzero(blend & ~first) + 1    # the beam after it
        r = r.copy()
        r[on_first] = mixed[on_first]
        r[on_next] = mixed[on_next - 1]
    # Stray returns: something small in the beam, anywhere before the surface
    stray = rng.random(n) < laser.stray
    reach = np.minimum(np.where(hit, r, laser.max_range_m), STRAY_REACH_M)
    r = np.where(stray, laser.range_min_m + rng.random(n) * (reach - laser.range_min_m), r)
    hit |= stray
    # Range noise grows with range; dark or far surfaces drop out
    sigma = laser.range_sigma_m + laser.range_sigma_per_m * np.nan_to_num(r)
    r = r + sigma * rng.standard_normal(n)
    p_drop = laser.dropout + laser.far_dropout * (np.nan_to_num(r) / laser.max_range_m) ** 2
    hit &= rng.random(n) >= p_drop
    hit &= np.nan_to_num(r) < laser.max_range_m
    ranges = np.where(hit, np.clip(np.nan_to_num(r), laser.range_min_m, None), laser.max_range_m)
    return LaserScan(stamp=float(stamp), angle_min=laser.angle_min_rad, angle_increment=laser.increment_rad,
                     range_min=laser.range_min_m, range_max=laser.max_range_m, ranges=ranges)


# -- drives ------------------------------------------------------------------------

def simulate_drive(world: World, drive: str | None = None, level: NoiseLevel | str = NoiseLevel.medium,
                   seed: int = 1, max_scans: int | None = None) -> WorldRun:
    """Drive ``drive`` (default: the world's first) once with odometry at ``level``.

    The seed fixes the sensor noise (scans) and the odometry noise in two streams, so the same seed
    gives the same scans at every level and odometry whose noise differs only in scale.
    """
    name = drive or next(iter(world.drives))
    if name not in world.drives:
        raise WorldError(f"world {world.name!r} has no drive {name!r} (has: {', '.join(world.drives)})")
    try:
        level = NoiseLevel(level)
    except ValueError:
        raise WorldError(f"unknown noise level {level!r} (have: {', '.join(v.value for v in NoiseLevel)})") from None
    d = world.drives[name]
    true_poses = drive_poses(d, world.motion, max_scans)
    stamps = world.motion.scan_period_s * np.arange(len(true_poses))
    scan_rng, odom_rng = (np.random.default_rng([seed, stream]) for stream in (0, 1))
    base2laser = np.asarray(world.base2laser, float)
    laser_poses = compose(true_poses, np.broadcast_to(base2laser, true_poses.shape))
    scans = tuple(simulate_world_scan(world.geometry, world.laser, lp, t, scan_rng)
                  for lp, t in zip(laser_poses, stamps))
    odom_poses = drift_odometry(true_poses, odom_rng, level)
    return WorldRun(world, d, level.value, seed, stamps, true_poses, odom_poses, scans)


__all__ = ["Drive", "LaserSpec", "Motion", "World", "WorldError", "WorldRun", "drive_poses", "route_duration_s",
           "route_length_m", "simulate_drive", "simulate_world_scan"]
