"""``cairn bench worlds``: the exact-truth worlds (cairn.bench.worlds), world × drive × level × seed.

Each case simulates a drive (cairn.bench.world_sim), replays it through a fresh
:class:`~graph.pipeline.SlamPipeline` in this process (odometry, then the scan, per record, as
``cairn bench slam`` replays a log: :func:`cairn.bench.slam.feed_log`), settles it as a server
does when the session goes idle, and scores it against the truth:

- ``ate_rmse``, ``rpe1_t`` / ``rpe1_r``, ``final_t``: score.py's figures
  (:func:`cairn.bench.slam.evaluate_scorer`, tested against score.py);
- the wall error of the map and its floor (:mod:`cairn.bench.world_metrics`);
- the NEES of every edge of the pose graph against the true relative poses, per edge kind
  (``fused`` / ``scan`` sequential matches, ``odometry``, ``loop``, ``refinement``, ``line``).

The odometry's own ATE is shown beside the estimate's, for scale. Map PNGs (the server's
``map.png``, and the same map with the plan drawn over it in red) go to the output folder.

    report = bench_worlds(["hall", "office/loops"], ["medium"], [1, 2, 3, 4, 5], out_dir=Path("/tmp/w"))
"""
from __future__ import annotations

import logging
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from cairn.bench.slam import InlineExecutor
from cairn.bench.world_metrics import (LineSightingLog, line_rows, pose_edge_rows, summarise_nees, wall_error)
from cairn.bench.world_sim import WorldError, WorldRun, simulate_drive
from cairn.bench.worlds import BUILDERS, get_world

log = logging.getLogger(__name__)

LEVELS = ("medium", "high")
SEEDS = (1, 2, 3, 4, 5)
# The targets: mean ATE at medium noise, m, one configuration for all; high within 2x medium
TARGET_ATE_M = {"office": 0.02, "home": 0.02, "hall": 0.05, "warehouse": 0.05, "corridor": 0.3, "campus": 0.10}
HIGH_OVER_MEDIUM = 2.0
NEES_KINDS = ("fused", "scan", "odometry", "loop", "refinement", "line")


@dataclass(frozen=True)
class WorldCase:
    """One run to make: a world's drive at a noise level with a seed."""

    world: str
    drive: str
    level: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.world}-{self.drive}-{self.level}-{self.seed}"


def world_cases(worlds: Sequence[str] | None = None, levels: Sequence[str] = LEVELS,
                seeds: Sequence[int] = SEEDS) -> list[WorldCase]:
    """Cases of ``worlds`` (each ``world`` for all its drives, or ``world/drive``; default all) × levels × seeds."""
    pairs = []
    for item in worlds or list(BUILDERS):
        name, _, drive = item.partition("/")
        world = get_world(name)
        if drive and drive not in world.drives:
            raise WorldError(f"world {name!r} has no drive {drive!r} (has: {', '.join(world.drives)})")
        pairs += [(name, d) for d in ([drive] if drive else world.drives)]
    return [WorldCase(w, d, lv, s) for w, d in pairs for lv in levels for s in seeds]


# -- replay --------------------------------------------------------------------------

class _RunLog:
    """A simulated drive as :func:`cairn.bench.slam.feed_log` reads a log: records with a stamp and
    odometry, and ``laser_scan(i)``."""

    @dataclass(frozen=True)
    class _Record:
        stamp: float
        odom: np.ndarray

    def __init__(self, run: WorldRun):
        self._run = run
        self._records = [self._Record(float(t), o) for t, o in zip(run.stamps, run.odom_poses)]

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self):
        return iter(self._records)

    def laser_scan(self, i: int):
        return self._run.scans[i]


def session_config(run: WorldRun, config: Mapping[str, Any] | None):
    """The session config of a run: ``config`` with the world's laser mounting unless it gives one."""
    from cairn.graph.config import SessionConfig

    config = dict(config or {})
    x, y, theta = run.world.base2laser
    config.setdefault("base2laser", {"x": x, "y": y, "theta": theta})
    return SessionConfig.model_validate(config)


