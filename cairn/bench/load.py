"""``cairn bench load``: simulated robots replaying concurrently against one service on loopback.

Each robot is a thread with its own HTTP connection: it creates a session,
drives its own simulated run through the L-shaped floor (its own rng seed), and
posts one batch of ``per_batch`` scans (with their odometry) every
``per_batch * scan_period_s / speedup`` seconds, as a robot streaming in real
time would; every ``map_every`` batches it also GETs its ``map.png`` (a UI
watching the map). After its last batch it flushes and checks that the service
processed every scan it sent. Without ``url`` the bench starts its own server
(``python -m cairn.server``, a fresh data dir) and so knows its pid; with ``url`` pass
``server_pid`` to get the memory figure.

Reported: batch POST and map GET latencies (p50, p99, max), errors (any reply
other than the expected 2xx, or no reply), throughput (scans acknowledged per
second while posting, and scans processed per second until every robot's flush
returned), the server's peak resident memory (VmHWM of /proc/<pid>/status), and the peak
of the memory the server and every process under it hold together, as the sum of their
proportional set sizes sampled every quarter second, so that pages they share count once.
Requests are bounded: robots x batches POSTs, at most that many map GETs, one
flush per robot; the bench stops by itself.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import httpx
import numpy as np

from cairn.frontends.errors import CairnError

REPO_ROOT = Path(__file__).resolve().parents[2]   # the checkout: cairn/bench/load.py
STARTUP_TIMEOUT_S = 60.0


class LoadError(CairnError):
    """The bench could not run (server did not start, bad arguments)."""


@dataclass
class RobotFigures:
    """What one robot measured."""

    post_s: list[float] = field(default_factory=list)
    map_s: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    scans_sent: int = 0
    scans_processed: int = 0
    last_post_at: float = 0.0      # time.monotonic() when its last batch POST returned


def percentile_ms(samples: list[float], q: float) -> float | None:
    return round(float(np.percentile(samples, q)) * 1000.0, 2) if samples else None


def peak_rss_mb(pid: int | None) -> float | None:
    """VmHWM (peak resident set) of process ``pid``, MiB; None when unknown."""
    kb = None if pid is None else _status_kb(f"/proc/{pid}/status", "VmHWM:")
    return None if kb is None else round(kb / 1024.0, 1)


def tree_pss_mb(pid: int | None, fields: tuple[str, ...] = ("Pss:",)) -> tuple[float, int] | None:
    """(MiB, processes): the proportional set size of process ``pid`` and every process under it,
    summed; None when ``pid`` is unknown. Processes that end while it reads are left out.
    ``fields``: other /proc/PID/smaps_rollup lines to sum instead (e.g. the private pages,
    which no other process's mappings change)."""
    if pid is None or not os.path.exists(f"/proc/{pid}"):
        return None
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(")") + 2:].split()[1])     # the name may hold spaces and brackets
        children.setdefault(ppid, []).append(int(entry))
    total_kb, count, todo = 0, 0, [pid]
    while todo:
        p = todo.pop()
        todo.extend(children.get(p, []))
        kb = _rollup_kb(p, fields)
        if kb is not None:
            total_kb, count = total_kb + kb, count + 1
    return (round(total_kb / 1024.0, 1), count) if count else None


def _rollup_kb(pid: int, fields: tuple[str, ...]) -> int | None:
    """The sum of ``fields`` of /proc/PID/smaps_rollup (VmRSS when it cannot be read); None when neither can."""
    values = [_status_kb(f"/proc/{pid}/smaps_rollup", key) for key in fields]
    if all(v is not None for v in values):
        return sum(values)
    return _status_kb(f"/proc/{pid}/status", "VmRSS:")


