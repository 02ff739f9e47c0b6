"""X1SMSM recovers known pose offsets from panoramic scans in the simulator's floor plans (seed 004 §5)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cairn.bench.sim import cast_rays, l_shaped_floor, rooms_floorplan
from cairn.frontends.errors import FrontendError
from cairn.frontends.pose2d import wrap_angle
from cairn.frontends.raycast import GridMap, SegmentMap
from cairn.frontends.x1smsm import (X1smsmParams, close_scan, global_localise, map_scan_function, rank_hypotheses,
                              x1smsm_match)

N_RAYS = 360
ANGLES = -math.pi + (2 * math.pi / N_RAYS) * np.arange(N_RAYS)
MAX_RANGE_M = 30.0
SIGMA_M = 0.01


def real_scan(walls, pose, rng, sigma_m: float = SIGMA_M) -> np.ndarray:
    """A panoramic scan (N_RAYS,) from ``pose`` with Gaussian range noise; no return = max range."""
    r = cast_rays(walls, pose, ANGLES, MAX_RANGE_M)
    return np.where(np.isfinite(r), r + rng.normal(0.0, sigma_m, r.size), MAX_RANGE_M)


def errors(pose, truth) -> tuple[float, float]:
    return float(np.hypot(*(pose[:2] - truth[:2]))), abs(float(wrap_angle(pose[2] - truth[2])))


OFFSETS = [(0.15, -0.1, 0.5), (-0.2, 0.2, -0.7), (0.05, 0.18, 0.2)]


@pytest.mark.parametrize("offset", OFFSETS, ids=lambda o: f"{o[0]}_{o[1]}_{o[2]}")
def test_recovers_offsets_in_the_l_shaped_floor(offset):
    walls = l_shaped_floor().walls
    truth = np.array([3.0, 5.0, 0.4])                          # room A
    rng = np.random.default_rng(0)
    ranges = real_scan(walls, truth, rng)
    fn = map_scan_function(SegmentMap(walls), MAX_RANGE_M)
    res = x1smsm_match(ranges, ANGLES, fn, truth + np.array(offset),
                       X1smsmParams(max_range_m=MAX_RANGE_M, sigma_real_m=SIGMA_M))
    dxy, dth = errors(res.pose, truth)
    assert dxy < 0.03 and dth < math.radians(1.0), (dxy, math.degrees(dth), res)
    assert res.converged and res.mean_abs_m < 0.05


def test_recovers_offsets_in_a_random_rooms_floorplan():
    plan = rooms_floorplan(np.random.default_rng(3))
    walls = plan.walls
    fn = map_scan_function(SegmentMap(walls), MAX_RANGE_M)
    rng = np.random.default_rng(1)
    for waypoint in plan.route[:3]:
        truth = np.array([waypoint[0], waypoint[1], rng.uniform(-math.pi, math.pi)])
        guess = truth + np.array([*rng.uniform(-0.2, 0.2, 2), rng.uniform(-math.pi / 4, math.pi / 4)])
        res = x1smsm_match(real_scan(walls, truth, rng), ANGLES, fn, guess,
                           X1smsmParams(max_range_m=MAX_RANGE_M, sigma_real_m=SIGMA_M))
        dxy, dth = errors(res.pose, truth)
        assert dxy < 0.05 and dth < math.radians(1.5), (waypoint, dxy, math.degrees(dth))


def test_matches_against_an_occupancy_grid_map():
    walls = l_shaped_floor().walls
    res_m = 0.05
    # rasterise the walls: sample each densely and mark its cells
    pts = np.concatenate([np.linspace(w[:2], w[2:], int(np.hypot(*(w[2:] - w[:2])) / 0.01) + 2) for w in walls])
    origin = np.array([-1.0, -1.0])
    cells = np.floor((pts - origin) / res_m).astype(int)
    occ = np.zeros((cells[:, 1].max() + 5, cells[:, 0].max() + 5), bool)
    occ[cells[:, 1], cells[:, 0]] = True
    fn = map_scan_function(GridMap(occ, origin, res_m), MAX_RANGE_M)
    truth = np.array([3.0, 5.0, 0.4])
    rng = np.random.default_rng(2)
    res = x1smsm_match(real_scan(walls, truth, rng), ANGLES, fn, truth + np.array([0.12, -0.15, -0.4]),
                       X1smsmParams(max_range_m=MAX_RANGE_M, sigma_real_m=SIGMA_M, sigma_map_m=res_m / 2))
    dxy, dth = errors(res.pose, truth)
    assert dxy < 0.06 and dth < math.radians(1.5), (dxy, math.degrees(dth))


def test_a_closed_180_degree_scan_still_corrects_the_pose():
    walls = l_shaped_floor().walls
    truth = np.array([3.0, 5.0, 0.4])
    inc = math.pi / 180
    partial = cast_rays(walls, truth, -math.pi / 2 + inc * np.arange(180), MAX_RANGE_M)
    ranges, angles, seen = close_scan(partial, -math.pi / 2, inc, MAX_RANGE_M)
    assert ranges.shape == (360,) and seen.sum() == 180
    assert np.allclose(ranges[~seen], min(partial[0], partial[-1]))        # the §6.1 arc
    fn = map_scan_function(SegmentMap(walls), MAX_RANGE_M)
    guess = truth + np.array([0.1, -0.1, 0.15])
    res = x1smsm_match(ranges, angles, fn, guess, X1smsmParams(max_range_m=MAX_RANGE_M, sigma_real_m=SIGMA_M),
                       seen=seen)
    assert sum(errors(res.pose, truth)) < 0.5 * sum(errors(guess, truth)), res


def test_ranks_hypotheses_by_caer_and_localises_globally():
    walls = l_shaped_floor().walls
    truth = np.array([9.0, 5.0, -1.0])                                     # room B
    rng = np.random.default_rng(4)
    ranges = real_scan(walls, truth, rng)
    fn = map_scan_function(SegmentMap(walls), MAX_RANGE_M)
    xs, ys = np.meshgrid(np.arange(1.0, 12.0, 1.0), np.arange(1.0, 8.0, 1.0))
    cloud = np.column_stack([xs.ravel(), ys.ravel(), rng.uniform(-math.pi, math.pi, xs.size)])
    ranked, caers = rank_hypotheses(ranges, ANGLES, fn, cloud, MAX_RANGE_M)
    assert np.all(np.diff(caers) >= 0)
    assert np.hypot(*(ranked[0, :2] - truth[:2])) < 1.5
    res = global_localise(ranges, ANGLES, fn, cloud, X1smsmParams(max_range_m=MAX_RANGE_M, sigma_real_m=SIGMA_M,
                                                                  xy_bound_m=1.0), top=3)
    dxy, dth = errors(res.pose, truth)
    assert dxy < 0.05 and dth < math.radians(1.0), (dxy, math.degrees(dth))


def test_rejects_scans_that_are_not_panoramic():
    fn = map_scan_function(SegmentMap(l_shaped_floor().walls), MAX_RANGE_M)
    angles = -math.pi / 2 + (math.pi / 180) * np.arange(180)
    with pytest.raises(FrontendError, match="panoramic"):
        x1smsm_match(np.ones(180), angles, fn, np.zeros(3))
