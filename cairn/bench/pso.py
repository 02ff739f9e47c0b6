"""``cairn bench pso``: seed 000 Fig. 6 — PSO against a local optimiser on 2, 4 and 7 segment alignments.

Cases come from the simulator: poses along the L-shaped floor's route, a 360° scan
(360 beams, σ = 1 cm range noise) from each, its segments extracted and associated
with the floor plan's walls at the true pose (the map lines). A trial draws one case
and one perturbation of the true pose, Δx, Δy ~ U(-0.4, 0.4) m and Δθ ~ U(-15°, 15°);
every method and segment count starts from that same guess. The k segments are the
k longest, the second chosen not parallel to the first so that every set pins the
pose. A run succeeds when the pose it returns is within ``SUCCESS_M`` and
``SUCCESS_RAD`` of the true pose.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from cairn.bench.sim import drive_route, l_shaped_floor, simulate_scan
from cairn.frontends.lines import LineSegment, extract_segments, normalise_line, transform_segment
from cairn.frontends.pose2d import wrap_angle
from cairn.frontends.pso import AlignmentProblem, LocalMethod, PsoParams, local_align, pso_align

SEGMENT_COUNTS = (2, 4, 7)
SUCCESS_M = 0.05
SUCCESS_RAD = math.radians(1.0)
PERTURB_XY_M = 0.4
PERTURB_THETA_RAD = math.radians(15.0)


@dataclass(frozen=True)
class AlignmentCase:
    """A scan's segments (sensor frame) associated with map lines, and the true sensor pose (map frame)."""

    true_pose: np.ndarray
    segments: tuple[LineSegment, ...]
    lines: np.ndarray   # (k, 2) map lines (ρ, α) of the segments, longest segment first

    def problem(self, k: int) -> AlignmentProblem:
        return AlignmentProblem(np.array([s.endpoints for s in self.segments[:k]]), self.lines[:k])


def wall_lines(walls: np.ndarray) -> np.ndarray:
    """(s, 2) normal-form lines (ρ, α) of wall segments (s, 4), map frame."""
    out = []
    for x0, y0, x1, y1 in walls:
        d = np.array([x1 - x0, y1 - y0])
        n = np.array([-d[1], d[0]]) / np.hypot(*d)
        out.append(normalise_line(float(n @ (x0, y0)), math.atan2(n[1], n[0])))
    return np.array(out)


def make_cases(n_poses: int = 120, min_segments: int = max(SEGMENT_COUNTS),
               rng: np.random.Generator | None = None) -> list[AlignmentCase]:
    """Alignment cases at poses along the L-shaped floor's route that see at least ``min_segments`` walls."""
    rng = np.random.default_rng(0) if rng is None else rng
    plan = l_shaped_floor()
    lines = wall_lines(plan.walls)
    cases = []
    for pose in drive_route(plan.route, plan.closed, n_poses, period_s=2.0):
        scan = simulate_scan(plan.walls, pose, 0.0, rng, n_beams=360, fov_rad=2 * math.pi,
                             range_sigma_m=0.01, max_range_m=30.0)
        segs = extract_segments(scan.points(), scan.ranges[scan.valid], scan.angle_increment)
        pairs = [(s, lines[i]) for s in segs if (i := _wall_of(transform_segment(s, pose), plan.walls, lines)) >= 0]
        pairs = _order(pairs)
        if len(pairs) >= min_segments:
            cases.append(AlignmentCase(pose, tuple(s for s, _ in pairs), np.array([ln for _, ln in pairs])))
    return cases


def _wall_of(seg_map: LineSegment, walls: np.ndarray, lines: np.ndarray) -> int:
    """Index of the wall the map-frame segment lies on (line within 5 cm and 2°, extents overlapping), or -1."""
    for i, ((rho, alpha), wall) in enumerate(zip(lines, walls)):
        d_alpha = float(wrap_angle(seg_map.alpha - alpha))
        d_rho = seg_map.rho - rho
        if abs(d_alpha) > math.pi / 2:
            d_alpha, d_rho = float(wrap_angle(d_alpha + math.pi)), seg_map.rho + rho
        if abs(d_alpha) > math.radians(2.0) or abs(d_rho) > 0.05:
            continue
        t = seg_map.direction
        s_wall, s_seg = np.sort(wall.reshape(2, 2) @ t), np.sort(seg_map.endpoints @ t)
        if min(s_wall[1], s_seg[1]) - max(s_wall[0], s_seg[0]) > 0.0:
            return i
    return -1


def _order(pairs: list) -> list:
    """Longest first, with the longest segment not parallel to the first in second place."""
    pairs = sorted(pairs, key=lambda p: -p[0].length_m)
    if len(pairs) < 2:
        return pairs
    first = pairs[0][0]
    for j in range(1, len(pairs)):
        if abs(math.sin(pairs[j][0].alpha - first.alpha)) > math.sin(math.radians(30.0)):
            return [pairs[0], pairs[j]] + pairs[1:j] + pairs[j + 1:]
    return pairs