def _status_kb(path: str, key: str) -> int | None:
    """The kB figure of the ``key`` line of a /proc status-style file; None when unreadable."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


class _MemorySampler(threading.Thread):
    """Samples ``tree_pss_mb(pid)`` until stopped, and once more then; keeps the largest sum and
    process count. (The last sample sees every process a run too short for the period started.)"""

    def __init__(self, pid: int | None, period_s: float = 0.25, fields: tuple[str, ...] = ("Pss:",)):
        super().__init__(name="memory-sampler", daemon=True)
        self.pid, self.period_s, self.fields = pid, period_s, fields
        self.peak_mb: float | None = None
        self.peak_processes: int | None = None
        self._stop_event = threading.Event()

    def run(self) -> None:
        self._sample()
        while not self._stop_event.wait(self.period_s):
            self._sample()

    def stop(self) -> None:
        if not self._stop_event.is_set():
            self._stop_event.set()
            self.join()
            self._sample()

    def _sample(self) -> None:
        sample = tree_pss_mb(self.pid, self.fields)
        if sample is not None:
            self.peak_mb = max(self.peak_mb or 0.0, sample[0])
            self.peak_processes = max(self.peak_processes or 0, sample[1])


def robot_batches(index: int, scans: int, per_batch: int, n_beams: int, scan_period_s: float,
                  seed: int) -> list[dict[str, Any]]:
    """Robot ``index``'s run as wire batches (its own rng, so every robot drives a different drift)."""
    from cairn.bench.sim import l_shaped_floor, simulate_run

    run = simulate_run(l_shaped_floor(), scans, np.random.default_rng(seed + index), "medium",
                       scan_period_s=scan_period_s, n_beams=n_beams)
    batches = []
    for k, start in enumerate(range(0, scans, per_batch)):
        idx = range(start, min(start + per_batch, scans))
        batches.append({
            "batch_id": f"robot{index:02d}-{k:05d}",
            "odometry": [{"stamp": float(run.stamps[i]), "x": float(run.odom_poses[i][0]),
                          "y": float(run.odom_poses[i][1]), "theta": float(run.odom_poses[i][2])} for i in idx],
            "scans": [{"stamp": float(run.stamps[i]), "angle_min": float(run.scans[i].angle_min),
                       "angle_increment": float(run.scans[i].angle_increment),
                       "range_min": float(run.scans[i].range_min), "range_max": float(run.scans[i].range_max),
                       "ranges": [round(float(r), 4) for r in run.scans[i].ranges]} for i in idx],
        })
    return batches


def _drive(url: str, index: int, robots: int, batches: list[dict], period_s: float, map_every: int,
           start_at: float, headers: dict[str, str], flush_timeout_s: float) -> RobotFigures:
    figures = RobotFigures()
    with httpx.Client(base_url=url, timeout=60.0, headers=headers) as http:
        try:
            reply = http.post("/v1/sessions", json={"name": f"load-robot-{index:02d}"})
            reply.raise_for_status()
            session_id = reply.json()["id"]
        except httpx.HTTPError as e:
            figures.errors.append(f"create: {e}")
            return figures
        # Stagger the robots over one period so their batches do not all land at once
        next_at = start_at + period_s * index / robots
        for k, batch in enumerate(batches):
            time.sleep(max(next_at - time.monotonic(), 0.0))
            next_at += period_s
            t0 = time.perf_counter()
            try:
                reply = http.post(f"/v1/sessions/{session_id}/batches", json=batch)
                figures.post_s.append(time.perf_counter() - t0)
                if reply.status_code != 202:
                    figures.errors.append(f"batch {k}: {reply.status_code} {reply.text[:200]}")
                else:
                    figures.scans_sent += len(batch["scans"])
            except httpx.HTTPError as e:
                figures.errors.append(f"batch {k}: {type(e).__name__}: {e}")
            figures.last_post_at = time.monotonic()
            if map_every and (k + 1) % map_every == 0:
                t0 = time.perf_counter()
                try:
                    reply = http.get(f"/v1/sessions/{session_id}/map.png")
                    figures.map_s.append(time.perf_counter() - t0)
                    if reply.status_code != 200:
                        figures.errors.append(f"map after batch {k}: {reply.status_code}")
                except httpx.HTTPError as e:
                    figures.errors.append(f"map after batch {k}: {type(e).__name__}: {e}")
        try:
            reply = http.post(f"/v1/sessions/{session_id}/flush", params={"timeout_s": flush_timeout_s},
                              timeout=flush_timeout_s + 30)
            reply.raise_for_status()
            status = reply.json()["status"]
            figures.scans_processed = status["scans_processed"]
            if status["scans_processed"] != figures.scans_sent or status["errors"]:
                figures.errors.append(f"processed {status['scans_processed']} of {figures.scans_sent} scans, "
                                      f"{status['errors']} pipeline errors")
        except httpx.HTTPError as e:
            figures.errors.append(f"flush: {type(e).__name__}: {e}")
    return figures


