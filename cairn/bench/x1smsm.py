"""``cairn bench x1smsm``: seed 004 §6.1 — scan-to-map-scan matching, X1SMSM against Cairn's ICP.

Environments are built from real scans as seed 004 §6.1 builds them from the Freiburg
datasets, here from ``SHARED/data/carmen/{intel,aces}-corrected.log.gz``: a scan is
projected to the plane around its (corrected) pose; its beams with no return are
dropped; the 180° it does not cover is closed by a semicircular arc whose radius is the
smaller of the two extreme ranges; the resulting point-set, joined in beam order, is the
polygon W (the environment). ``environments`` scans are taken evenly through each log.

A case, for one (σR, σM) and repetition: a true sensor pose drawn uniformly inside W,
at least 0.5 m from its walls, any heading; the real scan cast from it into W with
Ns = 360 beams over 2π plus N(0, σR²) range noise; the map M = W with N(0, σM²) added
to every vertex coordinate; the initial estimate = truth + U(±0.2 m) in x and y and
U(±π/4) in θ (kept inside W, 0.25 m from its walls, as the authors' code does). Both
methods start from that estimate and see only the real scan and M:

* X1SMSM (frontends.x1smsm) with map-scans cast into M, its terminal condition told
  σ̂R = σR and σ̂V = σM (the seed's "estimates of the noise");
* ICP (frontends.icp.match, default IcpParams): the real scan's points against the
  points of the map-scan cast into M from the initial estimate.

A case counts as reduced when the pose error of eq. (1), ‖(Δx, Δy, Δθ)‖₂, is smaller
after matching than before. Times are per pose, including every map-scan cast.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from cairn.clients.carmen import CarmenScan, read_carmen_log
from cairn.frontends.errors import CairnError, DegenerateMatch
from cairn.frontends.icp import IcpParams, build_reference, match
from cairn.frontends.pose2d import compose, wrap_angle
from cairn.frontends.raycast import SegmentMap, polygon_segments
from cairn.frontends.x1smsm import X1smsmParams, map_scan_function, x1smsm_match

BUILDINGS = ("intel", "aces")
SIGMAS_R_M = (0.03, 0.05, 0.10, 0.20)
SIGMAS_M_M = (0.0, 0.05)
N_RAYS = 360
XY_BOUND_M = 0.2
THETA_BOUND_RAD = math.pi / 4
TRUE_POSE_CLEARANCE_M = 0.5
GUESS_CLEARANCE_M = 0.25
METHODS = ("x1smsm", "icp")


class X1smsmBenchError(CairnError):
    """The benchmark cannot be set up (no shared folder, no usable scan)."""


@dataclass(frozen=True)
class Environment:
    """A closed polygon W (m, 2) in the map frame, m, made from one scan of a log."""

    name: str
    vertices: np.ndarray

    @property
    def segments(self) -> np.ndarray:
        return polygon_segments(self.vertices)


def default_shared_dir() -> Path:
    """``../shared`` beside the checkout this module lives in."""
    return Path(__file__).resolve().parents[2].parent / "shared"


def check_shared_dir(shared: str | Path | None, buildings: Sequence[str] = BUILDINGS) -> Path:
    """The shared folder, checked to hold the CARMEN logs; a clear error if it does not."""
    shared = Path(shared) if shared is not None else default_shared_dir()
    missing = [f"data/carmen/{b}-corrected.log.gz" for b in buildings
               if not (shared / "data" / "carmen" / f"{b}-corrected.log.gz").is_file()]
    if missing:
        raise X1smsmBenchError(f"{shared}: not the shared folder (missing {', '.join(missing)}); "
                               f"pass --shared PATH to the folder holding data/carmen/")
    return shared


# -- environments ----------------------------------------------------------------

def environment_from_scan(scan: CarmenScan, max_range_m: float, name: str = "") -> Environment:
    """Seed 004 §6.1: the scan's end points around its pose, its unseen half closed by an arc."""
    r = scan.ranges
    angles = scan.angle_min + scan.angle_increment * np.arange(scan.beams)
    valid = np.isfinite(r) & (r > 0) & (r < max_range_m)
    if valid.sum() < 10:
        raise X1smsmBenchError(f"scan {name} has {int(valid.sum())} returns")
    r_seen, a_seen = r[valid], angles[valid]
    radius = min(r_seen[0], r_seen[-1])
    # The arc runs on from the last beam to the first, one beam increment apart
    a_arc = np.arange(a_seen[-1] + scan.angle_increment, a_seen[0] + 2 * math.pi - 1e-9, scan.angle_increment)
    ranges = np.concatenate([r_seen, np.full(a_arc.size, radius)])
    phi = np.concatenate([a_seen, a_arc]) + scan.reference[2]
    vertices = scan.reference[:2] + np.column_stack([ranges * np.cos(phi), ranges * np.sin(phi)])
    return Environment(name, vertices)


