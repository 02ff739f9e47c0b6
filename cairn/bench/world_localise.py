"""``cairn bench localise --worlds``: localise a second drive in the map of a first, against the truth.

For each exact-truth world (cairn.bench.worlds) and seed:

1. the world's revisiting drive is mapped (:func:`cairn.bench.world_matrix.replay_run`, the
   default mapping config, settled) and its occupancy grid stored as PGM + YAML and read back,
   the bytes a ``POST /v1/maps`` upload would keep. The map's frame is the first keyframe's,
   the drive's true start: the world's frame, up to the map's own error;
2. another day: the world's other drive (another path; the warehouse's runs the same aisles),
   other scans (another seed), the furniture moved where the world has any
   (``get_world(name, rearranged=True)``), odometry drifting at the same level;
3. *tracking*: a localisation session told the drive's true start pose replays it; its poses
   are compared with the truth in the map frame, without any alignment (what a robot
   navigating by the map gets), and by score.py's figures after alignment;
4. *global*: the same drive, no initial pose: the first scan is localised globally (seed 004).
   The time to first fix is the wall time from the first scan until the first pose within
   ``FIX_M`` / ``FIX_RAD`` of the truth that stays there for the next ``FIX_HOLD_SCANS`` scans.

    report = bench_world_localise(["office", "home"], seeds=[1, 2, 3])
"""
from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cairn.bench.world_matrix import executor
from cairn.bench.world_sim import WorldError, simulate_drive
from cairn.bench.worlds import BUILDERS, REARRANGEABLE, get_world

SEEDS = (1, 2, 3, 4, 5)
SECOND_DAY_SEED = 1000       # the second drive's seed: seed + this (other scans, other odometry noise)
FIX_M = 0.3                  # a global fix: within this of the truth ...
FIX_RAD = 0.1
FIX_HOLD_SCANS = 10          # ... and still within it for this many scans after


@dataclass(frozen=True)
class _Job:
    world: str
    level: str
    seed: int
    out_dir: Path
    localisation: dict | None = None


def drives_of(world_name: str) -> tuple[str, str]:
    """(the drive that makes the map, the drive localised in it): the first revisiting drive and the
    first other one."""
    drives = get_world(world_name).drives
    mapping = next(name for name, d in drives.items() if d.revisits)
    second = next(name for name in drives if name != mapping)
    return mapping, second