def bench_load(robots: int = 16, scans: int = 150, url: str | None = None, per_batch: int = 5,
               scan_period_s: float = 0.2, speedup: float = 1.0, n_beams: int = 180, map_every: int = 5,
               seed: int = 0, api_key: str | None = None, server_pid: int | None = None,
               flush_timeout_s: float = 600.0, emit: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Run the load and return its figures (see the module docstring)."""
    if robots < 1 or scans < 1 or per_batch < 1 or speedup <= 0:
        raise LoadError("robots, scans and per_batch must be at least 1, speedup positive")
    emit(f"simulating {robots} robots x {scans} scans ({n_beams} beams)")
    runs = [robot_batches(i, scans, per_batch, n_beams, scan_period_s, seed) for i in range(robots)]
    period_s = per_batch * scan_period_s / speedup
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    server = None if url is not None else _OwnServer.start(api_key)
    sampler = None
    try:
        if server is not None:
            url, server_pid = server.url, server.pid
        emit(f"service {url}" + (f" (pid {server_pid})" if server_pid else "") +
             f"; one batch of {per_batch} scans per robot every {period_s:.2f} s, map.png every {map_every} batches")
        results: list[RobotFigures | None] = [None] * robots
        start_at = time.monotonic() + 0.5
        threads = [threading.Thread(target=lambda i=i: results.__setitem__(i, _drive(
            url, i, robots, runs[i], period_s, map_every, start_at, headers, flush_timeout_s)), name=f"robot-{i}")
            for i in range(robots)]
        sampler = _MemorySampler(server_pid)
        sampler.start()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall_s = time.monotonic() - start_at
        sampler.stop()
        peak_mb = peak_rss_mb(server_pid)
    finally:
        if sampler is not None:
            sampler.stop()
        if server is not None:
            server.stop()
    figures = [r or RobotFigures(errors=["robot thread died"]) for r in results]
    posts = [s for f in figures for s in f.post_s]
    maps = [s for f in figures for s in f.map_s]
    errors = [e for f in figures for e in f.errors]
    sent = sum(f.scans_sent for f in figures)
    processed = sum(f.scans_processed for f in figures)
    posting_s = max((f.last_post_at for f in figures), default=start_at) - start_at
    report = {
        "robots": robots, "scans_per_robot": scans, "per_batch": per_batch, "beams": n_beams,
        "speedup": speedup, "batch_posts": len(posts), "map_gets": len(maps), "errors": len(errors),
        "post_p50_ms": percentile_ms(posts, 50), "post_p99_ms": percentile_ms(posts, 99),
        "post_max_ms": percentile_ms(posts, 100),
        "map_p50_ms": percentile_ms(maps, 50), "map_p99_ms": percentile_ms(maps, 99),
        "map_max_ms": percentile_ms(maps, 100),
        "scans_acknowledged": sent, "scans_processed": processed,
        "ack_scans_per_s": round(sent / posting_s, 1) if posting_s > 0 else None,
        "processed_scans_per_s": round(processed / wall_s, 1) if wall_s > 0 else None,
        "wall_s": round(wall_s, 1), "server_peak_rss_mb": peak_mb,
        "total_peak_pss_mb": sampler.peak_mb, "peak_processes": sampler.peak_processes,
    }
    for e in errors[:10]:
        emit(f"error: {e}")
    emit(format_report(report))
    return report


def format_report(r: dict[str, Any]) -> str:
    return "\n".join([
        f"{r['robots']} robots x {r['scans_per_robot']} scans: {r['batch_posts']} batch POSTs, "
        f"{r['map_gets']} map GETs, {r['errors']} errors, {r['wall_s']} s wall",
        f"batch POST  p50 {r['post_p50_ms']} ms  p99 {r['post_p99_ms']} ms  max {r['post_max_ms']} ms",
        f"map.png GET p50 {r['map_p50_ms']} ms  p99 {r['map_p99_ms']} ms  max {r['map_max_ms']} ms",
        f"throughput  {r['ack_scans_per_s']} scans/s acknowledged, {r['processed_scans_per_s']} scans/s processed "
        f"({r['scans_processed']} of {r['scans_acknowledged']})",
        f"cairn.server peak RSS {r['server_peak_rss_mb']} MiB; with every process under it "
        f"({r['peak_processes']} processes at most) {r['total_peak_pss_mb']} MiB PSS at peak",
    ])


def checkout_env() -> dict[str, str]:
    """This process's environment with the checkout first on PYTHONPATH: for the child processes a bench starts."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    return env


class _OwnServer:
    """``python -m cairn.server`` on a free loopback port with a throw-away data dir."""

    def __init__(self, proc: subprocess.Popen, url: str, data_dir: str):
        self.proc, self.url, self.data_dir = proc, url, data_dir

    @property
    def pid(self) -> int:
        return self.proc.pid

    @classmethod
    def start(cls, api_key: str | None) -> _OwnServer:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        data_dir = tempfile.mkdtemp(prefix="cairn-load-")
        env = checkout_env()
        env.setdefault("CAIRN_LOG_LEVEL", "warning")
        if api_key:
            env["CAIRN_API_KEYS"] = api_key
        log = open(Path(data_dir) / "cairn.server.log", "wb")
        proc = subprocess.Popen([sys.executable, "-m", "cairn.server", "--host", "127.0.0.1", "--port", str(port),
                                 "--data-dir", data_dir], cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        server = cls(proc, f"http://127.0.0.1:{port}", data_dir)
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            try:
                if httpx.get(f"{server.url}/healthz", timeout=1.0).status_code == 200:
                    return server
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        text = (Path(data_dir) / "cairn.server.log").read_text(errors="replace")[-2000:]
        server.stop()
        raise LoadError(f"the server did not start:\n{text}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        shutil.rmtree(self.data_dir, ignore_errors=True)
