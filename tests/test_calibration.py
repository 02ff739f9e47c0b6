"""Online odometry calibration: learning scale, turn scale and drift from scan-matched increments."""
from __future__ import annotations

import numpy as np
import pytest

from cairn.frontends.calibration import CalibrationLimits, OdometryCalibrator
from cairn.frontends.pose2d import wrap_angle

# Systematic wheel error of the synthetic robot (UMBmark's classes), as cairn.bench.sim's "medium" drift:
# odometry reads distances 2 % long, turns 2 % short, and adds heading drift per metre driven.
SCALE_TRANS = 0.02
SCALE_ROT = -0.02
DRIFT_RAD_PER_M = 0.005

# A well-conditioned match (a room) and a corridor along 45 degrees: strong across, nothing along it.
ROOM_INFORMATION = np.diag([4.0e4, 2.5e4, 1.0e5])
_c45 = np.sqrt(0.5)
_CORRIDOR_AXES = np.array([[_c45, -_c45], [_c45, _c45]])          # columns: along, across
CORRIDOR_INFORMATION = np.zeros((3, 3))
CORRIDOR_INFORMATION[:2, :2] = _CORRIDOR_AXES @ np.diag([10.0, 4.0e4]) @ _CORRIDOR_AXES.T
CORRIDOR_INFORMATION[2, 2] = 1.0e5


def expected_calibration(scale_trans: float, scale_rot: float, drift_rad_per_m: float) -> tuple[float, float, float]:
    """(s, a, b) that undo the bias: d_true = s d_odom, dθ_true = a dθ_odom + b |d_odom|."""
    s = 1.0 / (1.0 + scale_trans)
    a = 1.0 / (1.0 + scale_rot)
    b = -drift_rad_per_m * s * a
    return s, a, b


def increment_pairs(rng: np.random.Generator, n: int, scale_trans: float = SCALE_TRANS,
                    scale_rot: float = SCALE_ROT, drift_rad_per_m: float = DRIFT_RAD_PER_M,
                    odom_noise_frac: float = 0.005, match_sigma_m: float = 0.002,
                    match_sigma_rad: float = 0.001):
    """(true, odometry, matched) keyframe increments (n, 3), base frame, m / rad.

    Motion mixes straight drives, turns in place and arcs; odometry carries the
    bias plus noise proportional to the motion, matching a small constant noise.
    """
    kind = rng.integers(0, 3, n)                                    # 0 straight, 1 turn in place, 2 arc
    dist = np.where(kind == 1, 0.0, rng.uniform(0.15, 0.4, n))
    turn = np.where(kind == 0, rng.normal(0.0, 0.01, n), rng.uniform(0.2, 0.6, n) * rng.choice([-1, 1], n))
    true = np.column_stack([dist * np.cos(turn / 2), dist * np.sin(turn / 2), turn])
    d_odom = dist * (1 + scale_trans) * (1 + odom_noise_frac * rng.standard_normal(n))
    th_odom = turn * (1 + scale_rot) + drift_rad_per_m * dist + odom_noise_frac * np.abs(turn) * rng.standard_normal(n)
    odom = np.column_stack([d_odom * np.cos(turn / 2), d_odom * np.sin(turn / 2), th_odom])
    matched = true + rng.normal(0.0, 1.0, (n, 3)) * [match_sigma_m, match_sigma_m, match_sigma_rad]
    return true, odom, matched


def learn(cal: OdometryCalibrator, odom: np.ndarray, matched: np.ndarray, information=ROOM_INFORMATION) -> int:
    """Feed every pair; how many were accepted."""
    return sum(cal.update(o, m, information) for o, m in zip(odom, matched))


def increment_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """RMS (distance error m, heading error rad) over increments (n, 3)."""
    d_err = np.hypot(estimate[:, 0], estimate[:, 1]) - np.hypot(truth[:, 0], truth[:, 1])
    th_err = wrap_angle(estimate[:, 2] - truth[:, 2])
    return float(np.sqrt(np.mean(d_err ** 2))), float(np.sqrt(np.mean(th_err ** 2)))