def replay_run(run: WorldRun, config: Mapping[str, Any] | None = None):
    """Feed the drive to a fresh pipeline, settle it; (pipeline, snapshot, line sightings, wall s)."""
    # Imported here: gtsam loads only for this command
    from cairn.bench.slam import feed_log
    from cairn.graph.warmup import warm_up
    from cairn.graph.pipeline import SlamPipeline

    cfg = session_config(run, config)
    warm_up()            # as a server does at start-up: outside the clock
    t0 = time.perf_counter()
    pipeline = SlamPipeline(cfg)
    lines = LineSightingLog(pipeline._graph)          # the line factors' measurements, as they go in
    try:
        feed_log(pipeline, _RunLog(run))
        pipeline.settle()
        snapshot = pipeline.snapshot()
    finally:
        pipeline.close()
    return pipeline, snapshot, lines.sightings, time.perf_counter() - t0


# -- one case --------------------------------------------------------------------------

@dataclass(frozen=True)
class _Job:
    case: WorldCase
    out_dir: Path
    config: dict | None
    max_scans: int | None
    maps: bool


def run_case(job: _Job) -> dict[str, Any]:
    """Simulate, replay and score one case; its row (JSON-able) and its NEES rows (key ``_nees``)."""
    from cairn.bench.slam import evaluate_scorer, time_split
    from cairn.clients.evaluate import align_se2, aligned_ate_rmse, transform_poses
    from cairn.graph.exports import write_tum_trajectory

    c = job.case
    world = get_world(c.world)
    run = simulate_drive(world, c.drive, c.level, c.seed, job.max_scans)
    pipeline, snapshot, sightings, wall_s = replay_run(run, job.config)
    ref_path, est_path = job.out_dir / f"{c.name}.truth.tum", job.out_dir / f"{c.name}.est.tum"
    write_tum_trajectory(ref_path, run.stamps, run.true_poses)
    write_tum_trajectory(est_path, snapshot.stamps, snapshot.poses)
    scores = evaluate_scorer(ref_path, est_path)

    # Truth of each processed scan and keyframe, by stamp
    scan_rows = np.searchsorted(run.stamps, snapshot.stamps)
    true_scans = run.true_poses[scan_rows]
    true_keyframes = true_scans[snapshot.keyframe_index]
    ref2est = align_se2(true_scans, snapshot.poses)
    base2laser = run.base2laser
    wall = wall_error(world.geometry, transform_poses(ref2est, snapshot.keyframe_poses), snapshot.keyframe_points,
                      base2laser)
    floor = wall_error(world.geometry, true_keyframes, snapshot.keyframe_points, base2laser)

    cfg = pipeline.config
    nees_rows = pose_edge_rows(snapshot.edges, true_keyframes)
    nees_rows += line_rows(sightings, snapshot.keyframe_points, true_keyframes, base2laser, world.geometry,
                           world.laser.increment_rad, cfg.lines.min_length_m)
    status = snapshot.status
    loops = status.get("loop_closures") or {}
    if job.maps:
        write_maps(job.out_dir / c.name, snapshot, cfg.map, world.geometry, ref2est)
    return {"world": c.world, "drive": c.drive, "level": c.level, "seed": c.seed,
            "revisits": world.drives[c.drive].revisits, "scans": len(run.scans),
            "keyframes": int(len(snapshot.keyframe_index)), "wall_s": round(wall_s, 3),
            "scores": scores, "odometry_ate_m": aligned_ate_rmse(run.true_poses, run.odom_poses),
            "wall_error": wall.as_dict(), "wall_floor": floor.as_dict(),
            "loop_closures": {k: int(loops.get(k, 0)) for k in ("candidates", "accepted", "rejected", "retracted")},
            "recoveries": int((status.get("scan_matching") or {}).get("recovered", 0)),
            "nees": summarise_nees(nees_rows), "time_split_s": time_split(status, wall_s),
            "_nees": nees_rows}


