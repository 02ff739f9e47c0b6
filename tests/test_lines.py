"""Line-segment extraction: polygon rooms, ray-cast worlds whose walls are known, regression, merging, covariance."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cairn.bench.sim import simulate_scan
from cairn.bench.world_geometry import nearest_primitive
from cairn.bench.world_sim import LaserSpec, drive_poses, simulate_world_scan
from cairn.bench.worlds import get_world
from cairn.frontends.lines import (ExtractionParams, LineFit, LineSegment, extract_segments, fit_line,
                             line_covariance, normalise_line, transform_segment)
from cairn.frontends.pose2d import compose, invert, transform_points, wrap_angle

SIGMA_M = 0.01
RHO_TOL_M = 0.02
ALPHA_TOL_RAD = math.radians(0.5)


# -- shared helpers (imported by test_line_association and test_pso) ----------

def polygon_walls(vertices) -> np.ndarray:
    """Walls (s, 4) of the closed polygon through vertices (s, 2), map frame, m."""
    v = np.asarray(vertices, float)
    return np.hstack([v, np.roll(v, -1, axis=0)])


def wall_line(wall: np.ndarray, frame_pose=(0.0, 0.0, 0.0)) -> tuple[float, float]:
    """(ρ, α) of a wall (4,) given in the map frame, expressed in the frame at ``frame_pose`` (map frame)."""
    a, b = transform_points(invert(np.asarray(frame_pose, float)), np.asarray(wall, float).reshape(2, 2))
    d = b - a
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    return normalise_line(float(n @ a), math.atan2(n[1], n[0]))


def line_error(seg: LineSegment, rho: float, alpha: float) -> tuple[float, float]:
    """(|Δρ| m, |Δα| rad) between a segment and a line; (ρ, α) and (-ρ, α + π) are one line."""
    d_alpha = float(wrap_angle(seg.alpha - alpha))
    if abs(d_alpha) > math.pi / 2:   # a line through the origin can come out with either normal
        return abs(seg.rho + rho), abs(float(wrap_angle(d_alpha + math.pi)))
    return abs(seg.rho - rho), abs(d_alpha)


def on_line(seg: LineSegment, rho: float, alpha: float, rho_tol_m: float = RHO_TOL_M,
            alpha_tol_rad: float = ALPHA_TOL_RAD) -> bool:
    d_rho, d_alpha = line_error(seg, rho, alpha)
    return d_rho < rho_tol_m and d_alpha < alpha_tol_rad


def scan_segments(walls: np.ndarray, pose, rng: np.random.Generator, *, n_beams: int = 720,
                  fov_rad: float = 2 * math.pi, sigma_m: float = SIGMA_M,
                  params: ExtractionParams | None = None, max_range_m: float = 30.0) -> list[LineSegment]:
    """Segments (sensor frame) of one simulated scan from ``pose`` (3,), map frame."""
    scan = simulate_scan(walls, np.asarray(pose, float), 0.0, rng, n_beams=n_beams, fov_rad=fov_rad,
                         range_sigma_m=sigma_m, max_range_m=max_range_m)
    params = params or ExtractionParams(range_sigma_m=max(sigma_m, 1e-4))
    return extract_segments(scan.points(), scan.ranges[scan.valid], scan.angle_increment, params)


ROOMS = {   # polygon vertices, and a pose inside from which every wall is in sight
    "rectangle": ([[0, 0], [6, 0], [6, 4], [0, 4]], (2.5, 1.5, 0.4)),
    "pentagon": ([[0, 0], [5, -1], [7, 2], [4, 5], [0, 4]], (3.0, 2.0, 1.0)),
    "hexagon": ([[0, 0], [3, -1.5], [6, 0], [6.5, 3], [3, 5], [-0.5, 3]], (3.0, 1.5, -0.5)),
    "chamfered": ([[0, 0], [6, 0], [6, 4], [0.7, 4], [0, 3.3]], (1.5, 2.6, 2.0)),
    "l_shaped": ([[0, 0], [8, 0], [8, 3], [3, 3], [3, 6], [0, 6]], (1.5, 1.5, 0.2)),
}


# -- polygon rooms ----------------------------------------------------------------

@pytest.mark.parametrize("fit", list(LineFit))
@pytest.mark.parametrize("room", sorted(ROOMS))
def test_every_wall_of_a_polygon_room_is_extracted_within_2cm_and_half_a_degree(room, fit):
    vertices, pose = ROOMS[room]
    walls = polygon_walls(vertices)
    segs = scan_segments(walls, pose, np.random.default_rng(0), params=ExtractionParams(fit=fit))
    long_walls = [w for w in walls if np.hypot(*(w[2:] - w[:2])) > 0.5]
    matched = set()
    for wall in long_walls:
        rho, alpha = wall_line(wall, pose)
        errors = [line_error(s, rho, alpha) for s in segs]
        hits = [j for j, (dr, da) in enumerate(errors) if dr < RHO_TOL_M and da < ALPHA_TOL_RAD]
        assert len(hits) == 1, f"{room} wall {wall.tolist()}: {len(hits)} segments, errors {errors}"
        matched.add(hits[0])
    assert len(segs) == len(long_walls), f"{room}: {len(segs)} segments for {len(long_walls)} walls"


def test_segments_are_normal_form_with_projected_endpoints():
    vertices, pose = ROOMS["hexagon"]
    for seg in scan_segments(polygon_walls(vertices), pose, np.random.default_rng(1)):
        assert seg.rho >= 0.0 and -math.pi <= seg.alpha < math.pi
        assert seg.endpoints.shape == (2, 2) and seg.covariance.shape == (2, 2)
        # Both endpoints lie on the line (they are projections onto it)
        np.testing.assert_allclose(seg.endpoints @ seg.normal, seg.rho, atol=1e-9)
        assert seg.n_points >= ExtractionParams().min_points


# -- ray-cast worlds whose walls are known --------------------------------------------

# Seed 001 ch. 5 extracts walls from a 180° laser in 0.5° steps; here that laser and each world's
# own (cairn.bench.worlds: range noise growing with range, dropouts, mixed pixels at depth edges,
# stray returns, glass) scan exact-truth floor plans from poses along a drive, and every segment
# is compared with the plan's walls, not with numbers the test was built from.
SEED001_LASER = LaserSpec("seed001-180deg", n_beams=361, increment_rad=math.radians(0.5), max_range_m=8.0,
                          range_sigma_m=0.01, dropout=0.005)
WORLD_CASES = {   # world, laser (None: the world's), poses' stride along its first drive, limits
    "office": ("office", None, 8, dict(off_wall=0.01, median_cm=0.6, recall=0.98)),
    "warehouse": ("warehouse", None, 10, dict(off_wall=0.035, median_cm=1.3, recall=0.98)),
    "home": ("home", None, 2, dict(off_wall=0.03, median_cm=1.0, recall=0.92)),
    "home-seed001-laser": ("home", SEED001_LASER, 2, dict(off_wall=0.02, median_cm=0.5, recall=0.93)),
}
OFF_WALL_M = 0.05          # a segment is off the plan when any point along it is this far from every wall
SEEN_RETURNS = 15          # a wall with this many returns within 3 cm of it in a scan is in plain sight


def world_scan_segments(world, laser, stride: int):
    """Per pose along the world's first drive: (laser2map, returns in the map frame, segments in the map frame)."""
    base2laser = np.asarray(world.base2laser, float)
    rng = np.random.default_rng(3)
    params = ExtractionParams(range_sigma_m=laser.range_sigma_m)
    for pose in drive_poses(next(iter(world.drives.values())), world.motion)[::stride]:
        laser2map = compose(pose, base2laser)
        scan = simulate_world_scan(world.geometry, laser, laser2map, 0.0, rng)
        segs = extract_segments(scan.points(), scan.ranges[scan.valid], scan.angle_increment, params)
        yield transform_points(laser2map, scan.points()), [transform_segment(s, laser2map) for s in segs]