def _pose_errors(true_poses: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (n,) m and heading (n,) rad errors of poses (n, 3) against the truth, map frame."""
    d = np.hypot(*(poses[:, :2] - true_poses[:, :2]).T)
    dth = np.abs(np.remainder(poses[:, 2] - true_poses[:, 2] + math.pi, 2 * math.pi) - math.pi)
    return d, dth


def map_errors(true_poses: np.ndarray, poses: np.ndarray) -> dict[str, float]:
    """Error of poses (n, 3) against the truth (n, 3) in the map frame, no alignment."""
    d, dth = _pose_errors(true_poses, poses)
    return {"rmse_m": float(np.sqrt(np.mean(d ** 2))), "max_m": float(d.max()),
            "final_m": float(d[-1]), "heading_rmse_deg": float(np.degrees(np.sqrt(np.mean(dth ** 2))))}


def _localisation_pipeline(run, lmap, initial_pose, localisation: dict | None = None):
    from cairn.bench.world_matrix import session_config
    from cairn.graph.localisation import LocalisationPipeline

    loc = dict(localisation or {})
    if initial_pose is not None:
        loc["initial_pose"] = dict(zip(("x", "y", "theta"), map(float, initial_pose)))
    return LocalisationPipeline(session_config(run, {"localisation": loc}), lmap)


def _replay_timed(pipeline, run) -> np.ndarray:
    """Feed the drive as feed_log does; the wall time (s) at the end of each scan, from the first scan's start."""
    done = np.empty(len(run.stamps))
    t0 = time.perf_counter()
    for i, (stamp, odom) in enumerate(zip(run.stamps, run.odom_poses)):
        pipeline.add_odometry(float(stamp), odom)
        pipeline.add_scan(run.scans[i])
        done[i] = time.perf_counter() - t0
    return done


def first_fix(true_poses: np.ndarray, poses: np.ndarray) -> int | None:
    """Index of the first pose within FIX_M / FIX_RAD of the truth that stays so for FIX_HOLD_SCANS more
    (or to the end of the drive, if it ends sooner)."""
    d, dth = _pose_errors(true_poses, poses)
    ok = (d <= FIX_M) & (dth <= FIX_RAD)
    for k in np.flatnonzero(ok):
        if ok[k:k + FIX_HOLD_SCANS + 1].all():
            return int(k)
    return None


def run_world(job: _Job) -> dict[str, Any]:
    """Map, then track and globally localise the second drive; one row (JSON-able)."""
    from cairn.bench.localise import map_of
    from cairn.bench.slam import evaluate_scorer
    from cairn.bench.world_matrix import replay_run
    from cairn.graph.config import LocalisationConfig
    from cairn.graph.exports import write_tum_trajectory
    from cairn.graph.localisation_map import LocalisationMap
    from cairn.graph.render import read_map_yaml

    mapping_drive, second_drive = drives_of(job.world)
    name = f"{job.world}-{job.level}-{job.seed}"
    mapping_run = simulate_drive(get_world(job.world), mapping_drive, job.level, job.seed)
    _, snapshot, _, mapping_s = replay_run(mapping_run)
    pgm, yaml = map_of(snapshot)
    (job.out_dir / f"{name}-map.pgm").write_bytes(pgm)
    (job.out_dir / f"{name}-map.yaml").write_text(yaml.replace("image: map.pgm", f"image: {name}-map.pgm"))
    grid = read_map_yaml(io.StringIO(yaml), pgm)
    lmap = LocalisationMap(grid, occupied_threshold=LocalisationConfig().occupied_threshold)

    second = simulate_drive(get_world(job.world, rearranged=True), second_drive, job.level,
                            job.seed + SECOND_DAY_SEED)
    ref_path = job.out_dir / f"{name}-{second_drive}.truth.tum"
    write_tum_trajectory(ref_path, second.stamps, second.true_poses)
    row: dict[str, Any] = {"world": job.world, "level": job.level, "seed": job.seed,
                           "mapping_drive": mapping_drive, "drive": second_drive,
                           "furniture_moved": job.world in REARRANGEABLE, "scans": len(second.scans),
                           "mapping_s": round(mapping_s, 2)}
    for mode, initial in (("tracking", second.true_poses[0]), ("global", None)):
        pipeline = _localisation_pipeline(second, lmap, initial, job.localisation)
        done = _replay_timed(pipeline, second)
        snap = pipeline.snapshot()
        est_path = job.out_dir / f"{name}-{second_drive}.{mode}.tum"
        write_tum_trajectory(est_path, snap.stamps, snap.poses)
        rows = np.searchsorted(second.stamps, snap.stamps)
        truth = second.true_poses[rows]
        status = pipeline.status()["localisation"]
        out: dict[str, Any] = {"map_frame": map_errors(truth, snap.poses), "wall_s": round(float(done[-1]), 3),
                               "matches_used": status["matches_used"], "scans": len(snap.stamps)}
        if mode == "tracking":
            scores = evaluate_scorer(ref_path, est_path)
            out["ate_rmse"], out["rpe1_t"] = scores["ate_rmse"], scores["rpe1_t"]
        else:
            k = first_fix(truth, snap.poses)
            out["fix_scan"] = k
            out["fix_s"] = None if k is None else round(float(done[rows[k]]), 3)
            out["first_error_m"] = float(np.hypot(*(snap.poses[0, :2] - truth[0, :2])))
            out["after_fix"] = None if k is None else map_errors(truth[k:], snap.poses[k:])
            out["global_localisations"] = status["global_localisations"]
            out["relocalisations"] = status["relocalisations"]
        row[mode] = out
    return row


# -- the report ------------------------------------------------------------------------

def table_header() -> str:
    head = (f"{'world':<9} {'map drive -> drive':<30} {'seed':>4} {'scans':>5}  {'track m':>7} {'max m':>6} "
            f"{'head deg':>8} {'ate':>7}  {'fix scan':>8} {'fix s':>6} {'after m':>7}")
    return head + "\n" + "-" * len(head)


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def table_row(r: dict[str, Any]) -> str:
    t, g = r["tracking"], r["global"]
    drives = f"{r['mapping_drive']} -> {r['drive']}{' (moved)' if r['furniture_moved'] else ''}"
    after = (g["after_fix"] or {}).get("rmse_m")
    return (f"{r['world']:<9} {drives:<30} {r['seed']:>4} {r['scans']:>5}  {t['map_frame']['rmse_m']:7.3f} "
            f"{t['map_frame']['max_m']:6.3f} {t['map_frame']['heading_rmse_deg']:8.2f} {t['ate_rmse']:7.4f}  "
            f"{_f(g['fix_scan'], '8d'):>8} {_f(g['fix_s'], '6.2f'):>6} {_f(after, '7.3f'):>7}")


def summarise(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per world: mean tracking error in the map frame, worst, fixes found and the median time to fix."""
    out = []
    for world in dict.fromkeys(r["world"] for r in runs):
        rs = [r for r in runs if r["world"] == world]
        fixes = [r["global"]["fix_s"] for r in rs if r["global"]["fix_s"] is not None]
        out.append({"world": world, "seeds": [r["seed"] for r in rs],
                    "tracking_rmse_m": float(np.mean([r["tracking"]["map_frame"]["rmse_m"] for r in rs])),
                    "tracking_max_m": float(max(r["tracking"]["map_frame"]["max_m"] for r in rs)),
                    "tracking_ate_rmse": float(np.mean([r["tracking"]["ate_rmse"] for r in rs])),
                    "global_fixed": f"{len(fixes)}/{len(rs)}",
                    "fix_s_median": float(np.median(fixes)) if fixes else None,
                    "fix_scan_median": (float(np.median([r["global"]["fix_scan"] for r in rs
                                                         if r["global"]["fix_scan"] is not None]))
                                        if fixes else None)})
    return out


def format_summary(summary: Sequence[dict[str, Any]]) -> str:
    head = (f"{'world':<9} {'seeds':<10} {'track m':>7} {'max m':>6} {'ate':>7}  {'fixed':>5} "
            f"{'fix scan':>8} {'fix s':>6}")
    lines = [head, "-" * len(head)]
    for s in summary:
        lines.append(f"{s['world']:<9} {','.join(map(str, s['seeds'])):<10} {s['tracking_rmse_m']:7.3f} "
                     f"{s['tracking_max_m']:6.3f} {s['tracking_ate_rmse']:7.4f}  {s['global_fixed']:>5} "
                     f"{_f(s['fix_scan_median'], '8.0f'):>8} {_f(s['fix_s_median'], '6.2f'):>6}")
    return "\n".join(lines)


def bench_world_localise(worlds: Sequence[str] | None = None, level: str = "medium", seeds: Sequence[int] = SEEDS,
                         out_dir: str | Path = "/tmp/cairn-bench-localise-worlds", jobs: int = 1,
                         localisation: dict | None = None,
                         emit: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Every world × seed; the report's JSON object (rows, per-world summary, settings).

    ``localisation``: the localisation sessions' config section (default: the defaults).
    """
    names = list(worlds or BUILDERS)
    unknown = [w for w in names if w not in BUILDERS]
    if unknown:
        raise WorldError(f"unknown world {unknown[0]!r} (have: {', '.join(BUILDERS)})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = [_Job(w, level, s, out_dir, localisation) for w in names for s in seeds]
    emit(table_header())
    runs = []
    with executor(jobs) as pool:
        for row in pool.map(run_world, todo):
            runs.append(row)
            emit(table_row(row))
    summary = summarise(runs)
    emit("")
    emit(format_summary(summary))
    emit(f"maps, truths and estimates: {out_dir}")
    settings = {"worlds": names, "level": level, "seeds": list(seeds), "jobs": jobs, "out": str(out_dir),
                "localisation": localisation,
                "fix": {"m": FIX_M, "rad": FIX_RAD, "hold_scans": FIX_HOLD_SCANS}}
    return {"bench": "localise-worlds", "settings": settings, "runs": runs, "summary": summary}


__all__ = ["FIX_M", "FIX_RAD", "bench_world_localise", "drives_of", "first_fix", "map_errors", "run_world"]
