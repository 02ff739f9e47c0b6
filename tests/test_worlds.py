"""The exact-truth worlds: geometry and ray casting, the six plans and their drives, the referee's
odometry noise, and the wall-error and NEES metrics of ``cairn bench worlds``."""
from __future__ import annotations

import importlib.util
import json
import math
import random
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cairn.bench.sim import DRIFT, NoiseLevel, drift_odometry
from cairn.bench.world_geometry import Geometry, GlassModel, cast_rays, distance_to_geometry, nearest_primitive
from cairn.bench.world_metrics import edge_nees, pose2_log, summarise_nees, true_wall_line, wall_error
from cairn.bench.world_sim import drive_poses, route_length_m, simulate_drive, simulate_world_scan
from cairn.bench.worlds import BUILDERS, get_world
from cairn.frontends.pose2d import between, compose, transform_points

REPO_ROOT = Path(__file__).resolve().parents[1]
NOISY_ODOMETRY = REPO_ROOT.parent / "shared" / "bench" / "noisy_odometry.py"
WORLDS = sorted(BUILDERS)
ROOM = Geometry.build(segments=[[0, 0, 8, 0], [8, 0, 8, 6], [8, 6, 0, 6], [0, 6, 0, 0]], circles=[[5.0, 3.0, 0.5]])


def route_points(route: np.ndarray, step_m: float = 0.05) -> np.ndarray:
    """Points every ``step_m`` along a route's legs."""
    pts = [a + (b - a) * t for a, b in zip(route[:-1], route[1:])
           for t in np.linspace(0.0, 1.0, max(2, int(np.hypot(*(b - a)) / step_m) + 1))]
    return np.array(pts)


# -- geometry -------------------------------------------------------------------------

def test_rays_meet_segments_and_circles_at_their_distance():
    ranges = cast_rays(ROOM, [2.0, 3.0, 0.0], np.array([0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 4]), 30.0)
    # ahead: the circle's near side (centre 3 m ahead, radius 0.5); left wall 3 m; back wall 2 m
    np.testing.assert_allclose(ranges, [2.5, 3.0, 2.0, 3.0, 3.0 * math.sqrt(2)], atol=1e-9)
    grazing = cast_rays(ROOM, [2.0, 3.5, 0.0], np.array([0.0]), 30.0)          # tangent to the circle
    assert grazing[0] == pytest.approx(3.0, abs=1e-6)
    assert np.isinf(cast_rays(ROOM, [2.0, 3.0, 0.0], np.array([np.pi]), 1.5))[0]  # beyond max range


def test_glass_reflects_near_normal_incidence_and_mostly_lets_oblique_beams_through():
    pane = Geometry.build(segments=[[0, -50, 0, 50]], glass_segments=[[5, -50, 5, 50]])
    rng = np.random.default_rng(0)
    normal = cast_rays(pane, [2.0, 0.0, 0.0], np.zeros(200), 30.0, rng)
    assert np.all(normal == pytest.approx(3.0))                                 # specular return
    oblique = cast_rays(pane, [2.0, 0.0, 0.0], np.full(4000, math.radians(40)), 30.0, rng)
    through = np.isinf(oblique).mean()                                           # nothing behind the pane
    assert through == pytest.approx(GlassModel().pass_probability, abs=0.03)
    assert np.allclose(oblique[np.isfinite(oblique)], 3.0 / math.cos(math.radians(40)))
    assert np.all(cast_rays(pane, [2.0, 0.0, 0.0], np.full(10, math.radians(40)), 30.0) < 30)   # no rng: opaque