@pytest.mark.parametrize("case", sorted(WORLD_CASES))
def test_segments_of_ray_cast_scans_lie_on_the_plans_walls_and_find_the_walls_in_sight(case):
    world_name, laser, stride, limits = WORLD_CASES[case]
    world = get_world(world_name)
    scans = list(world_scan_segments(world, laser or world.laser, stride))
    # One nearest-wall query for everything: 11 points along each segment's line (ρ, α) between its
    # ends, then every return
    t = np.linspace(0.0, 1.0, 11)[:, None]
    ends = [s.endpoints - np.outer(s.endpoints @ s.normal - s.rho, s.normal) for _, segs in scans for s in segs]
    samples = [a + t * (b - a) for a, b in ends]
    n_samples = 11 * len(samples)
    d, index = nearest_primitive(world.geometry, np.concatenate(samples + [r for r, _ in scans]))
    # Precision: how far each segment strays from the plan along its whole length
    worst = d[:n_samples].reshape(-1, 11).max(axis=1)
    # Recall: every wall in plain sight has a segment along it (its line within 2°, its ends within 5 cm)
    walls = world.geometry.segments
    seen = found = 0
    at = n_samples
    for returns, segs in scans:
        dr, ir = d[at:at + len(returns)], index[at:at + len(returns)]
        at += len(returns)
        counts = np.bincount(ir[(dr < 0.03) & (ir < len(walls))], minlength=len(walls))
        for w in np.flatnonzero(counts >= SEEN_RETURNS):
            a, b = walls[w, :2], walls[w, 2:]
            normal = np.array([a[1] - b[1], b[0] - a[0]]) / np.hypot(*(b - a))
            seen += 1
            found += any(abs(s.normal @ normal) > math.cos(math.radians(2.0))
                         and np.all(np.abs((s.endpoints - a) @ normal) < 0.05) for s in segs)
    off_wall = float(np.mean(worst > OFF_WALL_M))
    print(f"{case}: {len(worst)} segments, {off_wall:.2%} off the plan, median {np.median(worst) * 100:.2f} cm; "
          f"{found} of {seen} walls in sight found")
    assert len(worst) > 80 and seen > 80, (len(worst), seen)
    assert off_wall <= limits["off_wall"], f"{case}: {off_wall:.1%} of {len(worst)} segments off the plan"
    assert np.median(worst) * 100 <= limits["median_cm"], f"{case}: median {np.median(worst) * 100:.2f} cm"
    assert found / seen >= limits["recall"], f"{case}: {found} of {seen} walls in sight found"