def pose_error(pose: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation m, |rotation| rad) between two poses."""
    return float(np.hypot(*(pose[:2] - truth[:2]))), abs(float(wrap_angle(pose[2] - truth[2])))


def bench_pso(trials: int = 50, seed: int = 0, segment_counts: Sequence[int] = SEGMENT_COUNTS,
              pso_params: PsoParams = PsoParams(), local_method: LocalMethod = LocalMethod.nelder_mead,
              emit: Callable[[str], None] = lambda line: None) -> dict:
    """Run the trials; returns the report (per segment count and method: success rate, mean time, ...)."""
    rng = np.random.default_rng(seed)
    cases = make_cases(min_segments=max(segment_counts), rng=np.random.default_rng(seed))
    if not cases:
        raise ValueError(f"no pose along the route sees {max(segment_counts)} walls")
    methods = ("pso", local_method.value)
    stats = {k: {m: {"success": 0, "time_s": 0.0, "error_m": [], "fitness": []} for m in methods}
             for k in segment_counts}
    for _ in range(trials):
        case = cases[int(rng.integers(len(cases)))]
        delta = np.array([*rng.uniform(-PERTURB_XY_M, PERTURB_XY_M, 2),
                          rng.uniform(-PERTURB_THETA_RAD, PERTURB_THETA_RAD)])
        guess = case.true_pose + delta
        swarm_seed = int(rng.integers(2**31))
        for k in segment_counts:
            problem = case.problem(k)
            results = {"pso": pso_align(problem, guess, np.random.default_rng(swarm_seed), pso_params),
                       local_method.value: local_align(problem, guess, local_method)}
            for name, res in results.items():
                err_m, err_rad = pose_error(res.pose, case.true_pose)
                s = stats[k][name]
                s["success"] += int(err_m < SUCCESS_M and err_rad < SUCCESS_RAD)
                s["time_s"] += res.time_s
                s["error_m"].append(err_m)
                s["fitness"].append(res.fitness)
    report = {"trials": trials, "seed": seed, "cases": len(cases),
              "perturbation": {"xy_m": ["uniform", -PERTURB_XY_M, PERTURB_XY_M],
                               "theta_deg": ["uniform", -round(math.degrees(PERTURB_THETA_RAD), 6),
                                             round(math.degrees(PERTURB_THETA_RAD), 6)]},
              "success": {"translation_m": SUCCESS_M, "rotation_deg": math.degrees(SUCCESS_RAD)},
              "pso": {"particles": pso_params.n_particles, "max_iterations": pso_params.max_iterations,
                      "search_halfwidth": [pso_params.search_halfwidth[0], pso_params.search_halfwidth[1],
                                           math.degrees(pso_params.search_halfwidth[2])]},
              "local_method": local_method.value, "results": {}}
    for k in segment_counts:
        report["results"][str(k)] = {
            name: {"success_rate": s["success"] / trials, "mean_time_ms": 1e3 * s["time_s"] / trials,
                   "median_error_m": float(np.median(s["error_m"])),
                   "mean_fitness_m": float(np.mean(s["fitness"]))}
            for name, s in stats[k].items()}
    for line in format_table(report).splitlines():
        emit(line)
    return report


def format_table(report: dict) -> str:
    """The report as a table: one row per segment count and method."""
    head = f"{'segments':>8}  {'method':<12} {'success':>8} {'mean ms':>9} {'median err m':>13} {'mean fitness m':>15}"
    rows = [f"bench pso: {report['trials']} trials over {report['cases']} poses (seed {report['seed']}); "
            f"guess = truth + U(±{PERTURB_XY_M} m, ±{PERTURB_XY_M} m, ±{math.degrees(PERTURB_THETA_RAD):.0f}°); "
            f"success = error < {SUCCESS_M * 100:.0f} cm and < {math.degrees(SUCCESS_RAD):.0f}°; "
            f"PSO {report['pso']['particles']} particles", head, "-" * len(head)]
    for k, by_method in report["results"].items():
        for name, r in by_method.items():
            rows.append(f"{k:>8}  {name:<12} {100 * r['success_rate']:>7.0f}% {r['mean_time_ms']:>9.2f} "
                        f"{r['median_error_m']:>13.4f} {r['mean_fitness_m']:>15.4f}")
    return "\n".join(rows)


def headline(report: dict) -> dict:
    """The figures the JSON line leads with: success rate and mean time per segment count and method."""
    return {"bench": "pso", "trials": report["trials"], "seed": report["seed"],
            "success_rate": {k: {m: r["success_rate"] for m, r in v.items()} for k, v in report["results"].items()},
            "mean_time_ms": {k: {m: round(r["mean_time_ms"], 3) for m, r in v.items()}
                             for k, v in report["results"].items()},
            "report": report}