def test_nearest_primitive_is_exact():
    rng = np.random.default_rng(1)
    segs = rng.uniform(0, 30, (60, 4))
    circles = np.column_stack([rng.uniform(0, 30, (20, 2)), rng.uniform(0.05, 1.0, 20)])
    geometry = Geometry.build(segs, circles)
    pts = rng.uniform(-5, 35, (3000, 2))
    d, index = nearest_primitive(geometry, pts, cell_m=0.7)
    a, e = segs[:, :2], segs[:, 2:] - segs[:, :2]
    rel = pts[:, None] - a[None]
    u = np.clip((rel * e).sum(-1) / (e * e).sum(-1), 0, 1)
    brute = np.concatenate([np.linalg.norm(rel - u[..., None] * e, axis=-1),
                            np.abs(np.linalg.norm(pts[:, None] - circles[None, :, :2], axis=-1) - circles[:, 2])], axis=1)
    np.testing.assert_allclose(d, brute.min(axis=1), atol=1e-12)
    np.testing.assert_array_equal(index, brute.argmin(axis=1))


# -- the worlds are what they say ----------------------------------------------------------

def test_each_world_has_its_size_and_features():
    office, hall, corridor = get_world("office"), get_world("hall"), get_world("corridor")
    campus, warehouse, home = get_world("campus"), get_world("warehouse"), get_world("home")
    np.testing.assert_allclose(office.geometry.bounds, [[0, 0], [48, 30]])
    np.testing.assert_allclose(home.geometry.bounds, [[0, 0], [11, 8]])
    np.testing.assert_allclose(warehouse.geometry.bounds, [[0, 0], [52, 40]])
    assert office.geometry.glass.sum() >= 3 and home.geometry.glass.sum() == 1
    # Hall: 60 x 40 m inside (side rooms beyond), 15 pillars of 0.35 m on a 10 m grid
    walls = hall.geometry.segments
    assert walls[:, [0, 2]].min() <= 0 and np.isclose(walls[:, [0, 2]].max(), 60)
    pillars = hall.geometry.circles[hall.geometry.circles[:, 2] == 0.35]
    assert len(pillars) == 15 and np.all(np.mod(pillars[:, :2], 10) == 0)
    # Corridor: 300 m long, 2.2 m wide
    main = corridor.geometry.segments
    assert main[:, [0, 2]].min() == 0 and main[:, [0, 2]].max() == 300
    assert {tuple(s) for s in main[:2].tolist()} == {(0, 0, 0, 2.2), (300, 0, 300, 2.2)}
    # Campus: trees and posts as small circles, no enclosing wall
    assert len(campus.geometry.circles) >= 60 and campus.geometry.circles[:, 2].max() < 0.5
    up = cast_rays(campus.geometry, [55.0, 47.0, 0.0], np.radians(np.arange(0, 360, 1.0)), 80.0)
    assert np.isinf(up).sum() > 30                                   # open sky between the buildings
    # Warehouse: eight rows of racks, each row's uprights every 2.75 m on both faces
    uprights = warehouse.geometry.circles
    assert len(np.unique(np.round(uprights[:, 1], 2))) == 16 and np.allclose(np.diff(np.unique(uprights[:, 0]))[:5], 2.75)


def test_warehouse_aisles_look_alike():
    # The same place in two neighbouring aisles gives nearly the same scan: strong aliasing
    w = get_world("warehouse")
    angles = w.laser.angles_rad
    a = cast_rays(w.geometry, [20.0, 11.25, 0.0], angles, w.laser.max_range_m)
    b = cast_rays(w.geometry, [20.0, 15.65, 0.0], angles, w.laser.max_range_m)
    near = np.isfinite(a) & np.isfinite(b) & (a < 3) & (b < 3)
    assert near.sum() > 60 and np.median(np.abs(a[near] - b[near])) < 0.02


def test_hall_walls_are_mostly_15_to_40_m_away():
    w = get_world("hall")
    run = simulate_drive(w, "sweep", "none", seed=1, max_scans=200)
    ranges = np.concatenate([s.ranges[s.valid] for s in run.scans])
    assert 15 < np.median(ranges) < 40 and np.mean(ranges > 20) > 0.1


