"""Scan matching: ICP accuracy, Censi covariance shape, degeneracy, local-minimum recovery."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.frontends.errors import DegenerateMatch
from cairn.frontends.icp import (IcpMetric, IcpParams, build_reference, match, recover_from_local_minimum,
                           reference_from_oriented)
from cairn.frontends.pose2d import wrap_angle
from cairn.frontends.scan import scan_normals
from worlds import (CORRIDOR_LASER, CORRIDOR_WALLS, DEFAULT_INCREMENT_RAD, FULL_CIRCLE, ROOM_LASER,
                    ROOM_WALLS, SINGLE_WALL, scan_pair, scan_points)

# Known displacements of the source laser in the reference laser's frame (x m, y m, theta rad)
DISPLACEMENTS = np.column_stack([np.random.default_rng(0).uniform(-0.3, 0.3, (4, 2)),
                                 np.random.default_rng(1).uniform(-0.1, 0.1, 4)])


def pose_error(estimate, truth) -> tuple[float, float]:
    """(position error m, heading error deg)."""
    e = np.asarray(estimate) - np.asarray(truth)
    return float(np.hypot(e[0], e[1])), float(np.degrees(abs(wrap_angle(e[2]))))


def oriented_reference(points: np.ndarray, angle_increment_rad: float):
    """Reference cloud with scan-order normals, as the pipeline builds its local maps."""
    normals, planar = scan_normals(points, angle_increment_rad)
    return reference_from_oriented(points, normals, planar)


@pytest.mark.parametrize("metric", list(IcpMetric))
@pytest.mark.parametrize("k", range(len(DISPLACEMENTS)))
def test_icp_recovers_a_known_displacement_in_a_room(metric, k):
    truth = DISPLACEMENTS[k]
    ref_pts, src_pts = scan_pair(ROOM_WALLS, ROOM_LASER, truth, np.random.default_rng(k), **FULL_CIRCLE)
    result = match(src_pts, build_reference(ref_pts), np.zeros(3), IcpParams(metric=metric))
    dist_m, angle_deg = pose_error(result.pose, truth)
    assert dist_m < 0.01 and angle_deg < 0.2, f"{metric.value}: off by {dist_m:.4f} m, {angle_deg:.3f} deg"
    assert not result.degenerate
    assert result.inlier_ratio > 0.8 and result.rmse_m < 0.03
    # a room constrains every direction: a small, well-conditioned covariance
    evals = np.linalg.eigvalsh(result.covariance[:2, :2])
    assert evals[-1] < 1e-4 and evals[-1] / evals[0] < 5.0


def test_corridor_covariance_is_long_along_the_corridor():
    rng = np.random.default_rng(0)
    truth = np.array([0.1, 0.05, 0.02])
    ref_pts, src_pts = scan_pair(CORRIDOR_WALLS, CORRIDOR_LASER, truth, rng)
    ref = oriented_reference(ref_pts, DEFAULT_INCREMENT_RAD)
    result = match(src_pts, ref, truth)
    evals, evecs = np.linalg.eigh(result.covariance[:2, :2])
    assert evals[1] > 100.0 * evals[0]
    # the corridor runs along map x; in the reference laser frame that is -heading
    axis = np.array([np.cos(-CORRIDOR_LASER[2]), np.sin(-CORRIDOR_LASER[2])])
    assert np.degrees(np.arccos(abs(evecs[:, 1] @ axis))) < 3.0
    # across the corridor the match stays tight
    assert abs(result.pose[2] - truth[2]) < np.radians(0.3)
    across = np.array([-axis[1], axis[0]])
    assert abs((result.pose[:2] - truth[:2]) @ across) < 0.01


@pytest.mark.parametrize("walls", [CORRIDOR_WALLS, SINGLE_WALL], ids=["corridor", "single_wall"])
def test_degenerate_flags_walls_that_leave_a_direction_free(walls):
    rng = np.random.default_rng(0)
    truth = np.array([0.1, 0.05, 0.02])
    ref_pts, src_pts = scan_pair(walls, CORRIDOR_LASER, truth, rng)
    assert match(src_pts, oriented_reference(ref_pts, DEFAULT_INCREMENT_RAD), truth).degenerate


def test_room_is_not_degenerate_with_the_same_reference_builder():
    rng = np.random.default_rng(0)
    truth = np.array([0.1, 0.05, 0.02])
    ref_pts, src_pts = scan_pair(ROOM_WALLS, ROOM_LASER, truth, rng)
    assert not match(src_pts, oriented_reference(ref_pts, DEFAULT_INCREMENT_RAD), truth).degenerate


def test_too_few_points_raise_degenerate_match():
    rng = np.random.default_rng(0)
    ref_pts = scan_points(ROOM_WALLS, ROOM_LASER, rng)
    reference = build_reference(ref_pts)
    with pytest.raises(DegenerateMatch):
        match(ref_pts[:10], reference, np.zeros(3))
    # points nowhere near the reference: nothing to associate
    with pytest.raises(DegenerateMatch):
        match(ref_pts + 50.0, reference, np.zeros(3))


# --- seed 003 recovery -------------------------------------------------------

RECOVERY = dict(quality_threshold_m2=0.05 ** 2, offset_m=0.25, offset_rad=0.1)   # as the pipeline calls it
ROOM_TRUTH = np.array([0.2, -0.1, 0.05])


def recovery_scene():
    rng = np.random.default_rng(0)
    ref_pts, src_pts = scan_pair(ROOM_WALLS, ROOM_LASER, ROOM_TRUTH, rng, n_beams=360, fov_rad=2 * np.pi)
    return src_pts, build_reference(ref_pts)


def share_weighted_quality(result) -> float:
    """What recovery minimises: mean squared residual over the squared inlier share."""
    return result.quality / max(result.inlier_ratio, 1e-3) ** 2


def test_recovery_fixes_a_bad_initial_guess():
    source, reference = recovery_scene()
    params = IcpParams()
    # Search seeded guesses 0.3-0.5 m and 15-25 degrees off for one where ICP alone settles
    # in a wrong basin with a poor quality index: the case seed 003's recovery is for
    rng = np.random.default_rng(0)
    for _ in range(200):
        offset = np.array([*rng.uniform(-0.5, 0.5, 2), rng.choice([-1, 1]) * rng.uniform(0.26, 0.44)])
        try:
            alone = match(source, reference, ROOM_TRUTH + offset, params)
        except DegenerateMatch:
            continue
        if pose_error(alone.pose, ROOM_TRUTH)[0] > 0.1 and alone.quality > RECOVERY["quality_threshold_m2"]:
            break
    else:
        pytest.fail("no guess found where ICP alone fails; the scene no longer exercises recovery")
    recovered = recover_from_local_minimum(source, reference, alone, params, **RECOVERY)
    dist_m, angle_deg = pose_error(recovered.pose, ROOM_TRUTH)
    assert dist_m < 0.01 and angle_deg < 0.2
    assert recovered.inlier_ratio > 0.9


def test_recovery_never_returns_a_worse_match():
    source, reference = recovery_scene()
    rng = np.random.default_rng(0)
    params = IcpParams()
    improved = 0
    for _ in range(120):
        guess = ROOM_TRUTH + np.array([*rng.uniform(-0.8, 0.8, 2), rng.uniform(-0.4, 0.4)])
        try:
            alone = match(source, reference, guess, params)
        except DegenerateMatch:
            continue
        recovered = recover_from_local_minimum(source, reference, alone, params, **RECOVERY)
        assert share_weighted_quality(recovered) <= share_weighted_quality(alone)
        improved += recovered is not alone
    assert improved > 0


def test_recovery_leaves_a_good_match_alone():
    source, reference = recovery_scene()
    params = IcpParams()
    good = match(source, reference, np.zeros(3), params)
    assert good.quality <= RECOVERY["quality_threshold_m2"]
    assert recover_from_local_minimum(source, reference, good, params, **RECOVERY) is good


def test_directions_held_by_few_pairs_lose_information():
    """A corridor whose length is pinned by four pairs (a door frame) keeps its cross-corridor
    information but trusts its along-corridor fit only in proportion to that support."""
    from cairn.frontends.icp import _limit_by_support
    rng = np.random.default_rng(0)
    walls = np.column_stack([np.zeros(200), np.ones(200)])          # normals across the corridor (y)
    frames = np.column_stack([np.ones(4), np.zeros(4)])             # four pairs along it (x)
    normals = np.vstack([walls, frames])
    J = np.column_stack([normals, rng.normal(0.0, 1.0, len(normals))])
    info = J.T @ J / 0.02 ** 2
    limited = _limit_by_support(info, J[:, :2].T @ J[:, :2], min_support=10.0)
    assert limited[1, 1] == pytest.approx(info[1, 1], rel=1e-9)     # 200 pairs: untouched
    assert limited[0, 0] == pytest.approx(info[0, 0] * 4.0 / 10.0, rel=1e-9)
    assert limited[2, 2] == pytest.approx(info[2, 2], rel=1e-9)     # heading block left alone
    full = _limit_by_support(info, J[:, :2].T @ J[:, :2], min_support=4.0)
    np.testing.assert_allclose(full, info, rtol=1e-9)