def test_a_known_bias_is_recovered_and_removed():
    rng = np.random.default_rng(0)
    _, odom, matched = increment_pairs(rng, 400)
    cal = OdometryCalibrator()
    assert learn(cal, odom, matched) == 400
    assert cal.active

    s, a, b = expected_calibration(SCALE_TRANS, SCALE_ROT, DRIFT_RAD_PER_M)
    a_est, b_est = cal.turn
    assert cal.scale == pytest.approx(s, abs=0.002), f"scale {cal.scale:.4f}, expected {s:.4f}"
    assert a_est == pytest.approx(a, abs=0.003), f"turn scale {a_est:.4f}, expected {a:.4f}"
    assert b_est == pytest.approx(b, abs=0.0015), f"drift {b_est:.5f} rad/m, expected {b:.5f}"
    summary = cal.summary()
    assert summary["active"] and summary["samples"] == 400
    assert summary["scale"] == pytest.approx(cal.scale, abs=1e-5)

    # Fresh increments of the same robot: the corrected ones are much closer to the truth
    true, odom, _ = increment_pairs(rng, 200)
    corrected = np.array([cal.correct(o) for o in odom])
    raw_d, raw_th = increment_errors(odom, true)
    cor_d, cor_th = increment_errors(corrected, true)
    assert cor_d < 0.5 * raw_d, f"distance RMS {cor_d:.4f} m corrected vs {raw_d:.4f} m raw"
    assert cor_th < 0.5 * raw_th, f"heading RMS {cor_th:.5f} rad corrected vs {raw_th:.5f} rad raw"


def test_corridor_like_matches_are_refused():
    rng = np.random.default_rng(0)
    _, odom, matched = increment_pairs(rng, 60)
    cal = OdometryCalibrator()
    learn(cal, odom[:30], matched[:30])
    before = (cal.samples, cal.scale, cal.turn, cal.summary())
    probe = np.array([0.3, 0.01, 0.2])
    corrected_before = cal.correct(probe)

    # A corridor match does not see the distance along the walls: it typically reports none at all
    stalled = matched[30:].copy()
    stalled[:, :2] *= 0.1
    for o, m in zip(odom[30:], stalled):
        assert cal.update(o, m, CORRIDOR_INFORMATION) is False
    assert (cal.samples, cal.scale, cal.turn, cal.summary()) == before
    np.testing.assert_array_equal(cal.correct(probe), corrected_before)


@pytest.mark.parametrize("ratio, accepted", [(0.05, False), (0.5, True)])
def test_the_conditioning_threshold_decides(ratio, accepted):
    limits = CalibrationLimits(min_conditioning=0.2)
    information = np.diag([1.0e4, ratio * 1.0e4, 1.0e5])
    cal = OdometryCalibrator(limits)
    assert cal.update([0.3, 0.0, 0.0], [0.3, 0.0, 0.0], information) is accepted
    assert cal.samples == int(accepted)


def test_inactive_until_min_samples():
    limits = CalibrationLimits(min_samples=20)
    rng = np.random.default_rng(0)
    _, odom, matched = increment_pairs(rng, limits.min_samples)
    cal = OdometryCalibrator(limits)
    probe = np.array([0.3, 0.01, 0.2])

    learn(cal, odom[:-1], matched[:-1])
    assert not cal.active and not cal.summary()["active"]
    out = cal.correct(probe)
    np.testing.assert_array_equal(out, probe)          # identity while inactive...
    out[0] = 99.0
    assert probe[0] == 0.3                              # ...and a copy, not the caller's array

    learn(cal, odom[-1:], matched[-1:])
    assert cal.active
    corrected = cal.correct(probe)
    assert np.hypot(*corrected[:2]) < np.hypot(*probe[:2])      # odometry reads long: shortened
    assert not np.allclose(corrected, probe)


