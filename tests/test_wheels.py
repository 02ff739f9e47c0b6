"""Wheel-tick and IMU odometry (frontends.wheels) and the replay's stream synthesis (clients.wheel_synth)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.clients.wheel_synth import synthesize_wheel_streams
from cairn.frontends.errors import FrontendError
from cairn.frontends.pose2d import between
from cairn.frontends.wheels import WheelImuOdometry, arc_jacobians, arc_step
from cairn.graph.config import WheelConfig

DIAMETER_M, TICKS, TRACK_M = 0.2, 1024.0, 0.5
METRES_PER_TICK = math.pi * DIAMETER_M / TICKS


def odometry(**kwargs) -> WheelImuOdometry:
    return WheelImuOdometry(DIAMETER_M, TICKS, TRACK_M, **kwargs)


def constant_motion(v_m_s: float, omega_rad_s: float, duration_s: float, wheel_hz=40.0, imu_hz=100.0):
    """Exact (fractional) ticks and yaw rates of a drive at constant v, ω: wheel (k, 3) and imu (j, 2) rows."""
    t_w = np.arange(0.0, duration_s + 1e-9, 1.0 / wheel_hz)
    left = (v_m_s - 0.5 * TRACK_M * omega_rad_s) * t_w / METRES_PER_TICK
    right = (v_m_s + 0.5 * TRACK_M * omega_rad_s) * t_w / METRES_PER_TICK
    t_i = np.arange(0.0, duration_s + 1.0 / imu_hz, 1.0 / imu_hz)
    return np.column_stack([t_w, left, right]), np.column_stack([t_i, np.full_like(t_i, omega_rad_s)])


def feed(odo: WheelImuOdometry, wheels, imu=(), order: str = "stamp"):
    """Feed both streams; ``order``: stamp (merged), wheels_first, imu_first. Returns the outputs."""
    events = [(w[0], 1, w) for w in wheels] + [(m[0], 0, m) for m in imu]
    if order == "stamp":
        events.sort(key=lambda e: e[:2])
    elif order == "imu_first":
        events.sort(key=lambda e: (e[1], e[0]))
    out = []
    for _, kind, m in events:
        out += odo.add_wheels(*m) if kind == 1 else odo.add_imu(*m)
    return out


def exact_pose(v, omega, t):
    if abs(omega) < 1e-12:
        return np.array([v * t, 0.0, 0.0])
    r = v / omega
    return np.array([r * math.sin(omega * t), r * (1 - math.cos(omega * t)),
                     math.remainder(omega * t, 2 * math.pi)])


# -- motion model -------------------------------------------------------------

@pytest.mark.parametrize("use_imu", [False, True])
def test_straight_line_is_exact(use_imu):
    wheels, imu = constant_motion(0.5, 0.0, 10.0)
    out = feed(odometry(use_imu_yaw=use_imu), wheels, imu if use_imu else ())
    assert len(out) == len(wheels)
    np.testing.assert_allclose(out[-1].pose, [5.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("use_imu", [False, True])
@pytest.mark.parametrize("omega", [0.3, -1.2])
def test_constant_curvature_arc_is_exact(use_imu, omega):
    wheels, imu = constant_motion(0.4, omega, 12.0)
    out = feed(odometry(use_imu_yaw=use_imu), wheels, imu if use_imu else ())
    for o in out[::37]:
        np.testing.assert_allclose(o.pose, exact_pose(0.4, omega, o.stamp), atol=1e-9)


def test_arc_jacobians_match_finite_differences():
    pose, d, dth, eps = np.array([1.0, -2.0, 0.7]), 0.35, 0.42, 1e-6
    f_pose, f_input = arc_jacobians(pose, d, dth)
    num_pose = np.column_stack([(arc_step(pose + eps * e, d, dth) - arc_step(pose - eps * e, d, dth)) / (2 * eps)
                                for e in np.eye(3)])
    num_input = np.column_stack([(arc_step(pose, d + eps, dth) - arc_step(pose, d - eps, dth)) / (2 * eps),
                                 (arc_step(pose, d, dth + eps) - arc_step(pose, d, dth - eps)) / (2 * eps)])
    np.testing.assert_allclose(f_pose, num_pose, atol=1e-8)
    np.testing.assert_allclose(f_input, num_input, atol=1e-8)


def test_imu_at_its_own_rate_agrees_with_wheel_yaw_on_noise_free_data():
    # A drive with turns of several rates: wheels at 40 Hz, IMU at 100 Hz (and at 73 Hz, unaligned)
    run = simulate_run(l_shaped_floor(), 120, np.random.default_rng(0), "none", n_beams=8)
    for imu_hz in (100.0, 73.0):
        streams = synthesize_wheel_streams(run.stamps, run.odom_poses, DIAMETER_M, TICKS, TRACK_M,
                                           imu_rate_hz=imu_hz)
        wheels = np.column_stack([streams.wheel_stamps, streams.left_ticks, streams.right_ticks])
        imu = np.column_stack([streams.imu_stamps, streams.yaw_rates])
        with_imu = feed(odometry(), wheels, imu)
        wheel_only = feed(odometry(use_imu_yaw=False), wheels)
        assert len(with_imu) == len(wheel_only) == len(wheels)
        a = np.array([o.pose for o in with_imu])
        b = np.array([o.pose for o in wheel_only])
        assert np.abs(a[:, :2] - b[:, :2]).max() < 0.02
        assert np.median(np.abs(between(a, b)[:, 2])) < 1e-3


def test_replay_synthesis_reproduces_the_logged_odometry():
    run = simulate_run(l_shaped_floor(), 200, np.random.default_rng(3), "medium", n_beams=8)
    streams = synthesize_wheel_streams(run.stamps, run.odom_poses, DIAMETER_M, TICKS, TRACK_M)
    assert np.all(streams.left_ticks == np.round(streams.left_ticks))
    out = feed(odometry(use_imu_yaw=False), np.column_stack(
        [streams.wheel_stamps, streams.left_ticks, streams.right_ticks]))
    stamps = np.array([o.stamp for o in out])
    poses = np.array([o.pose for o in out])
    at_scans = np.column_stack([np.interp(run.stamps, stamps, poses[:, k]) for k in (0, 1)])
    logged = between(run.odom_poses[0], run.odom_poses)
    assert np.abs(at_scans - logged[:, :2]).max() < 0.01   # integer ticks: millimetres


# -- covariance ---------------------------------------------------------------

@pytest.mark.parametrize("use_imu", [False, True])
def test_covariance_is_psd_and_grows_with_distance(use_imu):
    wheels, imu = constant_motion(0.5, 0.2, 20.0)
    out = feed(odometry(use_imu_yaw=use_imu), wheels, imu if use_imu else ())
    assert np.all(out[0].covariance == 0)
    traces = [np.trace(o.covariance) for o in out]
    assert np.all(np.diff(traces) > 0)
    for o in out[1::20]:
        np.testing.assert_allclose(o.covariance, o.covariance.T)
        assert np.linalg.eigvalsh(o.covariance).min() > -1e-15


def test_lateral_variance_grows_with_heading_uncertainty():
    # Straight along x: the lateral (y) variance is fed by heading variance, so it grows faster than
    # linearly with distance, and more with a noisier gyro
    wheels, imu = constant_motion(0.5, 0.0, 40.0)
    quiet = feed(odometry(sigma_yaw_rate_rad_s=0.002), wheels, imu)
    noisy = feed(odometry(sigma_yaw_rate_rad_s=0.02), wheels, imu)
    half, end = len(quiet) // 2, len(quiet) - 1
    for out in (quiet, noisy):
        assert out[end].covariance[1, 1] > 4.0 * out[half].covariance[1, 1]   # ~cubic in distance
        assert out[end].covariance[2, 2] == pytest.approx(2.0 * out[half].covariance[2, 2], rel=0.01)
    assert noisy[end].covariance[1, 1] > 50.0 * quiet[end].covariance[1, 1]
    assert noisy[end].covariance[0, 0] == pytest.approx(quiet[end].covariance[0, 0], rel=1e-6)  # along track: wheels


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(0)
    wheels, imu = constant_motion(0.5, 0.3, 4.0)
    model = odometry(sigma_wheel_frac=0.02, sigma_wheel_floor_m=0.0005, sigma_yaw_rate_rad_s=0.01)
    predicted = feed(model, wheels, imu)[-1].covariance
    ends = []
    step_l, step_r = np.diff(wheels[:, 1]) * METRES_PER_TICK, np.diff(wheels[:, 2]) * METRES_PER_TICK
    dt = np.diff(wheels[:, 0])
    for _ in range(400):
        # Noisy inputs drawn from the documented model (a random walk in each wheel's distance),
        # integrated with the same exact steps
        dl = step_l + rng.normal(0, np.sqrt(0.02 ** 2 * np.abs(step_l) + 0.0005 ** 2))
        dr = step_r + rng.normal(0, np.sqrt(0.02 ** 2 * np.abs(step_r) + 0.0005 ** 2))
        dth = 0.3 * dt + rng.normal(0, 0.01 * np.sqrt(dt))
        pose = np.zeros(3)
        for a, b, th in zip(dl, dr, dth):
            pose = arc_step(pose, 0.5 * (a + b), th)
        ends.append(pose)
    sampled = np.cov(np.array(ends).T)
    np.testing.assert_allclose(np.sqrt(np.diag(sampled)), np.sqrt(np.diag(predicted)), rtol=0.15)


@pytest.mark.parametrize("use_imu", [False, True])
def test_a_drive_is_as_uncertain_whatever_the_encoders_message_rate(use_imu):
    # Two metres in four seconds, reported at 10, 40 or 200 Hz: the same covariance, and each
    # wheel's sigma after a metre is sigma_wheel_frac of it. (With a sigma proportional to each
    # message's own distance, 200 Hz would claim the wheels sqrt(20) times better than 10 Hz.)
    covariances = []
    for hz in (10.0, 40.0, 200.0):
        wheels, imu = constant_motion(0.5, 0.0, 4.0, wheel_hz=hz)
        model = odometry(sigma_wheel_frac=0.05, sigma_wheel_floor_m=0.0, use_imu_yaw=use_imu)
        covariances.append(feed(model, wheels, imu if use_imu else ())[-1].covariance)
    for cov in covariances[1:]:
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), np.sqrt(np.diag(covariances[0])), rtol=0.02)
    # along the track the mean of two wheels, each with variance 0.05^2 * 2 m * 1 m: sigma 0.05 m
    assert math.sqrt(covariances[0][0, 0]) == pytest.approx(0.05, rel=1e-6)


# -- synchronisation ------------------------------------------------------------

@pytest.mark.parametrize("order", ["wheels_first", "imu_first"])
def test_streams_in_separate_batches_give_the_stamp_ordered_result(order):
    wheels, imu = constant_motion(0.4, 0.5, 6.0)
    reference = feed(odometry(), wheels, imu)
    # Alternate quarter-second chunks of one stream then the other, each stream in order
    odo, out = odometry(), []
    for k in range(25):
        lo, hi = k * 0.25, (k + 1) * 0.25
        chunks = [("w", wheels[(wheels[:, 0] >= lo) & (wheels[:, 0] < hi)]),
                  ("i", imu[(imu[:, 0] >= lo) & (imu[:, 0] < hi)])]
        if order == "imu_first":
            chunks.reverse()
        for kind, rows in chunks:
            for m in rows:
                out += odo.add_wheels(*m) if kind == "w" else odo.add_imu(*m)
    out += odo.add_imu(10.0, 0.5)   # the IMU catches up past the last wheel message
    assert [o.stamp for o in out] == [o.stamp for o in reference]
    np.testing.assert_allclose(np.array([o.pose for o in out]), np.array([o.pose for o in reference]), atol=1e-12)
    # Until the first IMU message arrives the wheels alone give the heading (the first chunk, 9 steps,
    # when wheels lead); after that every step waits for the gyro
    assert odo.steps_wheels_only == (9 if order == "wheels_first" else 0)


def test_wheels_wait_for_the_imu_then_fall_back_when_it_stalls():
    odo = odometry(max_imu_lag_s=0.5)
    odo.add_imu(0.0, 0.0)
    assert len(odo.add_wheels(0.0, 0, 0)) == 1           # the origin, at once
    assert odo.add_wheels(0.1, 100, 100) == []           # waits: the IMU does not cover 0.1 yet
    assert odo.steps_pending == 1
    assert [o.stamp for o in odo.add_imu(0.15, 0.0)] == [0.1]
    # The IMU stops; once wheels run 0.5 s ahead of a waiting step, it is integrated from the wheels
    for k in range(2, 8):
        out = odo.add_wheels(0.1 * k, 100 * k, 100 * k)
    assert odo.steps_wheels_only > 0 and odo.steps_pending <= 5
    assert all(o.stamp <= 0.7 for o in out)


def test_no_imu_means_wheels_alone_at_once():
    odo = odometry()
    odo.add_wheels(0.0, 0, 0)
    out = odo.add_wheels(0.025, 10, 12)
    assert len(out) == 1 and odo.steps_wheels_only == 1


def test_out_of_order_messages_within_a_stream_are_refused():
    odo = odometry()
    odo.add_wheels(1.0, 0, 0)
    with pytest.raises(FrontendError, match="wheel stamp"):
        odo.add_wheels(1.0, 5, 5)
    odo.add_imu(2.0, 0.1)
    with pytest.raises(FrontendError, match="imu stamp"):
        odo.add_imu(1.5, 0.1)
    with pytest.raises(FrontendError, match="finite"):
        odo.add_imu(3.0, float("nan"))


def test_counter_rollover_is_unwrapped_when_the_modulus_is_given():
    odo = odometry(use_imu_yaw=False, tick_rollover=65536)
    odo.add_wheels(0.0, 65000, 65000)
    out = odo.add_wheels(0.1, 65000 + 1000 - 65536, 65000 + 1000 - 65536)
    assert out[-1].pose[0] == pytest.approx(1000 * METRES_PER_TICK)


def test_from_config_takes_the_session_geometry():
    cfg = WheelConfig(wheel_diameter_m=0.1, ticks_per_revolution=500, track_width_m=0.3, use_imu_yaw=False)
    odo = WheelImuOdometry.from_config(cfg)
    assert odo.metres_per_tick == pytest.approx(math.pi * 0.1 / 500)
    assert odo.track_width_m == 0.3 and not odo.use_imu_yaw
    with pytest.raises(FrontendError, match="track_width_m"):
        WheelImuOdometry(0.2, 1024, 0.0)