def make_environments(shared: Path, buildings: Sequence[str], per_building: int) -> list[Environment]:
    """``per_building`` environments from scans spread evenly through each log."""
    envs = []
    for b in buildings:
        carmen = read_carmen_log(shared / "data" / "carmen" / f"{b}-corrected.log.gz")
        picks = np.linspace(0, len(carmen) - 1, per_building + 2)[1:-1].round().astype(int)
        for i in picks:
            envs.append(environment_from_scan(carmen[int(i)], carmen.max_range_m, f"{b}:{int(i)}"))
    return envs


def inside_polygon(points, vertices) -> np.ndarray:
    """Mask (k,) of points (k, 2) inside the closed polygon vertices (m, 2) (crossing number)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    a, b = vertices, np.roll(vertices, -1, axis=0)
    px, py = pts[:, 0:1], pts[:, 1:2]
    straddle = (a[:, 1] > py) != (b[:, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (np.count_nonzero(straddle & (px < x_cross), axis=1) % 2) == 1


def distance_to_segments(points, segments) -> np.ndarray:
    """Distance (k,) m from points (k, 2) to the nearest of segments (s, 2, 2)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    a, e = segments[:, 0], segments[:, 1] - segments[:, 0]
    rel = pts[:, None, :] - a[None]
    u = np.clip((rel * e[None]).sum(-1) / np.maximum((e * e).sum(-1), 1e-18), 0.0, 1.0)
    d = rel - u[..., None] * e[None]
    return np.sqrt((d * d).sum(-1)).min(axis=1)