@pytest.mark.parametrize("name", WORLDS)
def test_drives_stay_clear_of_the_geometry_and_one_revisits(name):
    w = get_world(name)
    assert {d.revisits for d in w.drives.values()} == {True, False}
    for drive in w.drives.values():
        assert distance_to_geometry(w.geometry, route_points(drive.route)).min() >= 0.35, drive.name
        poses = drive_poses(drive, w.motion)
        path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])
        assert path[-1] == pytest.approx(route_length_m(drive.route), abs=w.motion.speed_mps * w.motion.scan_period_s)
        # Comes back within 1 m of a pose at least 20 m earlier along the path, or never within 2 m of one
        # more than 10 m earlier
        gap = np.hypot(*(poses[:, None, :2] - poses[None, :, :2]).transpose(2, 0, 1))
        later = path[:, None] - path[None, :]
        back = (gap < (1.0 if drive.revisits else 2.0)) & (later > (20.0 if drive.revisits else 10.0))
        assert back.any() == drive.revisits, drive.name


@pytest.mark.parametrize("name", WORLDS)
def test_lasers_are_real_sensors_and_scans_lie_on_the_truth(name):
    w = get_world(name)
    laser = w.laser
    assert 180 <= laser.n_beams <= 360 and 180 <= laser.fov_deg <= 360 and 10 <= laser.max_range_m <= 80
    run = simulate_drive(w, None, "medium", seed=3, max_scans=12)
    assert len(run.scans) == 12 and np.all(np.diff(run.stamps) > 0)
    assert all(s.ranges.size == laser.n_beams and s.angle_min == pytest.approx(laser.angle_min_rad) for s in run.scans)
    pts = np.concatenate([transform_points(compose(pose, run.base2laser), scan.points())
                          for pose, scan in zip(run.true_poses, run.scans)])
    d = distance_to_geometry(w.geometry, pts)
    # range noise, mixed pixels and stray returns leave a few off the surfaces, most on them
    assert np.median(d) < 0.03 and np.mean(d < 0.25) > 0.85


def test_scan_flaws_follow_the_laser_spec():
    rng = np.random.default_rng(4)
    laser = get_world("office").laser
    scans = [simulate_world_scan(ROOM, laser, [2.0, 3.0, 0.3], 0.0, rng) for _ in range(200)]
    exact = cast_rays(ROOM, [2.0, 3.0, 0.3], laser.angles_rad, laser.max_range_m)
    valid = np.array([s.valid for s in scans])
    err = np.array([s.ranges - exact for s in scans])[valid]
    assert 0.85 < valid.mean() < 1.0
    robust_sigma = 1.4826 * np.median(np.abs(err))
    expected = laser.range_sigma_m + laser.range_sigma_per_m * np.median(exact)
    assert robust_sigma == pytest.approx(expected, rel=0.15)


def test_mixed_pixels_fall_on_either_side_of_a_depth_edge():
    # A laser has no handedness: the spot straddling an edge is the beam before it as often as the
    # one after. Always the first beam (in scan order) would bias a matcher's heading on every edge.
    laser = replace(get_world("office").laser, mixed_pixel=1.0, stray=0.0, dropout=0.0, far_dropout=0.0,
                    range_sigma_m=0.0, range_sigma_per_m=0.0)
    rng = np.random.default_rng(5)
    pose = [2.0, 3.0, 0.3]
    exact = cast_rays(ROOM, pose, laser.angles_rad, laser.max_range_m)
    edges = np.flatnonzero(np.abs(np.diff(exact)) > laser.edge_m)       # the pillar's two silhouettes
    assert edges.size == 2
    before = after = 0
    for _ in range(100):
        mixed = np.abs(simulate_world_scan(ROOM, laser, pose, 0.0, rng).ranges - exact) > 1e-9
        assert np.all(mixed[edges] | mixed[edges + 1]) and mixed.sum() == edges.size   # one beam per edge
        before += int(mixed[edges].sum())
        after += int(mixed[edges + 1].sum())
    assert 0.35 < before / (before + after) < 0.65


# -- the referee's odometry noise --------------------------------------------------------

