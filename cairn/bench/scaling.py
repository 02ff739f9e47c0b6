"""``cairn bench scaling``: does a session's cost stay flat over an hour, and what does a fast lidar cost?

Two simulated drives through the same office floor (:func:`office_loops_floor`: 36 x 24 m, four
blocks of rooms round a ring corridor and two cross corridors, so the route has several loops),
odometry drifting at the referee's medium level, fed to one pipeline in this process as a robot
would stream them:

- ``hour``: one hour at 10 Hz, 720 beams over 360° (36,000 scans, about ten laps). The map stops
  growing after the first lap; the per-scan CPU time and the process's memory of the first ten
  minutes after that are compared with the last ten minutes.
- ``lidar``: six minutes of a 270° lidar at 40 Hz, 1,081 beams (14,400 scans): the pipeline's CPU
  time per second of data, after its first minute, as a share of one core.

The pipeline publishes a snapshot every five seconds of data, as a server does after its batches.
Scans are ray-cast as the drive goes, so the drive's scans are never all in memory.
"""
from __future__ import annotations

import gc
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from cairn.bench.sim import FloorPlan, _wall_with_doors, drift_odometry, drive_route, simulate_scan

PUBLISH_EVERY_S = 5.0
WINDOW_S = 600.0


def office_loops_floor() -> FloorPlan:
    """A 36 x 24 m office floor: four 13 x 7 m blocks of rooms, a 3 m ring corridor round them and
    two 4 m cross corridors between them; doorways into the rooms every few metres.

    The route (174 m a lap) drives the ring and both cross corridors, every corridor at least once
    and some twice, so a lap closes several loops.
    """
    walls = [[0, 0, 36, 0], [36, 0, 36, 24], [36, 24, 0, 24], [0, 24, 0, 0]]
    for x0, y0 in ((3, 3), (20, 3), (3, 14), (20, 14)):
        x1, y1 = x0 + 13, y0 + 7
        walls += _wall_with_doors((x0, y0), (x1, y0), [2.5, 7.0, 11.0], 1.0)      # south
        walls += _wall_with_doors((x1, y0), (x1, y1), [3.5], 1.0)                 # east
        walls += _wall_with_doors((x1, y1), (x0, y1), [2.0, 6.5, 10.5], 1.0)      # north
        walls += _wall_with_doors((x0, y1), (x0, y0), [3.5], 1.0)                 # west
        walls += [[x0 + 4.5, y0, x0 + 4.5, y1], [x0 + 9.0, y0, x0 + 9.0, y1]]    # three rooms
        walls += [[x0 + 1.0, y0 + 2.0, x0 + 2.5, y0 + 2.0], [x0 + 10.5, y1 - 2.0, x0 + 12.0, y1 - 2.0]]  # desks
    route = np.array([[1.5, 1.5], [34.5, 1.5], [34.5, 12.0], [1.5, 12.0], [1.5, 22.5], [34.5, 22.5],
                      [34.5, 12.0], [18.0, 12.0], [18.0, 1.5], [1.5, 1.5]])
    return FloorPlan("office_loops_floor", np.array(walls, float), route, closed=True)


@dataclass(frozen=True)
class Drive:
    name: str
    duration_s: float
    rate_hz: float
    n_beams: int
    fov_rad: float
    max_range_m: float = 30.0


DRIVES = {
    "hour": Drive("hour", 3600.0, 10.0, 720, 2.0 * math.pi),
    "lidar": Drive("lidar", 360.0, 40.0, 1081, math.radians(270.0)),
}


@dataclass
class Window:
    """What the pipeline cost over a stretch of the drive."""

    start_s: float
    end_s: float
    scans: int = 0
    cpu_s: float = 0.0
    rss_mb: float = 0.0
    keyframes: int = 0
    factors: int = 0

    @property
    def ms_per_scan(self) -> float:
        return 1e3 * self.cpu_s / max(self.scans, 1)

    def as_dict(self) -> dict[str, Any]:
        return {"start_min": round(self.start_s / 60, 2), "end_min": round(self.end_s / 60, 2), "scans": self.scans,
                "ms_per_scan": round(self.ms_per_scan, 3), "core_share": round(self.cpu_s / (self.end_s - self.start_s), 4),
                "rss_mb": round(self.rss_mb, 1), "keyframes": self.keyframes, "factors": self.factors}