def test_limits_clip_absurd_estimates():
    limits = CalibrationLimits()
    rng = np.random.default_rng(0)
    # A match that says the robot went twice as far, turned three times as much and drifted wildly
    true, odom, _ = increment_pairs(rng, 100, scale_trans=0.0, scale_rot=0.0, drift_rad_per_m=0.0)
    absurd = np.column_stack([2.0 * true[:, :2], 3.0 * true[:, 2] + 0.5 * np.hypot(true[:, 0], true[:, 1])])
    cal = OdometryCalibrator(limits)
    learn(cal, odom, absurd)
    lo, hi = limits.scale_range
    a, b = cal.turn
    assert cal.scale == pytest.approx(hi)
    assert a == pytest.approx(hi)
    assert b == pytest.approx(limits.max_drift_rad_per_m)

    straight = np.array([1.0, 0.0, 0.0])
    corrected = cal.correct(straight)
    assert corrected[0] == pytest.approx(hi)
    assert corrected[2] == pytest.approx(limits.max_drift_rad_per_m)

    # And the other way: wheels that report far too much
    cal = OdometryCalibrator(limits)
    learn(cal, odom, np.column_stack([0.5 * true[:, :2], 0.3 * true[:, 2] - 0.5 * np.hypot(true[:, 0], true[:, 1])]))
    a, b = cal.turn
    assert cal.scale == pytest.approx(lo) and a == pytest.approx(lo)
    assert b == pytest.approx(-limits.max_drift_rad_per_m)


def test_forgetting_tracks_a_bias_that_changes():
    rng = np.random.default_rng(0)
    # 2 % long odometry, then (a new tyre) 3 % short, with the turn bias flipping too
    _, odom1, matched1 = increment_pairs(rng, 600, scale_trans=0.02, scale_rot=-0.02)
    _, odom2, matched2 = increment_pairs(rng, 800, scale_trans=-0.03, scale_rot=0.03)
    s2, a2, _ = expected_calibration(-0.03, 0.03, DRIFT_RAD_PER_M)

    tracking = OdometryCalibrator(CalibrationLimits(forgetting=0.995))
    frozen = OdometryCalibrator(CalibrationLimits(forgetting=1.0))
    for cal in (tracking, frozen):
        learn(cal, odom1, matched1)
        learn(cal, odom2, matched2)

    a_est, _ = tracking.turn
    assert tracking.scale == pytest.approx(s2, abs=0.004), f"scale {tracking.scale:.4f}, now {s2:.4f}"
    assert a_est == pytest.approx(a2, abs=0.005), f"turn scale {a_est:.4f}, now {a2:.4f}"
    # Without forgetting the old bias still pulls the estimate halfway back
    assert abs(frozen.scale - s2) > 4 * abs(tracking.scale - s2)
    assert abs(frozen.turn[0] - a2) > 4 * abs(a_est - a2)


def test_large_odometry_noise_does_not_shrink_the_scale():
    """Keyframe odometry off by ~10 % per axis (high-noise wheels, long keyframes): the fitted scale
    stays unbiased. Regressing the match on the noisy odometry would come out 1-2 % short."""
    rng = np.random.default_rng(3)
    n = 3000
    true, _, matched = increment_pairs(rng, n)
    dist = np.hypot(true[:, 0], true[:, 1])
    odom = true.copy()
    odom[:, :2] *= 1.0 + SCALE_TRANS
    odom[:, :2] += rng.normal(0.0, 1.0, (n, 2)) * 0.10 * dist[:, None]     # independent x and y noise
    odom[:, 2] = true[:, 2] * (1.0 + SCALE_ROT) + DRIFT_RAD_PER_M * dist + 0.02 * rng.standard_normal(n)
    cal = OdometryCalibrator(CalibrationLimits(forgetting=1.0))
    learn(cal, odom, matched)
    s, a, b = expected_calibration(SCALE_TRANS, SCALE_ROT, DRIFT_RAD_PER_M)
    assert cal.scale == pytest.approx(s, abs=0.003), f"scale {cal.scale:.4f}, expected {s:.4f}"
    a_est, b_est = cal.turn
    assert a_est == pytest.approx(a, abs=0.01) and b_est == pytest.approx(b, abs=0.003)