MOTIONS = [(0.4, 0.0, 0.0), (0.35, 0.02, 0.3), (0.0, 0.0, 0.4)]      # straight, drive and turn, turn in place


def referee_moments(d, level: str) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sigma of one noisy increment (x, y, θ) by noisy_odometry.py's formulas."""
    a1, a2, a3, a4, k_t, k_r, drift = {"low": (0.02, 0.005, 0.02, 0.005, 0.01, -0.01, 0.002),
                                       "medium": (0.05, 0.010, 0.05, 0.010, 0.02, -0.02, 0.005),
                                       "high": (0.10, 0.020, 0.10, 0.020, 0.03, -0.04, 0.010)}[level]
    dist, rot = math.hypot(d[0], d[1]), abs(d[2])
    sig_t, sig_r = a1 * dist + a2 * rot, a3 * rot + a4 * dist
    mean = np.array([d[0] * (1 + k_t), d[1] * (1 + k_t), d[2] * (1 + k_r) + drift * dist])
    return mean, np.array([sig_t, sig_t, sig_r])


def cairn_increments(d, level: str, n: int, seed: int) -> np.ndarray:
    """(n, 3) noisy increments cairn.bench.sim makes of n equal true increments d."""
    true = np.zeros((n + 1, 3))
    for i in range(n):
        true[i + 1] = compose(true[i], d)
    odom = drift_odometry(true, np.random.default_rng(seed), level)
    return between(odom[:-1], odom[1:])


@pytest.mark.parametrize("level", ["low", "medium", "high"])
def test_odometry_noise_has_the_referees_moments(level):
    n = 4000
    for k, d in enumerate(MOTIONS):
        inc = cairn_increments(d, level, n, seed=k)
        mean, sigma = referee_moments(d, level)
        # Mean within 4 standard errors, sigma within 6 % (its standard error is 1.1 % at n = 4000)
        np.testing.assert_allclose(inc.mean(axis=0), mean, atol=1e-12 + 4 * sigma.max() / math.sqrt(n))
        np.testing.assert_allclose(inc.std(axis=0), sigma, rtol=0.06, atol=1e-12)


def test_drift_table_is_the_referees():
    levels = {"low": (0.02, 0.005, 0.02, 0.005, 0.01, -0.01, 0.002),
              "medium": (0.05, 0.010, 0.05, 0.010, 0.02, -0.02, 0.005),
              "high": (0.10, 0.020, 0.10, 0.020, 0.03, -0.04, 0.010)}
    for name, values in levels.items():
        d = DRIFT[NoiseLevel(name)]
        assert (d.alpha1, d.alpha2, d.alpha3, d.alpha4, d.scale_trans, d.scale_rot,
                d.heading_drift_rad_per_m) == values


@pytest.mark.skipif(not NOISY_ODOMETRY.is_file(), reason="needs ../shared/bench/noisy_odometry.py")
@pytest.mark.parametrize("level", ["medium", "high"])
def test_odometry_noise_matches_noisy_odometry_py_samples(level):
    spec = importlib.util.spec_from_file_location("noisy_odometry", NOISY_ODOMETRY)
    referee = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(referee)
    n = 4000
    for k, d in enumerate(MOTIONS):
        rng = random.Random(k)
        theirs = np.array([referee.noisy_increment(d, level, rng) for _ in range(n)])
        ours = cairn_increments(d, level, n, seed=100 + k)
        se = np.sqrt(theirs.var(axis=0) / n + ours.var(axis=0) / n)
        assert np.all(np.abs(ours.mean(axis=0) - theirs.mean(axis=0)) <= 4 * se + 1e-12)
        np.testing.assert_allclose(ours.std(axis=0), theirs.std(axis=0), rtol=0.08, atol=1e-12)


def test_same_seed_same_scans_at_every_level():
    w = get_world("home")
    medium, high = (simulate_drive(w, "once", level, seed=2, max_scans=20) for level in ("medium", "high"))
    assert all(np.array_equal(a.ranges, b.ranges) for a, b in zip(medium.scans, high.scans))
    assert not np.allclose(medium.odom_poses, high.odom_poses)
    np.testing.assert_allclose(medium.odom_poses[0], medium.true_poses[0])


