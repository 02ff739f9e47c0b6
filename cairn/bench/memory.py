"""``cairn bench memory``: what sessions add to an idle service's memory.

A server of its own on loopback (``python -m cairn.server``, a throw-away data dir) is started
and left to warm up (``/healthz`` ready, then a settling pause); its idle memory is the
proportional set size (PSS) of the server and every process under it, summed (pages they
share count once). Then ``sessions`` replays of the log (``cairn replay``, each its own
session and process, not under the server) run at once, and the same sum is sampled every
quarter second until they have all flushed; the figure is its peak minus the idle server's.
The same is reported for the pages the server wrote itself (``Private_Dirty``: heap, stacks):
PSS also moves when other processes on the machine map or unmap the libraries the server shares
with them, the written pages only with what the server itself holds.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from cairn.bench.load import LoadError, _MemorySampler, _OwnServer, checkout_env, tree_pss_mb

SETTLE_S = 2.0          # after /healthz says ready: the start-up's last allocations
READY_TIMEOUT_S = 300.0  # a first start after an install compiles the kernels
WRITTEN = ("Private_Dirty:",)


def bench_memory(log: Path, sessions: int = 1, settle_s: float = SETTLE_S) -> dict[str, Any]:
    """Idle and peak PSS (MiB) of a server of its own, and what ``sessions`` concurrent replays of
    ``log`` added: {"sessions", "idle_mb", "peak_mb", "added_mb", "per_session_mb", the same of
    the pages the server wrote ("idle_written_mb", "peak_written_mb", "added_written_mb"), "wall_s",
    "replays"}; raises LoadError when the server does not start or a replay fails."""
    server = _OwnServer.start(None)
    try:
        _wait_ready(server.url)
        time.sleep(settle_s)
        idle = tree_pss_mb(server.pid)
        idle_written = tree_pss_mb(server.pid, WRITTEN)
        if idle is None or idle_written is None:
            raise LoadError("the server's memory cannot be read (no /proc?)")
        env = checkout_env()
        sampler, written = _MemorySampler(server.pid), _MemorySampler(server.pid, fields=WRITTEN)
        sampler.start()
        written.start()
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-m", "cairn.clients.cli", "replay", str(log), "--url",
                                   server.url, "--quiet", "--session", f"memory-{i}"],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
                 for i in range(sessions)]
        outputs = [p.communicate()[0] for p in procs]
        wall = time.perf_counter() - t0
        sampler.stop()
        written.stop()
        failed = [out for p, out in zip(procs, outputs) if p.returncode != 0]
        if failed:
            raise LoadError(f"{len(failed)} of {sessions} replays failed:\n{failed[0][-2000:]}")
        added = sampler.peak_mb - idle[0]
        return {"sessions": sessions, "idle_mb": idle[0], "peak_mb": sampler.peak_mb, "added_mb": round(added, 1),
                "per_session_mb": round(added / sessions, 1), "idle_written_mb": idle_written[0],
                "peak_written_mb": written.peak_mb, "added_written_mb": round(written.peak_mb - idle_written[0], 1),
                "wall_s": round(wall, 2),
                "replays": [out.strip().splitlines()[-1] if out.strip() else "" for out in outputs]}
    finally:
        server.stop()


def _wait_ready(url: str) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if httpx.get(f"{url}/healthz", timeout=5.0).json().get("kernels") == "ready":
            return
        time.sleep(0.2)
    raise LoadError(f"the server did not warm up within {READY_TIMEOUT_S:.0f} s")


def format_report(r: dict[str, Any]) -> str:
    return (f"{r['sessions']} session(s) of the log at once: idle server {r['idle_mb']} MiB PSS, "
            f"peak {r['peak_mb']} MiB, added {r['added_mb']} MiB, {r['per_session_mb']} MiB a session "
            f"({r['wall_s']} s); pages it wrote: idle {r['idle_written_mb']} MiB, added {r['added_written_mb']} MiB")
