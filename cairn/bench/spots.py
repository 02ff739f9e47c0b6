"""``cairn bench spots``: seed 001 ch. 5 — EKF, UKF and Cairn's factor graph on the same camera spots.

The seed's simulation, with its units read as follows (its state is in cm and degrees):

    room          5 m × 5 m, walls x, y = ±2.5 m (map origin at the centre)
    motion (3.21) v = 5 cm/s, ω = 0.05 rad/s, τ = 1 s  → a circle of radius 1 m
    laser         φ = 30°, β = 45° (down), Z_L = 15 cm; f = 5 mm
    Q             diag(5e-2 cm², 5e-2 cm², 5e-2 cm², 1e-4 rad²)  on (x, y, z, θ), per step
    R             diag(1e-3 mm², 1e-3 mm², 1e-3 cm²) on (u, v) on the image plane and l
    true x_0      [20 cm, 30 cm, 40 cm, 45°];  initial estimate [30 cm, 45 cm, 40 cm, 48°]
    UKF           L = 4, α = 0.05, κ = 0, β = 2

Not in the seed, chosen here: a 10 µm pixel pitch and a 640 × 480 image (so σ = 3.16 px);
four lasers, the seed's at φ = 30° and three more turned by 90° (one spot fixes one range, not a
pose), each with a camera 10 cm to its left looking along its beam (the seed's ch. 5 layout);
P_0 = diag((20 cm)², (20 cm)², (20 cm)², (5°)²), covering the initial error.

Each run draws the true path with process noise and the spots with measurement noise; every
method gets the same spots and associates each with a wall by its own predicted pose
(frontends.spots.nearest_wall on the triangulated spot). Cairn's graph: iSAM2 over Pose2 with
BetweenFactorPose2 for (3.21) (the same Q: isotropic in x, y, so body and map frames agree) and
one direct spot factor per spot; its causal estimate is X(k) after the update at step k.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cairn.bench.spot_filters import ExtendedKalmanFilter, UnscentedKalmanFilter, motion, motion_jacobian
from cairn.frontends.errors import CairnError
from cairn.frontends.spots import (PinholeCamera, SpotError, SpotLaser, SpotMeasurement, SpotRig, beam_range, measure,
                             nearest_wall, triangulate, wall_lines)
from cairn.graph.spot_factors import spot_factor, spot_noise

HALF_ROOM_M = 2.5
ROOM_WALLS = np.array([[-2.5, -2.5, 2.5, -2.5], [2.5, -2.5, 2.5, 2.5], [2.5, 2.5, -2.5, 2.5], [-2.5, 2.5, -2.5, -2.5]])
V_MPS, OMEGA_RADPS, TAU_S = 0.05, 0.05, 1.0
PHI_DEG, BETA_DEG, Z_L_M, FOCAL_M = 30.0, 45.0, 0.15, 5e-3
PIXEL_PITCH_M, IMAGE_PX = 10e-6, (640, 480)
LASER_AZIMUTHS_DEG = (PHI_DEG, PHI_DEG + 90.0, PHI_DEG + 180.0, PHI_DEG + 270.0)
LASER_RADIUS_M, CAMERA_BASELINE_M = 0.10, 0.10
Q = np.diag([5e-2 * 1e-4, 5e-2 * 1e-4, 5e-2 * 1e-4, 1e-4])          # cm² -> m², rad²
SIGMA_PX = math.sqrt(1e-3) * 1e-3 / PIXEL_PITCH_M                      # √(1e-3 mm²) on the sensor, in px
SIGMA_RANGE_M = math.sqrt(1e-3) * 1e-2                                 # √(1e-3 cm²), m
TRUE_X0 = np.array([0.20, 0.30, 0.40, math.radians(45.0)])
INITIAL_X0 = np.array([0.30, 0.45, 0.40, math.radians(48.0)])
P0 = np.diag([0.2 ** 2, 0.2 ** 2, 0.2 ** 2, math.radians(5.0) ** 2])
UKF_ALPHA, UKF_BETA, UKF_KAPPA = 0.05, 2.0, 0.0
GATE_M = 0.5
STEPS = 150
METHODS = ("ekf", "ukf", "graph")


class SpotBenchError(CairnError):
    """The spots benchmark cannot do what was asked (e.g. a plot without matplotlib)."""


def seed_rig() -> SpotRig:
    """Four spot lasers (seed Table 1 mounting, azimuths 90° apart) and a camera beside each."""
    cameras, lasers = {}, {}
    for i, az in enumerate(LASER_AZIMUTHS_DEG):
        phi, beta = math.radians(az), math.radians(BETA_DEG)
        laser = SpotLaser((LASER_RADIUS_M * math.cos(phi), LASER_RADIUS_M * math.sin(phi)), Z_L_M, phi, beta,
                          f"cam{i}")
        left = CAMERA_BASELINE_M * np.array([-math.sin(phi), math.cos(phi), 0.0])
        cameras[f"cam{i}"] = PinholeCamera.from_focal_length(
            FOCAL_M, PIXEL_PITCH_M, *IMAGE_PX, position_m=tuple(laser.origin_base + left), yaw_rad=phi,
            pitch_rad=beta)
        lasers[f"laser{i}"] = laser
    return SpotRig(cameras, lasers)


def first_wall(pose, rig: SpotRig, laser_id: str, lines: np.ndarray) -> tuple[int, float]:
    """(index, range m) of the wall the beam meets first from a pose (x, y, θ)."""
    best = (-1, math.inf)
    for i, line in enumerate(lines):
        try:
            l = beam_range(pose, rig.laser(laser_id), line)
        except SpotError:
            continue
        best = min(best, (i, l), key=lambda b: b[1])
    return best


def simulate_run(rig: SpotRig, steps: int, rng: np.random.Generator) -> tuple[np.ndarray, list]:
    """True states (steps+1, 4) under (3.21) + W, and per step k ≥ 1 the noisy spots in the image."""
    lines = wall_lines(ROOM_WALLS)
    truth = [TRUE_X0.copy()]
    for _ in range(steps):
        truth.append(motion(truth[-1], V_MPS, OMEGA_RADPS, TAU_S) + rng.multivariate_normal(np.zeros(4), Q))
    spots = [[]]
    for state in truth[1:]:
        pose, seen = state[[0, 1, 3]], []
        for laser_id in rig.lasers:
            wall, _ = first_wall(pose, rig, laser_id, lines)
            z = measure(pose, rig, laser_id, lines[wall]) + rng.normal(0.0, [SIGMA_PX, SIGMA_PX, SIGMA_RANGE_M])
            spot = SpotMeasurement(laser_id, *z)
            if rig.camera_of(laser_id).contains(spot.u_px, spot.v_px):
                seen.append(spot)
        spots.append(seen)
    return np.array(truth), spots


def triangulated(rig: SpotRig, spots: list) -> list:
    """Per step, (spot, base-plane point (2,) m) of each spot: its triangulation from pixel and range."""
    return [[(spot, triangulate(rig, spot.laser_id, spot.u_px, spot.v_px, SIGMA_PX, spot.range_m,
                                SIGMA_RANGE_M).point_xy) for spot in seen] for seen in spots]


def associate(seen: list, pose, lines: np.ndarray) -> list[tuple]:
    """(spot, wall line) for each (spot, point) whose point, seen from ``pose``, is near one wall only."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    pairs = []
    for spot, point in seen:
        wall = nearest_wall(np.asarray(pose[:2]) + [[c, -s], [s, c]] @ point, ROOM_WALLS, GATE_M)
        if wall >= 0:
            pairs.append((spot, lines[wall]))
    return pairs