# -- metrics ----------------------------------------------------------------------------------

def test_wall_error_of_a_known_offset():
    # Returns on the east wall (x = 8) and on the circle, seen from a laser 10 cm ahead of the base
    base2laser = np.array([0.1, 0.0, 0.0])
    true_base = np.array([[2.0, 1.5, 0.0], [2.0, 4.5, 0.0]])
    wall_pts = np.column_stack([np.full(40, 8.0 - 2.1), np.linspace(-1.0, 1.0, 40)])       # laser frame
    assert wall_error(ROOM, true_base, [wall_pts, wall_pts], base2laser).median_m == pytest.approx(0.0, abs=1e-12)
    shifted = true_base + [0.05, 0.0, 0.0]                                                # 5 cm too far east
    e = wall_error(ROOM, shifted, [wall_pts, wall_pts], base2laser)
    assert e.returns == 80 and e.median_m == pytest.approx(0.05) and e.p90_m == pytest.approx(0.05)
    # Distances 0, 1, ..., 9 cm from the circle: median 4.5 cm, 90th percentile 8.1 cm
    r = 0.5 + 0.01 * np.arange(10)
    ring = np.column_stack([5.0 + r, np.full(10, 3.0)]) - [2.1, 3.0]
    e = wall_error(ROOM, [[2.0, 3.0, 0.0]], [ring], base2laser)
    assert e.median_m == pytest.approx(0.045) and e.p90_m == pytest.approx(0.081)


def test_pose_log_is_gtsams():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.normal(0, 2, (50, 2)), rng.uniform(-3, 3, 50)])
    poses[0, 2] = 0.0
    expected = np.array([gtsam.Pose2.Logmap(gtsam.Pose2(*p)) for p in poses])
    np.testing.assert_allclose(pose2_log(poses), expected, atol=1e-12)


def test_nees_of_honest_and_of_optimistic_covariances():
    rng = np.random.default_rng(6)
    n = 3000
    true = np.column_stack([np.cumsum(rng.uniform(0.2, 0.5, n + 1)), rng.normal(0, 0.1, n + 1),
                            rng.uniform(-1, 1, n + 1)])
    cov = np.diag([0.02, 0.01, 0.01]) ** 2
    truth = between(true[:-1], true[1:])
    noise = rng.multivariate_normal(np.zeros(3), cov, n)
    # measurement z with Log(z⁻¹ truth) = noise: z = truth ∘ Exp(noise)⁻¹, to first order truth ∘ (-noise)
    z = compose(truth, -noise)
    i, j = np.arange(n), np.arange(1, n + 1)
    honest, dof = edge_nees(i, j, z, np.broadcast_to(np.linalg.inv(cov), (n, 3, 3)), true)
    assert np.all(dof == 3) and honest.mean() / 3 == pytest.approx(1.0, abs=0.08)
    optimistic, _ = edge_nees(i, j, z, np.broadcast_to(np.linalg.inv(cov / 4), (n, 3, 3)), true)
    assert optimistic.mean() / 3 == pytest.approx(4.0, rel=0.08)
    # A corridor edge: no information along x counts one dimension fewer
    free_x = np.linalg.inv(cov)
    free_x[0, 0] = 1e-4
    _, dof = edge_nees(i[:1], j[:1], z[:1], free_x[None], true)
    assert dof[0] == 2
    rows = [{"kind": "fused", "nees": float(v), "dof": 3} for v in honest]
    summary = summarise_nees(rows)["fused"]
    assert summary["edges"] == n and summary["ratio"] == pytest.approx(honest.mean() / 3)
    assert summary["outliers"] == pytest.approx(0.01, abs=0.006)


