"""``cairn bench slam``: replay benchmark logs through the pipeline and score the estimates.

A *case* is one (log, reference) pair with its labels (building, noise level, seed).
``make_noisy_case`` builds one with the shared bench tool (``noisy_odometry.py``);
tests build them from the simulator. Each case is replayed through a fresh
:class:`~graph.pipeline.SlamPipeline` in this process (or through a running server
with ``via_http``), the estimate is written as TUM, and a *scorer* turns
(reference, estimate) into figures named as ``score.py`` names them:
``referee_scorer`` runs the shared ``score.py`` as it is, ``evaluate_scorer`` computes
the same figures with :mod:`cairn.clients.evaluate`.

Wall time is measured around the replay alone (reading the log, loading the
compiled kernels, as a server does at start-up, and scoring are outside it); the split comes from the pipeline's own ``timings_s``, and "other"
is the rest (odometry buffering, submap assembly, snapshots, HTTP when replayed
through a server). Parallel runs (``jobs > 1``) share the CPU, so their times say
little.
"""
from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from cairn.clients.carmen import CarmenLog, read_carmen_log
from cairn.frontends.errors import CairnError

log = logging.getLogger(__name__)

BUILDINGS = ("intel", "aces")
LEVELS = ("medium", "high")
SEEDS = (1, 2, 3)

# (reference TUM, estimate TUM) -> figures keyed as score.py keys them (ate_rmse, rpe1_t, ...)
Scorer = Callable[[Path, Path], dict[str, float]]


class BenchError(CairnError):
    """A benchmark cannot be set up or a run did not produce a scorable estimate."""


@dataclass(frozen=True)
class BenchCase:
    """One run to make: a CARMEN log to replay and the TUM reference to score it against.

    ``replica`` > 0: the same log with its odometry perturbed at the level of the log's own
    rounding (:func:`perturbed`, seeded by the replica number), to show how far the estimate
    moves for an input that is, to its last digit, the same.
    """

    building: str
    level: str
    seed: int
    log_path: Path
    ref_path: Path
    replica: int = 0

    @property
    def name(self) -> str:
        return f"{self.building}-{self.level}-{self.seed}" + (f".p{self.replica}" if self.replica else "")

    def replicated(self, replica: int) -> BenchCase:
        return replace(self, replica=replica)


@dataclass(frozen=True)
class SlamRun:
    """What one replay produced: scans fed, wall time (s), estimate file, pipeline status."""

    scans: int
    wall_s: float
    est_path: Path
    status: dict = field(repr=False)
    budget: tuple = ()           # cairn.bench.error_budget rows, when asked for


@dataclass(frozen=True)
class RunResult:
    """A scored run: its case, replay figures, and the scorer's figures."""

    case: BenchCase
    scans: int
    wall_s: float
    scores: dict[str, float]
    loops: dict[str, int]
    split_s: dict[str, float]    # scan_matching, loop_search, optimisation, refinement, other
    lines: dict[str, int] = field(default_factory=dict)   # line landmarks and pose–line factors
    budget: tuple = ()           # cairn.bench.error_budget rows, when asked for

    @property
    def scans_per_s(self) -> float:
        return self.scans / self.wall_s if self.wall_s > 0 else math.inf

    def as_dict(self) -> dict[str, Any]:
        return {"building": self.case.building, "level": self.case.level, "seed": self.case.seed,
                **({"replica": self.case.replica} if self.case.replica else {}),
                "log": str(self.case.log_path), "reference": str(self.case.ref_path),
                "scans": self.scans, "wall_s": round(self.wall_s, 3),
                "scans_per_s": round(self.scans_per_s, 2), "scores": self.scores,
                "loop_closures": self.loops, "lines": self.lines, "time_split_s": self.split_s,
                **({"error_budget": [r.as_dict() for r in self.budget]} if self.budget else {})}


# -- making cases ----------------------------------------------------------------

def default_shared_dir() -> Path:
    """``../shared`` beside the checkout this module lives in."""
    return Path(__file__).resolve().parents[2].parent / "shared"