def _stacked(rig: SpotRig, pairs: list) -> tuple[np.ndarray, Callable, Callable, np.ndarray]:
    """z (3m,), h(x) (3m,), H(x) (3m, 4) and R (3m, 3m) for the filters' state [x y z θ]."""
    z = np.concatenate([spot.z for spot, _ in pairs])

    def h(x):
        return np.concatenate([measure(x[[0, 1, 3]], rig, spot.laser_id, wall) for spot, wall in pairs])

    def h_jac(x):
        rows = [measure(x[[0, 1, 3]], rig, spot.laser_id, wall, jacobian=True)[1] for spot, wall in pairs]
        return np.insert(np.vstack(rows), 2, 0.0, axis=1)   # z enters no spot: a zero column

    r = np.diag(np.tile([SIGMA_PX ** 2, SIGMA_PX ** 2, SIGMA_RANGE_M ** 2], len(pairs)))
    return z, h, h_jac, r


def run_filter(kind: str, rig: SpotRig, spots: list) -> np.ndarray:
    """Estimates (steps+1, 3) (x, y, θ) of the seed's EKF or UKF from the steps' (spot, point) lists."""
    lines = wall_lines(ROOM_WALLS)
    f = lambda x: motion(x, V_MPS, OMEGA_RADPS, TAU_S)
    if kind == "ekf":
        filt = ExtendedKalmanFilter(INITIAL_X0, P0, Q)
    else:
        filt = UnscentedKalmanFilter(INITIAL_X0, P0, Q, UKF_ALPHA, UKF_BETA, UKF_KAPPA)
    out = [filt.x[[0, 1, 3]].copy()]
    for seen in spots[1:]:
        if kind == "ekf":
            filt.predict(f, motion_jacobian(filt.x, V_MPS, OMEGA_RADPS, TAU_S))
        else:
            filt.predict(f)
        pairs = associate(seen, filt.x[[0, 1, 3]], lines)
        if pairs:
            z, h, h_jac, r = _stacked(rig, pairs)
            if kind == "ekf":
                filt.update(z, h, h_jac, r)
            else:
                filt.update(z, h, r)
        out.append(filt.x[[0, 1, 3]].copy())
    return np.array(out)