# -- fits ---------------------------------------------------------------------------------

def test_regression_picks_y_of_x_or_x_of_y_by_spread_and_matches_orthogonal_fit_on_exact_points():
    s = np.linspace(-2.0, 2.0, 50)
    for alpha in np.radians([0.0, 30.0, 89.0, 90.0, 135.0, -60.0]):
        n, t = np.array([math.cos(alpha), math.sin(alpha)]), np.array([-math.sin(alpha), math.cos(alpha)])
        pts = 1.5 * n + s[:, None] * t
        for fit in LineFit:
            rho, a = fit_line(pts, fit)
            assert rho == pytest.approx(1.5, abs=1e-9)
            assert abs(wrap_angle(a - alpha)) < 1e-9


def test_regression_differs_from_orthogonal_fit_on_noisy_points_but_both_are_close():
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 3.0, 60)
    alpha = math.radians(50.0)
    normal, tangent = np.array([math.cos(alpha), math.sin(alpha)]), np.array([-math.sin(alpha), math.cos(alpha)])
    pts = 2.0 * normal + s[:, None] * tangent
    pts += rng.normal(0.0, 0.02, pts.shape)
    tls, reg = fit_line(pts, LineFit.total_least_squares), fit_line(pts, LineFit.regression)
    assert tls != reg
    for rho, a in (tls, reg):
        assert abs(rho - 2.0) < RHO_TOL_M and abs(wrap_angle(a - alpha)) < math.radians(1.0)


# -- merging ----------------------------------------------------------------------------------

def test_merging_joins_a_wall_split_in_two_by_a_gap():
    # The south wall has a 0.3 m slot: the scan sees two collinear pieces
    walls = np.array([[0, 0, 2.85, 0], [3.15, 0, 6, 0], [6, 0, 6, 4], [6, 4, 0, 4], [0, 4, 0, 0]], float)
    pose = (3.0, 2.0, 0.0)
    joined = scan_segments(walls, pose, np.random.default_rng(0))
    apart = scan_segments(walls, pose, np.random.default_rng(0), params=ExtractionParams(merge_gap_m=0.1))
    rho, alpha = wall_line(walls[0], pose)
    south = [s for s in joined if on_line(s, rho, alpha)]
    south_apart = [s for s in apart if on_line(s, rho, alpha, alpha_tol_rad=math.radians(2.0))]
    assert len(south_apart) == 2
    assert len(south) == 1
    assert south[0].length_m == pytest.approx(6.0, abs=0.1)
    assert south[0].n_points == sum(s.n_points for s in south_apart)
    assert line_error(south[0], rho, alpha)[1] < ALPHA_TOL_RAD


# -- covariance ----------------------------------------------------------------------------------