def write_maps(stem: Path, snapshot, map_cfg, geometry, ref2est) -> None:
    """``stem.map.png`` as the server draws map.png, and ``stem.plan.png``: the same with the plan
    (carried into the estimate's frame) drawn over it in red."""
    from cairn.frontends.pose2d import invert, transform_points
    from cairn.graph.occupancy import occupancy_from_snapshot
    from cairn.graph.render import render_png

    grid = occupancy_from_snapshot(snapshot, map_cfg.resolution_m, map_cfg)
    stem.parent.joinpath(f"{stem.name}.map.png").write_bytes(render_png(grid))
    outlines = geometry.outlines()
    plan = transform_points(invert(ref2est), outlines.reshape(-1, 2)).reshape(-1, 2, 2)
    stem.parent.joinpath(f"{stem.name}.plan.png").write_bytes(render_png(grid, segments=plan, segments_width_px=1))


def executor(jobs: int):
    """Runs in this process (1) or in ``jobs`` processes."""
    if jobs < 1:
        raise WorldError(f"jobs must be at least 1, got {jobs}")
    return InlineExecutor() if jobs == 1 else ProcessPoolExecutor(max_workers=jobs)


# -- summaries -----------------------------------------------------------------------------

def _cells(runs: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str, str], list]:
    cells: dict[tuple[str, str, str], list] = {}
    for r in runs:
        cells.setdefault((r["world"], r["drive"], r["level"]), []).append(r)
    return cells


def summarise(runs: Sequence[Mapping[str, Any]], nees_rows: Mapping[str, list]) -> list[dict[str, Any]]:
    """Per world, drive and level: means over seeds (ATE also its largest), the NEES pooled over
    seeds, and the world's target (medium: ATE ≤ the world's target; high: within 2x medium)."""
    cells = _cells(runs)
    out = []
    for (world, drive, level), rs in cells.items():
        def mean(f):
            values = [f(r) for r in rs]
            values = [v for v in values if v is not None]
            return float(np.mean(values)) if values else None

        row = {"world": world, "drive": drive, "level": level, "seeds": [r["seed"] for r in rs],
               "ate_rmse": mean(lambda r: r["scores"].get("ate_rmse")),
               "ate_max": max(r["scores"].get("ate_rmse", float("nan")) for r in rs),
               "rpe1_t": mean(lambda r: r["scores"].get("rpe1_t")), "rpe1_r": mean(lambda r: r["scores"].get("rpe1_r")),
               "final_t": mean(lambda r: r["scores"].get("final_t")),
               "wall_median_m": mean(lambda r: r["wall_error"]["median_m"]),
               "wall_p90_m": mean(lambda r: r["wall_error"]["p90_m"]),
               "floor_median_m": mean(lambda r: r["wall_floor"]["median_m"]),
               "floor_p90_m": mean(lambda r: r["wall_floor"]["p90_m"]),
               "odometry_ate_m": mean(lambda r: r["odometry_ate_m"]),
               "nees": summarise_nees([n for r in rs for n in nees_rows[_run_key(r)]])}
        out.append(row)
    medium = {(r["world"], r["drive"]): r["ate_rmse"] for r in out if r["level"] == "medium"}
    for r in out:
        target = TARGET_ATE_M.get(r["world"])
        if r["level"] == "medium" and target is not None:
            r["target_m"], r["target_met"] = target, bool(r["ate_rmse"] is not None and r["ate_rmse"] <= target)
        elif r["level"] == "high" and medium.get((r["world"], r["drive"])) is not None:
            r["target_m"] = HIGH_OVER_MEDIUM * medium[(r["world"], r["drive"])]
            r["target_met"] = bool(r["ate_rmse"] is not None and r["ate_rmse"] <= r["target_m"])
    return out