def check_shared_dir(shared: str | Path | None) -> Path:
    """The shared folder, checked to hold the bench tools; a clear error if it does not."""
    shared = Path(shared) if shared is not None else default_shared_dir()
    missing = [p for p in ("bench/noisy_odometry.py", "bench/score.py", "data/carmen") if not (shared / p).exists()]
    if missing:
        raise BenchError(f"{shared}: not the shared folder (missing {', '.join(missing)}); "
                         f"pass --shared PATH to the folder holding bench/ and data/carmen/")
    return shared


def make_noisy_case(shared: Path, building: str, level: str, seed: int, out_dir: Path) -> BenchCase:
    """The noisy log and reference of one (building, level, seed), made by noisy_odometry.py unless cached."""
    source = shared / "data" / "carmen" / f"{building}-corrected.log.gz"
    if not source.is_file():
        known = sorted(p.name.removesuffix("-corrected.log.gz") for p in source.parent.glob("*-corrected.log.gz"))
        raise BenchError(f"no log for building {building!r} in {source.parent} (have: {', '.join(known)})")
    case = BenchCase(building, level, seed, out_dir / f"{building}-{level}-{seed}.log",
                     out_dir / f"{building}-{level}-{seed}.tum")
    if case.log_path.is_file() and case.ref_path.is_file():
        return case
    out_dir.mkdir(parents=True, exist_ok=True)
    done = subprocess.run([sys.executable, str(shared / "bench" / "noisy_odometry.py"), str(source),
                           str(case.log_path), str(case.ref_path), "--level", level, "--seed", str(seed)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        case.log_path.unlink(missing_ok=True)  # no half-made pair left for the cache to trust
        case.ref_path.unlink(missing_ok=True)
        raise BenchError(f"noisy_odometry.py failed for {case.name} ({done.returncode}): {done.stderr.strip()}")
    return case


# -- scorers ---------------------------------------------------------------------

def referee_scorer(shared: Path) -> Scorer:
    """Figures from the shared ``score.py``, run as it is in a subprocess (``--json``)."""
    return partial(_score_with_referee, Path(shared) / "bench" / "score.py")


def _score_with_referee(score_py: Path, ref_path: Path, est_path: Path) -> dict[str, float]:
    done = subprocess.run([sys.executable, str(score_py), str(ref_path), str(est_path), "--json"],
                          capture_output=True, text=True)
    try:
        return json.loads(done.stdout)
    except json.JSONDecodeError:
        raise BenchError(f"score.py gave no JSON for {est_path} ({done.returncode}): "
                         f"{(done.stderr or done.stdout).strip()[-500:]}") from None


def evaluate_scorer(ref_path: Path, est_path: Path) -> dict[str, float]:
    """score.py's figures computed by :mod:`cairn.clients.evaluate` (no shared folder needed)."""
    from cairn.clients import evaluate as ev

    ref_stamps, ref_poses = ev.read_trajectory(ref_path)
    est_stamps, est_poses = ev.read_trajectory(est_path)
    aligned = ev.evaluate_trajectory(ref_stamps, ref_poses, est_stamps, est_poses)
    # score.py's final error: both trajectories started at the same first pose
    anchored = ev.evaluate_trajectory(ref_stamps, ref_poses, est_stamps, est_poses,
                                      alignment=ev.Alignment.FIRST_POSE, rpe_steps=())
    out = {"poses": len(ref_stamps), "coverage": aligned.association.coverage,
           "ate_rmse": aligned.ape.rmse, "ate_rot": aligned.aae.mean}
    for k, r in aligned.rpe.items():
        out[f"rpe{k}_t"], out[f"rpe{k}_r"] = r.translation_m.mean, r.rotation_deg.mean
    out["final_t"], out["final_r"] = anchored.ape.final, anchored.aae.final
    return out


# -- running ---------------------------------------------------------------------

def load_log(log_path: Path, max_scans: int | None = None) -> CarmenLog:
    """The log's FLASER records (first ``max_scans``), on a steady clock if its stamps repeat."""
    carmen = read_carmen_log(log_path)
    if not len(carmen):
        raise BenchError(f"{log_path}: no FLASER scans")
    if not carmen.stamps_increasing:
        # noisy_odometry.py applies the same rewrite to the logs it writes
        carmen = carmen.with_steady_clock()
    return carmen.head(max_scans) if max_scans is not None else carmen


PERTURBATION = 1e-6   # m and rad: the odometry's last printed digit in noisy_odometry.py's logs


def perturbed(carmen: CarmenLog, replica: int, sigma: float = PERTURBATION) -> CarmenLog:
    """The log with Gaussian noise of ``sigma`` (m, m, rad) on every odometry pose, seeded by ``replica``."""
    rng = np.random.default_rng(replica)
    return replace(carmen, scans=[replace(s, odom=s.odom + rng.normal(0.0, sigma, 3)) for s in carmen.scans])


def feed_log(pipeline, carmen: CarmenLog) -> None:
    """Feed a log to a pipeline (mapping or localisation): per record its odometry, then its scan."""
    for i, s in enumerate(carmen):
        pipeline.add_odometry(s.stamp, s.odom)
        pipeline.add_scan(carmen.laser_scan(i))


def feed_log_as_wheels(pipeline, carmen: CarmenLog, streams) -> None:
    """Feed a log as ``cairn replay --odometry-source wheels`` posts it: per scan the synthesised
    IMU and wheel messages (``streams``, :func:`cairn.clients.replay.wheel_streams`) up to one wheel
    period past it, in the order the server applies them, then the scan."""
    from cairn.clients.replay import WHEEL_RATE_HZ
    from cairn.graph.measurement_input import raw_odometry_in_order

    lo = -math.inf
    for i, s in enumerate(carmen):
        hi = math.inf if i == len(carmen) - 1 else s.stamp + 1.0 / WHEEL_RATE_HZ
        for kind, m in raw_odometry_in_order(streams.imu_messages(lo, hi), streams.wheel_messages(lo, hi)):
            if kind == "imu":
                pipeline.add_imu(m["stamp"], m["yaw_rate"])
            else:
                pipeline.add_wheel_ticks(m["stamp"], m["left_ticks"], m["right_ticks"])
        pipeline.add_scan(carmen.laser_scan(i))
        lo = hi


def replay_in_process(carmen: CarmenLog, est_path: Path, config: Mapping[str, Any] | None = None,
                      budget_reference: Path | None = None, odometry_source: str = "poses") -> SlamRun:
    """Feed the log to a fresh pipeline (odometry, then the scan, per record), settle it as the
    server does once the session is idle (map refinement, when configured); write the estimate.

    ``budget_reference``: a TUM reference to draw the run's error budget against
    (:mod:`cairn.bench.error_budget`; after the timed replay). ``odometry_source`` "wheels": the
    log's odometry as synthesised wheel ticks and IMU yaw rates instead, with the session
    config a wheels replay states (:func:`cairn.clients.replay.with_wheel_geometry`)."""
    # Imported here: gtsam loads only for this command
    from cairn.clients.replay import OdometrySource, wheel_streams, with_wheel_geometry
    from cairn.graph.config import SessionConfig
    from cairn.graph.exports import write_tum_trajectory
    from cairn.graph.pipeline import SlamPipeline

    from cairn.graph.warmup import warm_up

    wheels = OdometrySource(odometry_source) is OdometrySource.wheels
    config = with_wheel_geometry(config) if wheels else dict(config or {})
    session_config = SessionConfig.model_validate(config)
    streams = wheel_streams(carmen, config["wheels"]) if wheels else None
    warm_up()            # as a server does at start-up: outside the clock
    t0 = time.perf_counter()
    pipeline = SlamPipeline(session_config)
    if wheels:
        feed_log_as_wheels(pipeline, carmen, streams)
    else:
        feed_log(pipeline, carmen)
    pipeline.settle()
    snapshot = pipeline.snapshot()
    wall_s = time.perf_counter() - t0
    write_tum_trajectory(est_path, snapshot.stamps, snapshot.poses)
    budget = ()
    if budget_reference is not None:
        from cairn.bench.error_budget import error_budget
        from cairn.clients.evaluate import read_trajectory

        budget = tuple(error_budget(snapshot, *read_trajectory(budget_reference),
                                    cauchy_scale=session_config.loop_closure.cauchy_scale))
    return SlamRun(len(carmen), wall_s, est_path, pipeline.status(), budget)


def replay_over_http(carmen: CarmenLog, est_path: Path, url: str, session_name: str,
                     config: Mapping[str, Any] | None = None, odometry_source: str = "poses") -> SlamRun:
    """Replay the log into a new session of the server at ``url``; its trajectory to ``est_path``."""
    from cairn.clients.client import CairnClient
    from cairn.clients.replay import OdometrySource, replay_log

    with CairnClient(url) as client:
        result = replay_log(client, carmen, session_name, config=config, progress=False, tum_path=est_path,
                            odometry_source=OdometrySource(odometry_source))
    return SlamRun(result.scans_sent, result.wall_s, est_path, result.status.get("pipeline") or {})


@dataclass(frozen=True)
class _Job:
    case: BenchCase
    est_path: Path
    config: dict | None
    via_http: str | None
    max_scans: int | None
    budget: bool = False
    odometry_source: str = "poses"


def _replay(job: _Job) -> SlamRun:
    carmen = load_log(job.case.log_path, job.max_scans)
    if job.case.replica:
        carmen = perturbed(carmen, job.case.replica)
    if job.via_http:
        return replay_over_http(carmen, job.est_path, job.via_http, f"bench-{job.case.name}", job.config,
                                job.odometry_source)
    return replay_in_process(carmen, job.est_path, job.config, job.case.ref_path if job.budget else None,
                             job.odometry_source)


def time_split(status: Mapping[str, Any], wall_s: float) -> dict[str, float]:
    """Wall time (s) by stage from the pipeline's ``timings_s`` (refinement: at settle time, when
    configured); "other" is what they leave."""
    timings = status.get("timings_s") or {}
    split = {k: round(float(timings.get(k, 0.0)), 3)
             for k in ("scan_matching", "loop_search", "optimisation", "refinement")}
    split["other"] = round(max(wall_s - sum(split.values()), 0.0), 3)
    return split


def run_bench(cases: Sequence[BenchCase], out_dir: Path, scorer: Scorer, *,
              config: Mapping[str, Any] | None = None, via_http: str | None = None,
              max_scans: int | None = None, jobs: int = 1, budget: bool = False, odometry_source: str = "poses",
              on_result: Callable[[RunResult], None] = lambda r: None) -> list[RunResult]:
    """Replay every case (``jobs`` at a time, in worker processes), score each estimate.

    Estimates go to ``out_dir/{case}.est.tum``; ``on_result`` sees each scored run in case order.
    ``budget``: also each run's error budget (in-process replays only). ``odometry_source``
    "wheels": each log's odometry replayed as synthesised wheel ticks and IMU yaw rates.
    """
    if budget and via_http:
        raise BenchError("an error budget needs the pose graph: replay in-process (no via_http)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = [_Job(c, out_dir / f"{c.name}.est.tum", dict(config) if config else None, via_http, max_scans, budget,
                 odometry_source) for c in cases]
    results = []
    with _executor(jobs) as pool:
        for job, run in zip(todo, pool.map(_replay, todo)):
            status = run.status
            if status.get("scans_processed", run.scans) != run.scans:
                log.warning("%s: %s of %d scans processed", job.case.name, status.get("scans_processed"), run.scans)
            result = RunResult(job.case, run.scans, run.wall_s, scorer(job.case.ref_path, run.est_path),
                               _loop_counts(status), time_split(status, run.wall_s), _line_counts(status),
                               run.budget)
            on_result(result)
            results.append(result)
    return results


def _line_counts(status: Mapping[str, Any]) -> dict[str, int]:
    lines = status.get("lines") or {}
    return {k: int(lines.get(k, 0)) for k in ("landmarks", "factors")}


def _loop_counts(status: Mapping[str, Any]) -> dict[str, int]:
    loops = status.get("loop_closures") or {}
    return {k: int(loops.get(k, 0)) for k in ("candidates", "accepted", "rejected")}


class InlineExecutor:
    """``map`` in this process, for ``jobs == 1``: timings undisturbed, errors with full tracebacks."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @staticmethod
    def map(fn, items):
        return map(fn, items)


def _executor(jobs: int):
    if jobs < 1:
        raise BenchError(f"jobs must be at least 1, got {jobs}")
    return InlineExecutor() if jobs == 1 else ProcessPoolExecutor(max_workers=jobs)


# -- summary and report ------------------------------------------------------------

FIGURES = ("ate_rmse", "rpe1_t", "rpe1_r", "final_t")


def summarise(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """Per building and level: means over seeds, and each seed's ATE over the first seed's.

    The first seed is seed 1 when it ran, else the lowest seed that did.
    """
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        if not r.case.replica:
            groups.setdefault((r.case.building, r.case.level), []).append(r)
    summary = []
    for (building, level), runs in groups.items():
        runs = sorted(runs, key=lambda r: r.case.seed)
        base = next((r for r in runs if r.case.seed == 1), runs[0])
        base_ate = base.scores.get("ate_rmse")
        mean = {k: _mean([r.scores.get(k) for r in runs]) for k in FIGURES}
        mean["scans_per_s"] = _mean([r.scans_per_s for r in runs])
        summary.append({
            "building": building, "level": level, "seeds": [r.case.seed for r in runs], "mean": mean,
            "ate_ratio_base_seed": base.case.seed,
            "ate_ratio": {str(r.case.seed): (r.scores["ate_rmse"] / base_ate
                                             if base_ate and r.scores.get("ate_rmse") is not None else None)
                          for r in runs},
        })
    return summary


def sensitivity(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """Per run with replicas: the ATE as made and of each perturbed replica; then per building and
    level the mean, median and largest ATE over all of them (empty without replicas)."""
    runs: dict[tuple[str, str, int], list[RunResult]] = {}
    for r in results:
        runs.setdefault((r.case.building, r.case.level, r.case.seed), []).append(r)
    rows, groups = [], {}
    for (building, level, seed), rs in runs.items():
        if len(rs) < 2:
            continue
        ates = [r.scores.get("ate_rmse") for r in sorted(rs, key=lambda r: r.case.replica)]
        rows.append({"building": building, "level": level, "seed": seed, "ate_rmse": ates})
        groups.setdefault((building, level), []).extend(a for a in ates if a is not None)
    for (building, level), ates in groups.items():
        rows.append({"building": building, "level": level, "seed": None, "runs": len(ates),
                     "mean": float(np.mean(ates)), "median": float(np.median(ates)), "max": float(np.max(ates))})
    return rows


def format_sensitivity(rows: Sequence[Mapping[str, Any]]) -> str:
    lines = [f"sensitivity (ate_rmse of each log as made, then of its replicas, odometry perturbed by "
             f"{PERTURBATION:g} m / rad):"]
    for r in rows:
        if r["seed"] is not None:
            lines.append(f"{r['building']:<8} {r['level']:<7} {r['seed']:>4}  "
                         + " ".join(_fig(a, 4) for a in r["ate_rmse"]))
    for r in rows:
        if r["seed"] is None:
            lines.append(f"{r['building']:<8} {r['level']:<7} over {r['runs']} runs: mean {r['mean']:.4f}  "
                         f"median {r['median']:.4f}  max {r['max']:.4f}")
    return "\n".join(lines)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


_ROW = ("{building:<8} {level:<7} {seed:>4} {scans:>5} {wall:>7} {rate:>7} {ate:>8} {rpe_t:>7} {rpe_r:>7} "
        "{final:>7} {loops:>7} {lines:>9} {match:>7} {loop:>7} {opt:>7} {refine:>8} {other:>7}")


def table_header() -> str:
    head = _ROW.format(building="building", level="level", seed="seed", scans="scans", wall="wall s",
                       rate="scans/s", ate="ate_rmse", rpe_t="rpe1_t", rpe_r="rpe1_r", final="final_t",
                       loops="loops", lines="lines", match="match s", loop="loop s", opt="optim s",
                       refine="refine s",
                       other="other s")
    return head + "\n" + "-" * len(head)


def table_row(r: RunResult) -> str:
    s, t = r.scores, r.split_s
    seed = f"{r.case.seed}.p{r.case.replica}" if r.case.replica else r.case.seed
    return _ROW.format(building=r.case.building, level=r.case.level, seed=seed, scans=r.scans,
                       wall=f"{r.wall_s:.2f}", rate=f"{r.scans_per_s:.1f}", ate=_fig(s.get("ate_rmse"), 4),
                       rpe_t=_fig(s.get("rpe1_t"), 4), rpe_r=_fig(s.get("rpe1_r"), 3),
                       final=_fig(s.get("final_t"), 3), loops=f"{r.loops['accepted']}/{r.loops['rejected']}",
                       lines=f"{r.lines['landmarks']}/{r.lines['factors']}" if r.lines.get("landmarks") else "-",
                       match=f"{t['scan_matching']:.2f}", loop=f"{t['loop_search']:.2f}",
                       opt=f"{t['optimisation']:.2f}", refine=f"{t['refinement']:.2f}",
                       other=f"{t['other']:.2f}")


def format_summary(summary: Sequence[Mapping[str, Any]]) -> str:
    lines = ["summary (mean over seeds; ate ratio = each seed's ate_rmse / the first seed's):",
             f"{'building':<8} {'level':<7} {'seeds':<7} {'ate_rmse':>8} {'rpe1_t':>7} {'rpe1_r':>7} "
             f"{'final_t':>7} {'scans/s':>7}  ate ratio"]
    for g in summary:
        m = g["mean"]
        ratios = " ".join(f"s{seed}:{_fig(v, 2)}" for seed, v in g["ate_ratio"].items())
        lines.append(f"{g['building']:<8} {g['level']:<7} {','.join(map(str, g['seeds'])):<7} "
                     f"{_fig(m['ate_rmse'], 4):>8} {_fig(m['rpe1_t'], 4):>7} {_fig(m['rpe1_r'], 3):>7} "
                     f"{_fig(m['final_t'], 3):>7} {_fig(m['scans_per_s'], 1):>7}  {ratios}")
    return "\n".join(lines)


def _fig(v, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def report_dict(results: Sequence[RunResult], settings: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON object printed last: settings, every run, and the summary."""
    return {"settings": dict(settings), "runs": [r.as_dict() for r in results], "summary": summarise(results)}


def timing_note(jobs: int) -> str:
    if jobs == 1:
        return "times: one run at a time; split from the pipeline's timings_s, other = wall - the stages."
    return f"times: {jobs} runs in parallel shared the CPU; rerun with --jobs 1 for meaningful timings."


# -- the command -----------------------------------------------------------------

def bench_slam(shared: str | Path | None = None, buildings: Sequence[str] = BUILDINGS,
               levels: Sequence[str] = LEVELS, seeds: Sequence[int] = SEEDS,
               config: Mapping[str, Any] | None = None, via_http: str | None = None,
               out_dir: str | Path | None = None, jobs: int = 1, max_scans: int | None = None,
               consistency: bool = False, budget: bool = False, replicas: int = 0, floor: bool = False,
               odometry_source: str = "poses", emit: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Make the noisy logs, replay and score every (building, level, seed); the report's JSON object.

    ``emit`` receives the table as it grows (header, one row per run, then the summary).
    ``consistency``: also the map consistency of each estimate and of its reference
    (:mod:`cairn.clients.consistency`), a figure that needs no reference. ``budget``: also each
    run's error budget (:mod:`cairn.bench.error_budget`), printed after the summary. ``replicas``:
    also replay each log that many more times, its odometry perturbed (:func:`perturbed`); the
    summary stays on the logs as made, the sensitivity table shows the spread. ``floor``: also
    each building's scan floor (:mod:`cairn.bench.scan_floor`): how far its reference's own scans
    pull away from it, with ideal odometry. ``odometry_source`` "wheels": replay each log's
    odometry as the synthesised wheel ticks and IMU yaw rates of ``cairn replay --odometry-source
    wheels``.
    """
    shared = check_shared_dir(shared)
    out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="cairn-bench-slam-"))
    if replicas < 0:
        raise BenchError(f"replicas must be 0 or more, got {replicas}")
    cases = [make_noisy_case(shared, b, lv, s, out_dir) for b in buildings for lv in levels for s in seeds]
    cases = [c.replicated(i) for c in cases for i in range(replicas + 1)]
    emit(table_header())
    results = run_bench(cases, out_dir, referee_scorer(shared), config=config, via_http=via_http,
                        max_scans=max_scans, jobs=jobs, budget=budget, odometry_source=odometry_source,
                        on_result=lambda r: emit(table_row(r)))
    report = report_dict(results, {"shared": str(shared), "out": str(out_dir), "config": config,
                                   "via_http": via_http, "jobs": jobs, "max_scans": max_scans,
                                   "replicas": replicas, "odometry_source": odometry_source,
                                   "scorer": "shared/bench/score.py"})
    emit("")
    emit(format_summary(report["summary"]))
    if replicas:
        report["sensitivity"] = sensitivity(results)
        emit("")
        emit(format_sensitivity(report["sensitivity"]))
    if consistency:
        report["consistency"] = consistency_rows(results, out_dir, max_scans)
        emit("")
        emit(format_consistency_rows(report["consistency"]))
    if floor:
        report["floor"] = floor_rows(results, max_scans)
        emit("")
        emit(format_floor_rows(report["floor"]))
    if budget:
        from cairn.bench.error_budget import format_budget

        for r in results:
            emit("")
            emit(format_budget(r.case.name, r.budget))
    emit(timing_note(jobs))
    return report


def consistency_rows(results: Sequence[RunResult], out_dir: Path,
                     max_scans: int | None = None) -> list[dict[str, Any]]:
    """Per run, the map consistency of the estimate (in ``out_dir``) and of the reference, from the run's log."""
    from cairn.clients.consistency import trajectory_consistency
    from cairn.graph.exports import read_tum_trajectory

    rows, references = [], {}
    for r in (r for r in results if not r.case.replica):
        carmen = load_log(r.case.log_path, max_scans)
        est = trajectory_consistency(*read_tum_trajectory(out_dir / f"{r.case.name}.est.tum"), carmen)
        # Every level and seed of a building has the same scans and the same reference: score it once
        key = (r.case.building, r.case.ref_path.read_bytes())
        if key not in references:
            references[key] = trajectory_consistency(*read_tum_trajectory(r.case.ref_path), carmen)
        ref = references[key]
        rows.append({"building": r.case.building, "level": r.case.level, "seed": r.case.seed,
                     "estimate": est.as_dict(), "reference": ref.as_dict()})
    return rows


def floor_rows(results: Sequence[RunResult], max_scans: int | None = None) -> list[dict[str, Any]]:
    """Per building, the scan floor of its reference (every level and seed shares scans and reference)."""
    from cairn.bench.scan_floor import reference_floor
    from cairn.graph.exports import read_tum_trajectory

    rows, done = [], set()
    for r in results:
        if r.case.building in done:
            continue
        done.add(r.case.building)
        floor = reference_floor(*read_tum_trajectory(r.case.ref_path), load_log(r.case.log_path, max_scans))
        rows.append({"building": r.case.building, **floor.as_dict()})
    return rows


def format_floor_rows(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per building: scans, aligned pairs and the floor's ATE against the reference."""
    fractions = "/".join(sorted({f"{100 * r['odometry_fraction']:g}" for r in rows}))
    lines = ["scan floor (ATE of the reference re-solved with its own scans' pairwise alignments and ideal "
             f"odometry, sigma {fractions} % of each step; an estimate nearer the reference has followed "
             "odometry against its scans):", f"{'building':<8} {'scans':>6} {'pairs':>6} {'ate_rmse':>9}"]
    lines += [f"{r['building']:<8} {r['scans']:>6} {r['pairs']:>6} {r['ate_rmse_m']:>9.4f}" for r in rows]
    return "\n".join(lines)


def format_consistency_rows(rows: Sequence[Mapping[str, Any]]) -> str:
    """Median / mean / p90 distance to another pass's return, cm, estimate against reference."""
    def cm(c):
        return "/".join(_fig(None if c[k] is None else 100 * c[k], 2) for k in ("median_m", "mean_m", "p90_m"))

    lines = ["map consistency (median/mean/p90 cm to the nearest return of another pass; smaller is more "
             "consistent):", f"{'building':<8} {'level':<7} {'seed':>4} {'estimate':>18} {'reference':>18}"]
    lines += [f"{r['building']:<8} {r['level']:<7} {r['seed']:>4} {cm(r['estimate']):>18} {cm(r['reference']):>18}"
              for r in rows]
    return "\n".join(lines)