def _wall_points(n_beams: int, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    walls = np.array([[3.0, -2.0, 3.0, 2.0]])
    scan = simulate_scan(walls, np.zeros(3), 0.0, rng, n_beams=n_beams, fov_rad=math.pi, range_sigma_m=sigma_m)
    return scan.points()


def test_covariance_shrinks_with_more_points_and_grows_with_range_noise():
    rng = np.random.default_rng(0)
    cov = {}
    for n_beams in (180, 720):
        for sigma in (0.01, 0.03):
            seg = scan_segments(np.array([[3.0, -2.0, 3.0, 2.0]]), np.zeros(3), rng, n_beams=n_beams,
                                fov_rad=math.pi, sigma_m=sigma)[0]
            cov[n_beams, sigma] = np.diag(seg.covariance)
    assert np.all(cov[720, 0.01] < cov[180, 0.01]) and np.all(cov[720, 0.03] < cov[180, 0.03])
    assert np.all(cov[180, 0.03] > cov[180, 0.01]) and np.all(cov[720, 0.03] > cov[720, 0.01])
    # Propagated from the range noise: it scales with σ² for the same points
    pts = _wall_points(180, 0.01, rng)
    rho, alpha = fit_line(pts)
    np.testing.assert_allclose(line_covariance(pts, rho, alpha, 0.03), 9.0 * line_covariance(pts, rho, alpha, 0.01))


def test_covariance_matches_the_spread_of_repeated_fits():
    rng = np.random.default_rng(7)
    fits, predicted = [], []
    for _ in range(300):
        pts = _wall_points(180, 0.01, rng)
        rho, alpha = fit_line(pts)
        fits.append((rho, alpha))
        predicted.append(line_covariance(pts, rho, alpha, 0.01))
    empirical = np.cov(np.array(fits).T)
    model = np.mean(predicted, axis=0)
    np.testing.assert_allclose(np.sqrt(np.diag(empirical)), np.sqrt(np.diag(model)), rtol=0.15)


# -- frames ----------------------------------------------------------------------------------------

def test_transform_segment_moves_the_line_endpoints_and_covariance_between_frames():
    vertices, pose = ROOMS["pentagon"]
    walls = polygon_walls(vertices)
    for seg in scan_segments(walls, pose, np.random.default_rng(2)):
        in_map = transform_segment(seg, pose)
        np.testing.assert_allclose(in_map.endpoints, transform_points(pose, seg.endpoints), atol=1e-12)
        np.testing.assert_allclose(in_map.endpoints @ in_map.normal, in_map.rho, atol=1e-9)
        assert in_map.rho >= 0.0
        back = transform_segment(in_map, invert(np.asarray(pose)))
        assert back.rho == pytest.approx(seg.rho, abs=1e-9)
        assert abs(wrap_angle(back.alpha - seg.alpha)) < 1e-9
        np.testing.assert_allclose(back.covariance, seg.covariance, rtol=1e-6, atol=1e-14)
        # Same wall, same line, whichever frame it was fitted in
        wall = min(walls, key=lambda w: sum(line_error(seg, *wall_line(w, pose))))
        dr, da = line_error(in_map, *wall_line(wall))
        assert dr < RHO_TOL_M and da < ALPHA_TOL_RAD


def test_transform_segment_covariance_is_the_first_order_propagation():
    seg = LineSegment(2.0, 0.3, np.array([[1.6, 0.4], [2.2, -1.5]]), np.array([[4e-4, 1e-5], [1e-5, 9e-5]]), 50)
    a2b = np.array([1.0, -0.5, 0.7])
    rng = np.random.default_rng(0)
    draws = rng.multivariate_normal([seg.rho, seg.alpha], seg.covariance, 20000)
    moved = np.array([(m.rho, m.alpha) for m in (transform_segment(LineSegment(r, a, seg.endpoints, seg.covariance, 50),
                                                                    a2b) for r, a in draws)])
    np.testing.assert_allclose(np.cov(moved.T), transform_segment(seg, a2b).covariance, rtol=0.05, atol=1e-7)


def test_inputs_are_checked():
    from cairn.frontends.errors import FrontendError

    with pytest.raises(FrontendError, match="points must be"):
        extract_segments(np.zeros((10, 3)), np.zeros(10), 0.01)
    with pytest.raises(FrontendError, match="ranges must be"):
        extract_segments(np.zeros((10, 2)), np.zeros(9), 0.01)