def nees_over_worlds(runs: Sequence[Mapping[str, Any]], nees_rows: Mapping[str, list]) -> dict[str, dict]:
    """Per level (and "all"): the NEES of each edge kind pooled over every world, drive and seed."""
    out = {}
    for level in sorted({r["level"] for r in runs}) + ["all"]:
        rows = [n for r in runs if level in ("all", r["level"]) for n in nees_rows[_run_key(r)]]
        out[level] = summarise_nees(rows)
    return out


def _run_key(r: Mapping[str, Any]) -> str:
    return WorldCase(r["world"], r["drive"], r["level"], r["seed"]).name


# -- tables ----------------------------------------------------------------------------------

_ROW = ("{world:<9} {drive:<15} {level:<6} {seed:>4} {scans:>5} {ate:>8} {rpe_t:>7} {rpe_r:>6} {final:>7} "
        "{wall:>11} {floor:>11} {loops:>7} {odom:>6} {wall_s:>6}")


def table_header() -> str:
    head = _ROW.format(world="world", drive="drive", level="level", seed="seed", scans="scans", ate="ate_rmse",
                       rpe_t="rpe1_t", rpe_r="rpe1_r", final="final_t", wall="wall cm", floor="floor cm",
                       loops="loops", odom="odom m", wall_s="wall s")
    return head + "\n" + "-" * len(head)


def _cm(a, b) -> str:
    return "-" if a is None or b is None else f"{100 * a:.1f}/{100 * b:.1f}"