def sample_free_pose(env: Environment, rng: np.random.Generator, clearance_m: float,
                     around=None, tries: int = 2000) -> np.ndarray | None:
    """A pose inside W at least ``clearance_m`` from its walls: uniform in W, or the seed's perturbation of ``around``."""
    segs = env.segments
    lo, hi = env.vertices.min(axis=0), env.vertices.max(axis=0)
    for _ in range(tries // 50):
        if around is None:
            cand = np.column_stack([rng.uniform(lo, hi, (50, 2)), rng.uniform(-math.pi, math.pi, 50)])
        else:
            cand = around + rng.uniform([-XY_BOUND_M, -XY_BOUND_M, -THETA_BOUND_RAD],
                                        [XY_BOUND_M, XY_BOUND_M, THETA_BOUND_RAD], (50, 3))
        ok = inside_polygon(cand[:, :2], env.vertices)
        ok[ok] = distance_to_segments(cand[ok, :2], segs) >= clearance_m
        if ok.any():
            pose = cand[int(np.flatnonzero(ok)[0])]
            return np.array([pose[0], pose[1], float(wrap_angle(pose[2]))])
    return None


# -- one case ----------------------------------------------------------------------

def pose_error(pose, truth) -> tuple[float, float, float]:
    """(eq. (1) total, position m, |orientation| rad) error of ``pose`` against ``truth``."""
    dx, dy = pose[0] - truth[0], pose[1] - truth[1]
    dt = float(wrap_angle(pose[2] - truth[2]))
    return math.sqrt(dx * dx + dy * dy + dt * dt), math.hypot(dx, dy), abs(dt)


def run_icp(real: np.ndarray, angles: np.ndarray, map_fn, guess: np.ndarray, params: IcpParams) -> np.ndarray:
    """ICP of the real scan against the map-scan from the guess; returns the corrected sensor pose."""
    virtual = map_fn(guess[None], angles)[0]
    hit = virtual < map_fn.max_range_m
    reference = build_reference(np.column_stack([virtual[hit] * np.cos(angles[hit]), virtual[hit] * np.sin(angles[hit])]))
    source = np.column_stack([real * np.cos(angles), real * np.sin(angles)])
    try:
        real2guess = match(source, reference, np.zeros(3), params).pose   # real sensor in the guess's frame
    except DegenerateMatch:
        return guess.copy()
    return compose(guess, real2guess)


class _MapFn:
    """Map-scans cast into M, the sensor's max range kept alongside."""

    def __init__(self, segments: np.ndarray, max_range_m: float):
        self.max_range_m = max_range_m
        self._fn = map_scan_function(SegmentMap(segments), max_range_m)

    def __call__(self, poses, angles):
        return self._fn(poses, angles)


def bench_x1smsm(shared: str | Path | None = None, environments: int = 10, repetitions: int = 3, seed: int = 0,
                 buildings: Sequence[str] = BUILDINGS, sigmas_r_m: Sequence[float] = SIGMAS_R_M,
                 sigmas_m_m: Sequence[float] = SIGMAS_M_M, max_range_m: float = 50.0,
                 emit: Callable[[str], None] = lambda line: None) -> dict:
    """Run the protocol; returns the report (per σM, σR and method: reduced share, mean errors, mean ms)."""
    shared = check_shared_dir(shared, buildings)
    envs = make_environments(shared, buildings, environments)
    return bench_on_environments(envs, repetitions, seed, sigmas_r_m, sigmas_m_m, max_range_m, emit)


def bench_on_environments(envs: Sequence[Environment], repetitions: int, seed: int,
                          sigmas_r_m: Sequence[float] = SIGMAS_R_M, sigmas_m_m: Sequence[float] = SIGMAS_M_M,
                          max_range_m: float = 50.0, emit: Callable[[str], None] = lambda line: None) -> dict:
    """The protocol on given environments (tests pass simulator floor plans as polygons)."""
    rng = np.random.default_rng(seed)
    angles = -math.pi + (2 * math.pi / N_RAYS) * np.arange(N_RAYS)
    icp_params = IcpParams()
    rows, skipped = [], 0
    emit(TABLE_HEADER)
    for sigma_m in sigmas_m_m:
        for sigma_r in sigmas_r_m:
            stats = {m: {"reduced": 0, "pos": [], "rot": [], "time_s": 0.0} for m in METHODS}
            initial = {"pos": [], "rot": []}
            x1_params = X1smsmParams(max_range_m=max_range_m, sigma_real_m=sigma_r, sigma_map_m=sigma_m,
                                     xy_bound_m=XY_BOUND_M, theta_bound_rad=THETA_BOUND_RAD)
            cases = 0
            for env in envs:
                world = SegmentMap(env.segments)
                for _ in range(repetitions):
                    truth = sample_free_pose(env, rng, TRUE_POSE_CLEARANCE_M)
                    guess = None if truth is None else sample_free_pose(env, rng, GUESS_CLEARANCE_M, around=truth)
                    if guess is None:
                        skipped += 1
                        continue
                    real = world.cast(truth, angles, max_range_m).ranges
                    real = np.maximum(real + rng.normal(0.0, sigma_r, N_RAYS), 0.0)
                    noisy_map = env.vertices + rng.normal(0.0, sigma_m, env.vertices.shape)
                    map_fn = _MapFn(polygon_segments(noisy_map), max_range_m)
                    e0, p0, r0 = pose_error(guess, truth)
                    initial["pos"].append(p0)
                    initial["rot"].append(r0)
                    cases += 1
                    case_rng = np.random.default_rng(rng.integers(2**31))
                    for method in METHODS:
                        t0 = time.perf_counter()
                        if method == "x1smsm":
                            est = x1smsm_match(real, angles, map_fn, guess, x1_params, rng=case_rng).pose
                        else:
                            est = run_icp(real, angles, map_fn, guess, icp_params)
                        dt = time.perf_counter() - t0
                        e, p, r = pose_error(est, truth)
                        s = stats[method]
                        s["reduced"] += int(e < e0)
                        s["pos"].append(p)
                        s["rot"].append(r)
                        s["time_s"] += dt
            for method, s in stats.items():
                row = {"sigma_m_m": sigma_m, "sigma_r_m": sigma_r, "method": method, "cases": cases,
                       "reduced_rate": s["reduced"] / max(cases, 1),
                       "mean_position_error_m": float(np.mean(s["pos"])) if cases else None,
                       "mean_orientation_error_rad": float(np.mean(s["rot"])) if cases else None,
                       "mean_time_ms": 1e3 * s["time_s"] / max(cases, 1),
                       "initial_position_error_m": float(np.mean(initial["pos"])) if cases else None,
                       "initial_orientation_error_rad": float(np.mean(initial["rot"])) if cases else None}
                rows.append(row)
                emit(format_row(row))
    return {"bench": "x1smsm", "environments": [e.name for e in envs], "repetitions": repetitions, "seed": seed,
            "rays": N_RAYS, "initial_error": {"xy_m": XY_BOUND_M, "theta_rad": THETA_BOUND_RAD},
            "skipped_cases": skipped, "results": rows}


TABLE_HEADER = (f"{'σM m':>5} {'σR m':>5}  {'method':<7} {'cases':>5} {'reduced':>8} {'pos err m':>10} "
                f"{'rot err °':>10} {'ms/pose':>8}   (initial: pos m, rot °)")


def format_row(row: dict) -> str:
    return (f"{row['sigma_m_m']:>5.2f} {row['sigma_r_m']:>5.2f}  {row['method']:<7} {row['cases']:>5} "
            f"{100 * row['reduced_rate']:>7.1f}% {row['mean_position_error_m']:>10.4f} "
            f"{math.degrees(row['mean_orientation_error_rad']):>10.3f} {row['mean_time_ms']:>8.1f}   "
            f"({row['initial_position_error_m']:.3f}, {math.degrees(row['initial_orientation_error_rad']):.1f})")


def headline(report: dict) -> dict:
    """The last JSON line: per method, σR and σM the reduction rate, mean errors and time."""
    keys = ("method", "sigma_r_m", "sigma_m_m", "cases", "reduced_rate", "mean_position_error_m",
            "mean_orientation_error_rad", "mean_time_ms")
    return {"bench": "x1smsm", "environments": len(report["environments"]), "repetitions": report["repetitions"],
            "seed": report["seed"], "results": [{k: r[k] for k in keys} for r in report["results"]]}