def _rss_mb() -> float:
    """This process's resident memory, MiB (Linux /proc; 0 elsewhere)."""
    try:
        with open(f"/proc/{os.getpid()}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def lap_s(plan: FloorPlan, speed_mps: float = 0.5, turn_rate_rad_s: float = 1.0) -> float:
    """Seconds one lap of the plan's route takes."""
    legs = np.diff(plan.route, axis=0)
    heading = np.arctan2(legs[:, 1], legs[:, 0])
    turns = np.abs((np.roll(heading, -1) - heading + np.pi) % (2 * np.pi) - np.pi)
    return float(np.hypot(legs[:, 0], legs[:, 1]).sum() / speed_mps + turns.sum() / turn_rate_rad_s)


def run_drive(drive: Drive, seed: int = 0, level: str = "medium", window_s: float = WINDOW_S,
              config: dict[str, Any] | None = None, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Stream the drive into a fresh pipeline; the cost of each ``window_s`` of it."""
    from cairn.graph.config import SessionConfig
    from cairn.graph.pipeline import SlamPipeline
    from cairn.graph.warmup import warm_up

    plan = office_loops_floor()
    rng = np.random.default_rng(seed)
    period = 1.0 / drive.rate_hz
    n = int(round(drive.duration_s * drive.rate_hz))
    true_poses = drive_route(plan.route, plan.closed, n, period)
    odom = drift_odometry(true_poses, rng, level)
    warm_up()
    pipeline = SlamPipeline(SessionConfig.model_validate(dict(config or {})))
    windows = [Window(k * window_s, min((k + 1) * window_s, drive.duration_s))
               for k in range(int(math.ceil(drive.duration_s / window_s)))]
    publish_every = max(1, int(round(PUBLISH_EVERY_S * drive.rate_hz)))
    gc.collect()
    for i in range(n):
        stamp = i * period
        scan = simulate_scan(plan.walls, true_poses[i], stamp, rng, n_beams=drive.n_beams, fov_rad=drive.fov_rad,
                             max_range_m=drive.max_range_m)
        c0 = time.process_time()
        pipeline.add_odometry(stamp, odom[i])
        pipeline.add_scan(scan)
        if (i + 1) % publish_every == 0:
            pipeline.snapshot()
        w = windows[min(int(stamp // window_s), len(windows) - 1)]
        w.cpu_s += time.process_time() - c0
        w.scans += 1
        if i + 1 == n or int((stamp + period) // window_s) != int(stamp // window_s):
            status = pipeline.status()
            w.rss_mb, w.keyframes, w.factors = _rss_mb(), status["keyframes"], status["optimiser"]["factors"]
            if progress:
                progress(f"{drive.name}: {w.end_s / 60:.1f} min, {w.ms_per_scan:.3f} ms/scan, "
                         f"{w.rss_mb:.0f} MiB, {w.keyframes} keyframes")
    pipeline.close()
    return {"drive": drive.name, "seed": seed, "level": level, "scans": n, "rate_hz": drive.rate_hz,
            "beams": drive.n_beams, "lap_min": round(lap_s(plan) / 60, 2), "windows": [w.as_dict() for w in windows]}


def hour_verdict(report: dict[str, Any], lap_min: float) -> dict[str, Any]:
    """The first full window after the first lap (the map stops growing) against the last one. A
    drive shortened to less than a lap and a window compares its second window (``after_lap`` false)."""
    windows = report["windows"]
    after = [w for w in windows if w["start_min"] >= lap_min]
    first = after[0] if len(after) > 1 else windows[min(1, len(windows) - 1)]
    last = windows[-1]
    return {"first": first, "last": last, "after_lap": len(after) > 1,
            "time_ratio": round(last["ms_per_scan"] / first["ms_per_scan"], 3),
            "memory_ratio": round(last["rss_mb"] / first["rss_mb"], 3)}


def lidar_verdict(report: dict[str, Any], warmup_min: float = 1.0) -> dict[str, Any]:
    """The share of one core the stream costs after its first minute."""
    steady = [w for w in report["windows"] if w["start_min"] >= warmup_min]
    cpu = sum(w["core_share"] * (w["end_min"] - w["start_min"]) * 60 for w in steady)
    span = sum((w["end_min"] - w["start_min"]) * 60 for w in steady)
    return {"core_share": round(cpu / span, 4), "minutes": round(span / 60, 2)}


def format_report(hour: dict[str, Any] | None, lidar: dict[str, Any] | None) -> str:
    lines = []
    for report in (hour, lidar):
        if report is None:
            continue
        lines.append(f"{report['drive']}: {report['scans']} scans at {report['rate_hz']:g} Hz, {report['beams']} beams "
                     f"(a lap is {report['lap_min']} min)")
        lines.append(f"{'minutes':>12} {'scans':>6} {'ms/scan':>8} {'core':>6} {'RSS MiB':>8} {'keyframes':>9} {'factors':>8}")
        for w in report["windows"]:
            lines.append(f"{w['start_min']:>5.1f}-{w['end_min']:<6.1f} {w['scans']:>6} {w['ms_per_scan']:>8.3f} "
                         f"{w['core_share']:>6.3f} {w['rss_mb']:>8.1f} {w['keyframes']:>9} {w['factors']:>8}")
        if "verdict" in report:
            lines.append("verdict: " + ", ".join(f"{k} {v}" for k, v in report["verdict"].items()
                                                 if not isinstance(v, dict)))
    return "\n".join(lines)


def bench_scaling(drives: tuple[str, ...] = ("hour", "lidar"), seed: int = 0, window_s: float = WINDOW_S,
                  config: dict[str, Any] | None = None, duration_scale: float = 1.0,
                  progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the drives; ``duration_scale`` < 1 shortens them (and their windows) for a quick look."""
    out: dict[str, Any] = {"seed": seed, "config": config}
    for name in drives:
        d = DRIVES[name]
        drive = Drive(d.name, d.duration_s * duration_scale, d.rate_hz, d.n_beams, d.fov_rad, d.max_range_m)
        report = run_drive(drive, seed, window_s=(window_s if name == "hour" else 60.0) * duration_scale,
                           config=config, progress=progress)
        if name == "hour":
            report["verdict"] = hour_verdict(report, report["lap_min"])
        else:
            report["verdict"] = lidar_verdict(report, 1.0 * duration_scale)
        out[name] = report
    return out