def _fig(v, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table_row(r: Mapping[str, Any]) -> str:
    s, loops = r["scores"], r["loop_closures"]
    return _ROW.format(world=r["world"], drive=r["drive"], level=r["level"], seed=r["seed"], scans=r["scans"],
                       ate=_fig(s.get("ate_rmse"), 4), rpe_t=_fig(s.get("rpe1_t"), 4), rpe_r=_fig(s.get("rpe1_r"), 3),
                       final=_fig(s.get("final_t"), 3),
                       wall=_cm(r["wall_error"]["median_m"], r["wall_error"]["p90_m"]),
                       floor=_cm(r["wall_floor"]["median_m"], r["wall_floor"]["p90_m"]),
                       loops=f"{loops['accepted']}/{loops['rejected']}", odom=f"{r['odometry_ate_m']:.2f}",
                       wall_s=f"{r['wall_s']:.1f}")


def format_summary(summary: Sequence[Mapping[str, Any]]) -> str:
    lines = ["summary (mean over seeds; ate max = the worst seed; wall and floor: median/p90 cm; target: the world's "
             "at medium, 2x medium at high):",
             f"{'world':<9} {'drive':<15} {'level':<6} {'seeds':<9} {'ate_rmse':>8} {'ate max':>8} {'rpe1_t':>7} "
             f"{'rpe1_r':>6} {'final_t':>7} {'wall cm':>11} {'floor cm':>11} {'odom m':>6}  target"]
    for g in summary:
        target = "-" if "target_m" not in g else f"<={g['target_m']:.3f} {'met' if g['target_met'] else 'MISSED'}"
        lines.append(f"{g['world']:<9} {g['drive']:<15} {g['level']:<6} {','.join(map(str, g['seeds'])):<9} "
                     f"{_fig(g['ate_rmse'], 4):>8} {_fig(g['ate_max'], 4):>8} {_fig(g['rpe1_t'], 4):>7} "
                     f"{_fig(g['rpe1_r'], 3):>6} {_fig(g['final_t'], 3):>7} "
                     f"{_cm(g['wall_median_m'], g['wall_p90_m']):>11} {_cm(g['floor_median_m'], g['floor_p90_m']):>11} "
                     f"{_fig(g['odometry_ate_m'], 2):>6}  {target}")
    return "\n".join(lines)


def _nees_cell(n: Mapping[str, Any] | None) -> str:
    return "-" if not n else f"{n['ratio']:.2f}({n['edges']})"


def format_nees(summary: Sequence[Mapping[str, Any]], over_worlds: Mapping[str, Mapping[str, Any]]) -> str:
    """NEES / dimension per edge kind (edges), pooled over seeds per cell, then over the worlds per level."""
    kinds = [k for k in NEES_KINDS if any(k in g["nees"] for g in summary)]
    head = f"{'world':<9} {'drive':<15} {'level':<6} " + " ".join(f"{k:>14}" for k in kinds)
    lines = ["NEES / dimension per edge kind against the truth (edges; 1 = honest covariance, the band "
             "0.5-2; pose edges dimension 3, or 2 for corridor loops, lines 2):", head]
    for g in summary:
        lines.append(f"{g['world']:<9} {g['drive']:<15} {g['level']:<6} "
                     + " ".join(f"{_nees_cell(g['nees'].get(k)):>14}" for k in kinds))
    for level, nees in over_worlds.items():
        lines.append(f"{'all':<9} {'all':<15} {level:<6} " + " ".join(f"{_nees_cell(nees.get(k)):>14}" for k in kinds))
    lines.append("over the worlds (all levels): median NEES / its chi-square median, share beyond the 99 % quantile: "
                 + "; ".join(f"{k} {v['median_ratio']:.2f}, {100 * v['outliers']:.1f} %"
                             for k, v in over_worlds.get("all", {}).items()))
    return "\n".join(lines)


# -- the command ---------------------------------------------------------------------------------

def bench_worlds(worlds: Sequence[str] | None = None, levels: Sequence[str] = LEVELS, seeds: Sequence[int] = SEEDS,
                 config: Mapping[str, Any] | None = None, out_dir: str | Path = "/tmp/cairn-bench-worlds",
                 jobs: int = 1, max_scans: int | None = None, maps: str = "first",
                 emit: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Run every world × drive × level × seed; the report's JSON object.

    ``emit`` receives the table as it grows (header, a row per run), then the summary and the NEES
    table. ``maps``: "first" writes the map PNGs of each cell's first seed, "all" of every run,
    "none" none. ``max_scans``: only the first scans of each drive (for quick looks and tests).
    """
    if maps not in ("first", "all", "none"):
        raise WorldError(f"maps must be first, all or none, got {maps!r}")
    cases = world_cases(worlds, levels, seeds)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    first_seed = seeds[0] if seeds else None
    todo = [_Job(c, out_dir, dict(config) if config else None, max_scans,
                 maps == "all" or (maps == "first" and c.seed == first_seed)) for c in cases]
    emit(table_header())
    runs, nees_rows = [], {}
    with executor(jobs) as pool:
        for row in pool.map(run_case, todo):
            nees_rows[_run_key(row)] = row.pop("_nees")
            runs.append(row)
            emit(table_row(row))
    summary = summarise(runs, nees_rows)
    over = nees_over_worlds(runs, nees_rows)
    emit("")
    emit(format_summary(summary))
    emit("")
    emit(format_nees(summary, over))
    emit(f"estimates, truths and map PNGs: {out_dir}")
    settings = {"worlds": list(worlds or BUILDERS), "levels": list(levels), "seeds": list(seeds), "config": config,
                "jobs": jobs, "max_scans": max_scans, "out": str(out_dir),
                "scorer": "cairn.clients.evaluate (score.py's figures)"}
    return {"settings": settings, "runs": runs, "summary": summary, "nees_over_worlds": over}


__all__ = ["LEVELS", "SEEDS", "TARGET_ATE_M", "WorldCase", "bench_worlds", "executor", "format_nees", "format_summary",
           "replay_run", "run_case", "summarise", "table_header", "table_row", "world_cases"]
