"""A small 2D laser-robot simulator for tests and demos.

Floor plans are wall segments; a robot drives a route of waypoints (turning in
place, then driving straight, so it never cuts a corner through a wall); a
laser is ray-cast against the walls; wheel odometry drifts like a real
differential drive (scale and heading bias plus noise growing with motion,
Probabilistic Robotics' alpha model). Everything is deterministic given a
``np.random.Generator``.

    run = simulate_run(l_shaped_floor(), 600, np.random.default_rng(0), "medium")
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from cairn.frontends.pose2d import between, compose, wrap_angle
from cairn.frontends.scan import LaserScan


@dataclass(frozen=True)
class FloorPlan:
    """A building as wall segments, and a route through it that crosses no wall.

    walls  (s, 4) segments x0, y0, x1, y1 in the map frame, m
    route  (w, 2) waypoints in the map frame, m; driven in order
    closed the route returns to its first waypoint and can be driven again
    """

    name: str
    walls: np.ndarray = field(repr=False)
    route: np.ndarray = field(repr=False)
    closed: bool = True

    @property
    def bounds(self) -> np.ndarray:
        """(2, 2) lower-left and upper-right corners of the walls, m."""
        pts = self.walls.reshape(-1, 2)
        return np.stack([pts.min(axis=0), pts.max(axis=0)])


class NoiseLevel(str, Enum):
    """How badly the simulated wheels drift."""

    none = "none"
    low = "low"
    medium = "medium"
    high = "high"


@dataclass(frozen=True)
class OdometryDrift:
    """Alpha noise model plus systematic bias of one increment (dx, dy in m, dθ in rad).

    sigma_trans = alpha1*|d| + alpha2*|dθ|,  sigma_rot = alpha3*|dθ| + alpha4*|d|;
    translation scaled by (1 + scale_trans), rotation by (1 + scale_rot), plus
    heading_drift_rad_per_m * |d| of rotation per metre driven.
    """

    alpha1: float
    alpha2: float
    alpha3: float
    alpha4: float
    scale_trans: float
    scale_rot: float
    heading_drift_rad_per_m: float


DRIFT = {
    NoiseLevel.none: OdometryDrift(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    NoiseLevel.low: OdometryDrift(0.02, 0.005, 0.02, 0.005, 0.01, -0.01, 0.002),
    NoiseLevel.medium: OdometryDrift(0.05, 0.01, 0.05, 0.01, 0.02, -0.02, 0.005),
    NoiseLevel.high: OdometryDrift(0.10, 0.02, 0.10, 0.02, 0.03, -0.04, 0.01),
}


@dataclass(frozen=True)
class SimRun:
    """One simulated drive.

    stamps      (n,) s, strictly increasing
    true_poses  (n, 3) base pose in the map frame (x m, y m, θ rad)
    odom_poses  (n, 3) base pose in the odom frame as the wheels report it; starts at true_poses[0]
    scans       n LaserScans, laser frame
    plan        the floor plan driven through
    base2laser  (3,) laser pose in the base frame
    """

    stamps: np.ndarray
    true_poses: np.ndarray
    odom_poses: np.ndarray
    scans: tuple
    plan: FloorPlan
    base2laser: np.ndarray


# Floor plans

def square_room(size_m: float = 8.0, inset_m: float = 2.0) -> FloorPlan:
    """A closed square room [0, size_m]², the route a square loop ``inset_m`` from the walls."""
    s, d = size_m, inset_m
    walls = np.array([[0, 0, s, 0], [s, 0, s, s], [s, s, 0, s], [0, s, 0, 0]], float)
    route = np.array([[d, d], [s - d, d], [s - d, s - d], [d, s - d], [d, d]], float)
    return FloorPlan("square_room", walls, route, closed=True)


def l_shaped_floor() -> FloorPlan:
    """An L-shaped corridor (2 m wide) with three rooms off it through 1 m doorways.

    Rooms A (x 0-6) and B (x 6-12) lie north of the east-west corridor and open
    onto each other, so the route loops corridor → B → A → corridor; room C lies
    east of the north-south corridor (x 18-20). About 26 x 14 m.
    """
    door = 1.0
    walls = [
        [0, 0, 20, 0], [0, 0, 0, 8], [0, 8, 12, 8], [12, 2, 12, 8], [12, 2, 18, 2],
        [18, 2, 18, 14], [18, 14, 26, 14], [26, 14, 26, 6], [26, 6, 20, 6], [20, 6, 20, 0],
    ]
    walls += _wall_with_doors((0, 2), (12, 2), [3.0, 9.0], door)   # corridor / rooms A, B
    walls += _wall_with_doors((6, 2), (6, 8), [4.0], door)         # A / B, door at y = 6
    walls += _wall_with_doors((20, 6), (20, 14), [4.0], door)      # corridor / room C, y = 10
    route = np.array([[2, 1], [9, 1], [9, 6], [3, 6], [3, 1], [19, 1], [19, 10], [23, 10],
                      [23, 12], [23, 10], [19, 10], [19, 1], [2, 1]], float)
    return FloorPlan("l_shaped_floor", np.array(walls, float), route, closed=True)


def rooms_floorplan(rng: np.random.Generator, corridor_width_m: float = 2.0,
                    rooms_per_side: tuple[int, int] = (2, 4), door_m: float = 1.0) -> FloorPlan:
    """A random straight corridor with rooms on both sides, each with one doorway.

    The route drives east along the corridor visiting each north room, then back
    west visiting each south room, ending where it started (a closed loop with
    revisits). Room widths 3-6 m, depths 4-6 m, per side.
    """
    c = corridor_width_m
    n_north = int(rng.integers(rooms_per_side[0], rooms_per_side[1] + 1))
    n_south = int(rng.integers(rooms_per_side[0], rooms_per_side[1] + 1))
    widths_n = rng.uniform(3.0, 6.0, n_north)
    length = float(widths_n.sum())
    widths_s = rng.uniform(3.0, 6.0, n_south)
    widths_s *= length / widths_s.sum()
    depth_n, depth_s = rng.uniform(4.0, 6.0, 2)
    edges_n = np.concatenate([[0.0], np.cumsum(widths_n)])
    edges_s = np.concatenate([[0.0], np.cumsum(widths_s)])
    # Doorway centres at least 1 m from a room's side walls
    doors_n = rng.uniform(edges_n[:-1] + 1.0, edges_n[1:] - 1.0)
    doors_s = rng.uniform(edges_s[:-1] + 1.0, edges_s[1:] - 1.0)

    top, bottom = c + depth_n, -depth_s
    walls = [[0, bottom, length, bottom], [length, bottom, length, top],
             [length, top, 0, top], [0, top, 0, bottom]]
    walls += _wall_with_doors((0, c), (length, c), list(doors_n), door_m)
    walls += _wall_with_doors((0, 0), (length, 0), list(doors_s), door_m)
    walls += [[x, c, x, top] for x in edges_n[1:-1]]
    walls += [[x, bottom, x, 0] for x in edges_s[1:-1]]

    mid = c / 2
    route = [[1.0, mid]]
    for x in doors_n:
        route += [[x, mid], [x, c + depth_n / 2], [x, mid]]
    route += [[length - 1.0, mid]]
    for x in doors_s[::-1]:
        route += [[x, mid], [x, -depth_s / 2], [x, mid]]
    route += [[1.0, mid]]
    return FloorPlan("rooms_floorplan", np.array(walls, float), np.array(route, float), closed=True)


def ring_corridor(width_m: float = 50.0, height_m: float = 30.0, corridor_m: float = 2.0,
                  door_m: float = 1.0, frame_m: float = 0.3) -> FloorPlan:
    """A corridor round a closed block, as on many office floors: one long loop, mostly bare walls.

    The outer walls are plain; the block's walls have doorways (every 9 m on the south side,
    every 11 m on the north, none on the short sides) with frames ``frame_m`` deep, the only
    features along the corridor. The route drives the corridor's centre line anticlockwise
    from the south-west corner: ``2 (width + height) - 4 corridor`` metres a lap.
    """
    W, H, c = float(width_m), float(height_m), float(corridor_m)
    walls = [[0, 0, W, 0], [W, 0, W, H], [W, H, 0, H], [0, H, 0, 0],       # outer
             [W - c, c, W - c, H - c], [c, H - c, c, c]]                   # the block's short sides
    south = list(np.arange(6.0, W - 2 * c - 3.0, 9.0))                     # offsets from (c, c) eastwards
    north = list(np.arange(5.0, W - 2 * c - 3.0, 11.0))                    # from (W - c, H - c) westwards
    walls += _wall_with_doors((c, c), (W - c, c), south, door_m)
    walls += _wall_with_doors((W - c, H - c), (c, H - c), north, door_m)
    for x in south:
        walls += [[e, c, e, c + frame_m] for e in (c + x - door_m / 2, c + x + door_m / 2)]
    for x in north:
        walls += [[e, H - c, e, H - c - frame_m] for e in (W - c - x - door_m / 2, W - c - x + door_m / 2)]
    m = c / 2
    route = np.array([[m, m], [W - m, m], [W - m, H - m], [m, H - m], [m, m]], float)
    return FloorPlan("ring_corridor", np.array(walls, float), route, closed=True)


def dead_end_corridor(length_m: float = 70.0, corridor_m: float = 2.0, door_every_m: float = 9.0,
                      door_m: float = 1.0, room_m: float = 4.0) -> FloorPlan:
    """A corridor closed at both ends with rooms off one side, driven out and back along its centre line.

    The south wall is plain; the north wall has a doorway every ``door_every_m`` (from 5 m in) into
    a room ``room_m`` wide and deep. Every revisit is in the corridor itself: no corner but its two
    end walls, seen down its length.
    """
    L, c = float(length_m), float(corridor_m)
    doors = list(np.arange(5.0, L - 3.0, door_every_m))                 # offsets from (L, c) westwards
    walls = [[0, 0, L, 0], [L, 0, L, c], [0, c, 0, 0]]
    walls += _wall_with_doors((L, c), (0, c), doors, door_m)
    half = room_m / 2
    for x in doors:
        cx = L - x
        walls += [[cx - half, c, cx - half, c + room_m], [cx - half, c + room_m, cx + half, c + room_m],
                  [cx + half, c + room_m, cx + half, c]]
    route = np.array([[1.0, c / 2], [L - 1.0, c / 2]])
    return FloorPlan("dead_end_corridor", np.array(walls, float), route, closed=False)


def _wall_with_doors(a, b, door_offsets_m, door_m: float) -> list[list[float]]:
    """Segments of wall a→b with gaps of ``door_m`` centred at distances ``door_offsets_m`` from a."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.hypot(*(b - a)))
    u = (b - a) / length
    cuts = [0.0]
    for d in sorted(door_offsets_m):
        cuts += [d - door_m / 2, d + door_m / 2]
    cuts.append(length)
    return [[*(a + u * s), *(a + u * e)] for s, e in zip(cuts[::2], cuts[1::2]) if e > s]