def run_graph(rig: SpotRig, spots: list) -> tuple[np.ndarray, np.ndarray]:
    """Cairn's iSAM2 estimates (steps+1, 3) from the steps' (spot, point) lists: causal (X(k) after
    step k) and smoothed (all, at the end)."""
    lines = wall_lines(ROOM_WALLS)
    odometry = gtsam.Pose2(TAU_S * V_MPS, 0.0, TAU_S * OMEGA_RADPS)
    motion_noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(Q)[[0, 1, 3]]))
    noise = spot_noise(SIGMA_PX, SIGMA_RANGE_M)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.001)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    x0 = gtsam.Pose2(*INITIAL_X0[[0, 1, 3]])
    graph.add(gtsam.PriorFactorPose2(X(0), x0, gtsam.noiseModel.Gaussian.Covariance(P0[np.ix_([0, 1, 3], [0, 1, 3])])))
    values.insert(X(0), x0)
    isam.update(graph, values)
    current, causal = x0, [INITIAL_X0[[0, 1, 3]]]
    for k, seen in enumerate(spots[1:], start=1):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        # Motion model (3.21) as a between factor; guess = last estimate moved by it
        graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), odometry, motion_noise))
        guess = current.compose(odometry)
        values.insert(X(k), guess)
        for spot, wall in associate(seen, (guess.x(), guess.y(), guess.theta()), lines):
            graph.add(spot_factor(X(k), rig, spot, wall, noise))
        isam.update(graph, values)
        isam.update()          # one more Gauss-Newton step on the relinearised part
        current = isam.calculateEstimatePose2(X(k))
        causal.append([current.x(), current.y(), current.theta()])
    est = isam.calculateEstimate()
    smoothed = np.array([[est.atPose2(X(k)).x(), est.atPose2(X(k)).y(), est.atPose2(X(k)).theta()]
                         for k in range(len(spots))])
    return np.array(causal), smoothed


