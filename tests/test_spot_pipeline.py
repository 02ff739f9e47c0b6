"""Camera spots in the SLAM pipeline: anchoring, wall association, factors that correct the trajectory."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from cairn.bench.sim import simulate_run, simulate_spots, square_room
from cairn.frontends.spots import SpotError, SpotMeasurement
from cairn.graph.config import SessionConfig
from cairn.graph.pipeline import SlamPipeline
from cairn.graph.spot_map import direct_spot_factor, offset_spot_on_line_factor
from cairn.graph.spot_factors import spot_noise
from worlds import position_errors

# A forward camera and three spot lasers fanned across it, as on seed 001's robot (heights in m)
RIG = {
    "cameras": {"camera": {"width_px": 640, "height_px": 480, "fx_px": 500.0, "fy_px": 500.0,
                           "cx_px": 320.0, "cy_px": 240.0, "position_m": (0.1, 0.0, 0.3)}},
    "lasers": {"left": {"phi_rad": 0.5, "beta_rad": 0.02, "elevation_m": 0.25},
               "centre": {"phi_rad": 0.0, "beta_rad": 0.02, "elevation_m": 0.25},
               "right": {"phi_rad": -0.5, "beta_rad": 0.02, "elevation_m": 0.25}},
}


def spot_config(walls=None, **extra) -> SessionConfig:
    spots = {**RIG, "walls": [] if walls is None else [tuple(w) for w in walls]}
    return SessionConfig(spots=spots, **extra)


def feed(pipeline, run, rig, rng, with_spots: bool) -> int:
    """Odometry, scans and (optionally) the spots at every scan pose; returns spots sent."""
    sent = 0
    for i, scan in enumerate(run.scans):
        pipeline.add_odometry(float(run.stamps[i]), run.odom_poses[i])
        pipeline.add_scan(scan)
        if with_spots:
            for s in simulate_spots(run.plan.walls, run.true_poses[i], float(run.stamps[i]), rig, rng):
                pipeline.add_spot(s.stamp, s.laser_id, s.u_px, s.v_px, s.range_m, 0.5, 0.005)
                sent += 1
    return sent


@pytest.fixture(scope="module")
def square_run():
    return simulate_run(square_room(), 200, np.random.default_rng(4), "high")


def test_spots_on_known_walls_correct_odometry_drift(square_run):
    run = square_run
    config = spot_config(run.plan.walls, fusion="odometry", loop_closure={"enabled": False})
    rig = config.spots.rig()
    rmse = {}
    for with_spots in (False, True):
        pipeline = SlamPipeline(config)
        sent = feed(pipeline, run, rig, np.random.default_rng(1), with_spots)
        poses = pipeline.snapshot().poses
        rmse[with_spots] = float(np.sqrt(np.mean(position_errors(poses, run.true_poses) ** 2)))
        if with_spots:
            status = pipeline.status()["spots"]
            assert sent > 300 and status["processed"] == sent and status["pending"] == 0
            assert status["factors"] > 0.9 * sent
    assert rmse[True] < 0.5 * rmse[False], rmse
    assert rmse[True] < 0.1, rmse


def test_spot_records_lie_on_the_walls_they_were_put_on(square_run):
    run = square_run
    config = spot_config(run.plan.walls, fusion="odometry", loop_closure={"enabled": False})
    pipeline = SlamPipeline(config)
    feed(pipeline, run, config.spots.rig(), np.random.default_rng(2), True)
    spots = pipeline.snapshot().spots
    assert spots
    walls = np.asarray(run.plan.walls)
    on_walls = [s for s in spots if s["factor"]]
    assert len(on_walls) > 0.9 * len(spots)         # the rest: near a corner, two walls within the gate
    for s in on_walls[::10]:
        a, b = walls[s["wall"], :2], walls[s["wall"], 2:]
        d = b - a
        dist = abs(d[0] * (s["point"][1] - a[1]) - d[1] * (s["point"][0] - a[0])) / np.hypot(*d)
        assert dist < 0.1, s
        cov = np.asarray(s["covariance"])
        assert np.all(np.linalg.eigvalsh(cov) > -1e-12) and np.trace(cov) > 0


def test_a_spot_the_rig_cannot_take_is_refused_by_field():
    pipeline = SlamPipeline(spot_config())
    with pytest.raises(SpotError) as err:
        pipeline.add_spot(0.0, "nope", 10.0, 10.0, 1.0)
    assert err.value.field == "laser_id"
    with pytest.raises(SpotError) as err:
        pipeline.add_spot(0.0, "left", 700.0, 10.0, 1.0)
    assert err.value.field == "u_px"
    with pytest.raises(SpotError) as err:
        pipeline.add_spot(0.0, "left", 10.0, 10.0, -1.0)
    assert err.value.field == "range_m"


def _numerical_jacobian(factor, values, key, eps=1e-6):
    base = values.atPose2(key)
    e0 = factor.unwhitenedError(values)
    cols = []
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        v = gtsam.Values(values)
        v.update(key, base.retract(d))
        cols.append((factor.unwhitenedError(v) - e0) / eps)
    return np.column_stack(cols)


def test_offset_factors_jacobians_match_numerical_ones():
    config = spot_config(square_room().walls)
    rig = config.spots.rig()
    pose_kf, rel = np.array([2.0, 3.0, 0.4]), np.array([0.3, -0.1, 0.2])
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2(*pose_kf))
    spot = SpotMeasurement("centre", 300.0, 250.0, 5.0)
    wall_line = (8.0, 0.0)                                  # x = 8
    f = direct_spot_factor(X(0), rel, rig, spot, wall_line, spot_noise(0.5, 0.005))
    analytic = f.linearize(values).jacobian()[0]
    sigmas = np.array([0.5, 0.5, 0.005])
    np.testing.assert_allclose(analytic * sigmas[:, None], _numerical_jacobian(f, values, X(0)), atol=1e-4)

    line_key = gtsam.symbol("L", 0)
    # The wall (ρ, α) = (8 m, 0.05 rad) as the graph keeps a line landmark (graph.line_factors): a Pose2 on it
    values.insert(line_key, gtsam.Pose2(8.0 * math.cos(0.05), 8.0 * math.sin(0.05), 0.05 - math.pi / 2))
    g = offset_spot_on_line_factor(X(0), line_key, rel, np.array([5.0, 0.2]), gtsam.noiseModel.Isotropic.Sigma(1, 1.0))
    jacobian = g.linearize(values).jacobian()[0]
    np.testing.assert_allclose(jacobian[:, :3], _numerical_jacobian(g, values, X(0)), atol=1e-5)
    np.testing.assert_allclose(jacobian[:, 3:], _numerical_jacobian(g, values, line_key), atol=1e-5)


def test_without_a_wall_map_spots_land_on_line_landmarks(square_run):
    run = square_run
    config = spot_config(None, lines={"enabled": True}, loop_closure={"enabled": False})
    pipeline = SlamPipeline(config)
    feed(pipeline, run, config.spots.rig(), np.random.default_rng(5), True)
    spots = pipeline.snapshot().spots
    on_lines = [s for s in spots if s["landmark"] is not None]
    assert pipeline.status()["spots"]["factors"] == len(on_lines) > 0.5 * len(spots)
    assert all(s["wall"] is None for s in spots)
    landmarks = pipeline.line_landmarks()
    for s in on_lines[::10]:
        rho, alpha = landmarks[s["landmark"]]
        assert abs(math.cos(alpha) * s["point"][0] + math.sin(alpha) * s["point"][1] - rho) < 0.1