# Laser

def cast_rays(walls: np.ndarray, laser2map, angles_rad: np.ndarray, max_range_m: float) -> np.ndarray:
    """Distance (n,) m from the laser to the nearest wall along each beam; inf if none within max range.

    walls (s, 4) map frame, m; laser2map (3,) laser pose in the map frame; angles_rad (n,) laser frame.
    """
    px, py, th = (float(v) for v in laser2map)
    d = np.stack([np.cos(th + angles_rad), np.sin(th + angles_rad)], axis=1)   # (n, 2)
    a, e = walls[:, :2], walls[:, 2:] - walls[:, :2]                           # (s, 2)
    # Solve p + t d = a + u e for every beam/segment pair with 2D cross products
    w = a - np.array([px, py])                                                 # (s, 2)
    denom = d[:, 0:1] * e[:, 1] - d[:, 1:2] * e[:, 0]                          # (n, s)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / denom
        u = (w[:, 0] * d[:, 1:2] - w[:, 1] * d[:, 0:1]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
    t = np.where(ok, t, np.inf).min(axis=1)
    return np.where(t <= max_range_m, t, np.inf)


def simulate_scan(walls: np.ndarray, laser2map, stamp: float, rng: np.random.Generator, *,
                  n_beams: int = 180, fov_rad: float = np.pi, range_sigma_m: float = 0.01,
                  max_range_m: float = 30.0, range_min_m: float = 0.05) -> LaserScan:
    """A LaserScan from a laser pose (3,) in the map frame.

    Beam i points at -fov/2 + i*fov/n_beams (the CARMEN layout by default); ranges get
    Gaussian noise of ``range_sigma_m``; a beam with no wall within max range reports
    ``range_max`` (= max_range_m), which LaserScan reads as "no return".
    """
    increment = fov_rad / n_beams
    angles = -fov_rad / 2 + increment * np.arange(n_beams)
    ranges = cast_rays(walls, laser2map, angles, max_range_m)
    hit = np.isfinite(ranges)
    noisy = ranges + rng.normal(0.0, range_sigma_m, n_beams)
    ranges = np.where(hit, np.clip(noisy, range_min_m, None), max_range_m)
    return LaserScan(stamp=float(stamp), angle_min=-fov_rad / 2, angle_increment=increment,
                     range_min=range_min_m, range_max=max_range_m, ranges=ranges)


# Motion

def drive_route(route: np.ndarray, closed: bool, n_poses: int, period_s: float,
                speed_mps: float = 0.5, turn_rate_rad_s: float = 1.0) -> np.ndarray:
    """True poses (n_poses, 3), map frame, every ``period_s`` along the route.

    The robot starts at the first waypoint facing the first leg; it drives each
    leg straight at ``speed_mps``, then turns in place at ``turn_rate_rad_s`` to
    face the next. A closed route is driven again from the start; an open one
    is driven back and forth.
    """
    route = np.asarray(route, float)
    legs = np.diff(route, axis=0)
    keep = np.hypot(legs[:, 0], legs[:, 1]) > 1e-9
    starts, legs = route[:-1][keep], legs[keep]
    if legs.shape[0] == 0:
        raise ValueError(f"route needs two distinct waypoints, got {route.tolist()}")
    if not closed:  # back and forth
        starts = np.concatenate([starts, (starts + legs)[::-1]])
        legs = np.concatenate([legs, -legs[::-1]])
    heading = np.arctan2(legs[:, 1], legs[:, 0])
    length = np.hypot(legs[:, 0], legs[:, 1])
    turn = wrap_angle(np.roll(heading, -1) - heading)                # at the end of leg i
    # Motion primitives of one lap: drive leg i, then turn to face leg i + 1
    durations = np.column_stack([length / speed_mps, np.abs(turn) / turn_rate_rad_s]).reshape(-1)
    ends = np.cumsum(durations)
    t_in = np.mod(np.arange(n_poses) * period_s, ends[-1])
    idx = np.minimum(np.searchsorted(ends, t_in, side="right"), durations.size - 1)
    tau = t_in - (ends[idx] - durations[idx])                        # time into the primitive, s
    leg, on_turn = np.divmod(idx, 2)
    on_turn = on_turn.astype(bool)
    driven_m = np.where(on_turn, length[leg], np.minimum(speed_mps * tau, length[leg]))
    xy = starts[leg] + driven_m[:, None] * (legs[leg] / length[leg, None])
    turned = np.sign(turn[leg]) * np.minimum(turn_rate_rad_s * tau, np.abs(turn[leg]))
    th = heading[leg] + np.where(on_turn, turned, 0.0)
    return np.column_stack([xy, wrap_angle(th)])


def drift_odometry(true_poses: np.ndarray, rng: np.random.Generator,
                   level: NoiseLevel | str = NoiseLevel.medium) -> np.ndarray:
    """Dead-reckoned base poses (n, 3) in the odom frame from true poses (n, 3), map frame.

    Each true increment (in the previous base frame) is biased and perturbed
    (see :class:`OdometryDrift`) and chained; the odom frame coincides with the
    map frame at the first pose.
    """
    drift = DRIFT[NoiseLevel(level)]
    inc = between(true_poses[:-1], true_poses[1:])                   # (n-1, 3) base frame
    dist = np.hypot(inc[:, 0], inc[:, 1])
    rot = np.abs(inc[:, 2])
    sigma_t = drift.alpha1 * dist + drift.alpha2 * rot
    sigma_r = drift.alpha3 * rot + drift.alpha4 * dist
    noise = rng.standard_normal((inc.shape[0], 3))
    noisy = np.column_stack([
        inc[:, 0] * (1 + drift.scale_trans) + sigma_t * noise[:, 0],
        inc[:, 1] * (1 + drift.scale_trans) + sigma_t * noise[:, 1],
        inc[:, 2] * (1 + drift.scale_rot) + drift.heading_drift_rad_per_m * dist + sigma_r * noise[:, 2],
    ])
    odom = np.empty_like(true_poses)
    odom[0] = true_poses[0]
    for i in range(noisy.shape[0]):   # a chain: each pose depends on the previous one
        odom[i + 1] = compose(odom[i], noisy[i])
    return odom


def simulate_run(plan: FloorPlan, n_scans: int, rng: np.random.Generator,
                 noise_level: NoiseLevel | str = NoiseLevel.medium, *,
                 scan_period_s: float = 0.2, speed_mps: float = 0.5, turn_rate_rad_s: float = 1.0,
                 base2laser=(0.0, 0.0, 0.0), start_stamp_s: float = 0.0, **scan_options) -> SimRun:
    """Drive ``n_scans`` scans along the plan's route with drifting odometry.

    One scan every ``scan_period_s`` (0.1 m apart at the default 0.5 m/s);
    ``scan_options`` go to :func:`simulate_scan` (n_beams, fov_rad,
    range_sigma_m, max_range_m, range_min_m).
    """
    if n_scans < 1:
        raise ValueError(f"n_scans must be >= 1, got {n_scans}")
    base2laser = np.asarray(base2laser, float)
    stamps = start_stamp_s + scan_period_s * np.arange(n_scans)
    true_poses = drive_route(plan.route, plan.closed, n_scans, scan_period_s, speed_mps, turn_rate_rad_s)
    laser_poses = compose(true_poses, np.broadcast_to(base2laser, true_poses.shape))
    scans = tuple(simulate_scan(plan.walls, lp, t, rng, **scan_options)
                  for lp, t in zip(laser_poses, stamps))
    odom_poses = drift_odometry(true_poses, rng, noise_level)
    return SimRun(stamps, true_poses, odom_poses, scans, plan, base2laser)


# Camera spots (seed 001)

@dataclass(frozen=True)
class SimSpot:
    """One simulated camera spot: stamp s, laser id, pixel (u, v) px, range l m, and the wall index hit."""

    stamp: float
    laser_id: str
    u_px: float
    v_px: float
    range_m: float
    wall: int


def simulate_spots(walls: np.ndarray, base2map, stamp: float, rig, rng: np.random.Generator, *,
                   sigma_px: float = 0.5, sigma_range_m: float = 0.005, max_range_m: float = 10.0) -> list[SimSpot]:
    """The spots every laser of ``rig`` (frontends.spots.SpotRig) makes on the walls from one base pose.

    Each beam's horizontal trace is cast against the wall segments (s, 4); its wall gives the exact
    (u, v, l) by seed 001 eq. (3.24), then Gaussian pixel and range noise. A beam that meets no wall
    within ``max_range_m``, reaches the floor first, or images outside the picture gives no spot.
    """
    from cairn.frontends.spots import SpotError, measure, wall_lines

    lines = wall_lines(walls)
    out = []
    for laser_id, laser in rig.lasers.items():
        origin_map = compose(np.asarray(base2map, float), np.array([laser.position_m[0], laser.position_m[1], 0.0]))
        heading = float(np.arctan2(laser.direction_base[1], laser.direction_base[0]))
        horizontal = float(np.hypot(laser.direction_base[0], laser.direction_base[1]))
        per_wall = np.array([cast_rays(walls[i:i + 1], origin_map, np.array([heading]), max_range_m)[0]
                             for i in range(len(walls))])
        if not np.isfinite(per_wall).any():
            continue
        wall = int(np.argmin(per_wall))
        range_m = float(per_wall[wall]) / horizontal
        if laser.elevation_m + range_m * laser.direction_base[2] < 0.0:
            continue                                         # the beam meets the floor first
        try:
            u, v, l = measure(base2map, rig, laser_id, lines[wall])
        except SpotError:
            continue
        u, v = u + rng.normal(0.0, sigma_px), v + rng.normal(0.0, sigma_px)
        camera = rig.camera_of(laser_id)
        if not camera.contains(u, v):
            continue
        out.append(SimSpot(float(stamp), laser_id, float(u), float(v), float(l + rng.normal(0.0, sigma_range_m)),
                           wall))
    return out