def test_true_wall_line():
    # The wall y = 2 (either direction): ρ = 2, α = π/2
    np.testing.assert_allclose(true_wall_line(np.array([0.0, 2.0, 5.0, 2.0])), [2.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(true_wall_line(np.array([5.0, 2.0, 0.0, 2.0])), [2.0, math.pi / 2], atol=1e-12)
    rho, alpha = true_wall_line(np.array([3.0, -1.0, 3.0, 4.0]))
    assert rho == pytest.approx(3.0) and math.cos(alpha) == pytest.approx(1.0)


# -- the command --------------------------------------------------------------------------------

def test_cairn_bench_worlds_end_to_end(tmp_path, capsys):
    from cairn.clients.cli import main

    assert main(["bench", "worlds", "--worlds", "home/tour", "--levels", "medium", "--seeds", "1", "--max-scans", "50",
                 "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split()[:5] == ["world", "drive", "level", "seed", "scans"]
    row = lines[2].split()
    assert row[:5] == ["home", "tour", "medium", "1", "50"]
    report = json.loads(lines[-1])
    (run,) = report["runs"]
    assert run["scores"]["coverage"] == 1.0 and run["scores"]["ate_rmse"] < 0.05 < run["odometry_ate_m"]
    assert float(row[5]) == pytest.approx(run["scores"]["ate_rmse"], abs=1e-4)
    assert 0 < run["wall_floor"]["median_m"] <= run["wall_error"]["median_m"] < 0.05
    assert {"fused", "line"} <= run["nees"].keys() and run["nees"]["fused"]["dof"] == 3
    assert report["summary"][0]["target_m"] == 0.02 and "all" in report["nees_over_worlds"]
    assert any(line.startswith("NEES / dimension") for line in lines)
    assert (tmp_path / "home-tour-medium-1.map.png").is_file() and (tmp_path / "home-tour-medium-1.plan.png").is_file()
    assert (tmp_path / "home-tour-medium-1.truth.tum").is_file()


def test_an_unknown_world_or_drive_is_refused_by_name():
    from cairn.bench.world_matrix import world_cases
    from cairn.bench.world_sim import WorldError

    with pytest.raises(WorldError, match="unknown world 'moon'"):
        world_cases(["moon"])
    with pytest.raises(WorldError, match="world 'home' has no drive 'attic'"):
        world_cases(["home/attic"])
    assert len(world_cases(["home", "hall/cross"], ["medium"], [1, 2])) == 6


def test_line_nees_finds_the_true_wall_of_a_segment_across_collinear_pieces():
    from cairn.bench.world_metrics import LineSighting, line_rows
    from cairn.frontends.scan import LaserScan
    from cairn.graph.line_map import scan_segments

    # A wall y = 2 made of 1 m pieces 0.2 m apart, each piece's short sides drawn (pallets side by side):
    # the segment seen along it must be scored against y = 2, not against a side
    pieces = [rect for x in np.arange(-6.0, 6.0, 1.2)
              for rect in ([x, 2.0, x, 2.6], [x + 1.0, 2.0, x + 1.0, 2.6], [x, 2.0, x + 1.0, 2.0])]
    geometry = Geometry.build(pieces)
    angles = np.radians(np.arange(30.0, 150.0, 0.5))
    ranges = cast_rays(geometry, [0.0, 0.0, 0.0], angles, 30.0)
    ranges = np.where(np.isfinite(ranges), ranges, 30.0)
    scan = LaserScan(0.0, float(angles[0]), float(np.radians(0.5)), 0.05, 30.0, ranges)
    points = scan.points()
    segments = scan_segments(points, scan.angle_increment, 2.0)
    assert segments
    sightings = [LineSighting(0, k, np.array([s.rho, s.alpha]), s.covariance, (0.04, 0.035))
                 for k, s in enumerate(segments)]
    rows = line_rows(sightings, [points], np.zeros((1, 3)), np.zeros(3), geometry, scan.angle_increment, 2.0)
    assert len(rows) == len(segments) and all(r["nees"] < 0.5 for r in rows)