def _errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(steps+1, 3) errors x m, y m, θ rad (wrapped)."""
    err = estimate - truth[:, [0, 1, 3]]
    err[:, 2] = np.remainder(err[:, 2] + math.pi, 2 * math.pi) - math.pi
    return err


def bench_spots(runs: int = 100, seed: int = 0, steps: int = STEPS,
                emit: Callable[[str], None] = lambda line: None) -> dict:
    """Monte-Carlo runs; returns the report with RMSE over runs per step, final and mean, per method."""
    rng, rig = np.random.default_rng(seed), seed_rig()
    names = METHODS + ("graph_smoothed",)
    sq = {m: np.zeros((steps + 1, 3)) for m in names}
    seconds = {m: 0.0 for m in METHODS}
    example = {}
    for run in range(runs):
        truth, spots = simulate_run(rig, steps, rng)
        spots = triangulated(rig, spots)
        estimates = {}
        for kind in ("ekf", "ukf"):
            t0 = time.perf_counter()
            estimates[kind] = run_filter(kind, rig, spots)
            seconds[kind] += time.perf_counter() - t0
        t0 = time.perf_counter()
        estimates["graph"], estimates["graph_smoothed"] = run_graph(rig, spots)
        seconds["graph"] += time.perf_counter() - t0
        for m in names:
            sq[m] += _errors(estimates[m], truth) ** 2
        if run == 0:
            example = {"truth": truth, **estimates}
    rmse = {m: np.sqrt(sq[m] / runs) for m in names}
    report = {"runs": runs, "seed": seed, "steps": steps, "rmse_over_time": rmse, "example": example,
              "ms_per_run": {m: 1e3 * s / runs for m, s in seconds.items()},
              "summary": {m: {"final": _axes(rmse[m][-1]), "mean": _axes(rmse[m][1:].mean(axis=0))} for m in names}}
    report["ordering_holds"] = all(
        report["summary"][a][when][axis] <= report["summary"][b][when][axis]
        for a, b in (("graph", "ukf"), ("ukf", "ekf")) for when in ("final", "mean") for axis in ("x_m", "y_m", "theta_deg"))
    for line in format_table(report).splitlines():
        emit(line)
    return report


def _axes(rmse_xyt: np.ndarray) -> dict:
    return {"x_m": float(rmse_xyt[0]), "y_m": float(rmse_xyt[1]), "theta_deg": math.degrees(float(rmse_xyt[2]))}


def format_table(report: dict) -> str:
    """Final and mean RMSE per method and axis, in cm and degrees (the seed's units)."""
    head = (f"{'method':<15} {'final x cm':>10} {'final y cm':>10} {'final θ °':>10}   "
            f"{'mean x cm':>10} {'mean y cm':>10} {'mean θ °':>10} {'ms/run':>8}")
    rows = [f"bench spots: {report['runs']} runs × {report['steps']} steps of {TAU_S:g} s (seed {report['seed']}); "
            f"{len(LASER_AZIMUTHS_DEG)} spots/step, σ = {SIGMA_PX:.2f} px, {SIGMA_RANGE_M * 1e3:.2f} mm; "
            f"x0 error (10 cm, 15 cm, 3°)", head, "-" * len(head)]
    for m, s in report["summary"].items():
        f, a = s["final"], s["mean"]
        ms = report["ms_per_run"].get(m)
        rows.append(f"{m:<15} {100 * f['x_m']:>10.3f} {100 * f['y_m']:>10.3f} {f['theta_deg']:>10.3f}   "
                    f"{100 * a['x_m']:>10.3f} {100 * a['y_m']:>10.3f} {a['theta_deg']:>10.3f} "
                    f"{'' if ms is None else f'{ms:8.1f}'}")
    rows.append(f"cairn.graph ≤ ukf ≤ ekf on every final and mean RMSE: {'yes' if report['ordering_holds'] else 'NO'}")
    return "\n".join(rows)


def headline(report: dict) -> dict:
    """The JSON line: RMSE per method (final and mean; x, y in m, θ in degrees) and the ordering."""
    return {"bench": "spots", "runs": report["runs"], "seed": report["seed"], "steps": report["steps"],
            "rmse": report["summary"], "ordering_holds": report["ordering_holds"],
            "ms_per_run": {m: round(v, 2) for m, v in report["ms_per_run"].items()}}


def plot_spots(path, report: dict):
    """Write a PNG like seed 001 Figs. 20-25: run 0's true and estimated path, RMSE of x, y, θ over time.

    matplotlib is the optional ``plot`` extra; it is imported only here.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise SpotBenchError("--plot needs matplotlib: pip install 'cairn[plot]'") from None
    fig = Figure(figsize=(13, 8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    plane = axes[0, 0]
    ex = report["example"]
    for x0, y0, x1, y1 in ROOM_WALLS:
        plane.plot([x0, x1], [y0, y1], color="black", lw=2.0)
    plane.plot(ex["truth"][:, 0], ex["truth"][:, 1], color="black", lw=1.0, ls="--", label="true")
    for m in METHODS:
        plane.plot(ex[m][:, 0], ex[m][:, 1], lw=1.0, label=m)
    plane.set(xlabel="x (m)", ylabel="y (m)", title="(a) run 0: true and estimated path")
    plane.set_aspect("equal", adjustable="datalim")
    plane.legend(loc="lower right")
    t = TAU_S * np.arange(report["steps"] + 1)
    for ax, (j, label, scale) in zip([axes[0, 1], axes[1, 0], axes[1, 1]],
                                     [(0, "x (cm)", 100.0), (1, "y (cm)", 100.0), (2, "θ (deg)", 180.0 / math.pi)]):
        for m in METHODS + ("graph_smoothed",):
            ax.semilogy(t, scale * report["rmse_over_time"][m][:, j], lw=1.0, label=m,
                        ls=":" if m == "graph_smoothed" else "-")
        ax.set(xlabel="time (s)", ylabel=f"RMSE {label}",
               title=f"RMSE of {label.split()[0]} over {report['runs']} runs")
        ax.legend(loc="upper right")
    fig.suptitle("cairn bench spots: seed 001 ch. 5 simulation, EKF / UKF / factor graph")
    fig.savefig(path, dpi=110)
    return path
