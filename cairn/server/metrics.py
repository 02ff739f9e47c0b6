"""Process-wide figures for ``/metrics``, in the Prometheus text exposition format (version 0.0.4).

Totals only: no per-session labels (sessions come and go, and a label per session
would grow without bound). HTTP figures are labelled by route *template*
(``/v1/sessions/{session_id}/batches``, or ``unmatched``), method and status, each from
a fixed set: a method outside RFC 9110's is counted as ``other``, so a client making
methods up cannot grow the exposition (or the memory behind it).
Counters count since the process started (a restart replays each log, and counts it again).
"""
from __future__ import annotations

import bisect
import os
import threading
from collections import defaultdict

# Latency buckets of HTTP requests, s (Prometheus' usual ladder, finer at the fast end)
DURATION_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)

# The request methods of RFC 9110 (and PATCH): any other is labelled "other"
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT"})
OTHER_METHOD = "other"

# name -> help text of the counters the service keeps
COUNTERS = {
    "batches_accepted": "batches durably appended (acknowledged with 202, not duplicates)",
    "batches_duplicate": "batches re-sent with an id already accepted (acknowledged, not applied again)",
    "batches_backlogged": "batches refused with 429 because their session's worker was too far behind",
    "scans_accepted": "scans in accepted batches",
    "batches_processed": "batches handed to a session pipeline by its worker",
    "scans_processed": "scans handed to a session pipeline",
    "pipeline_errors": "exceptions a pipeline raised (the worker logged them and went on)",
    "optimisation_seconds": "time spent in the optimiser (iSAM2 updates and batch re-optimisations), s",
    "optimiser_updates": "iSAM2 updates",
    "loop_closures_accepted": "loop closures added to a graph",
    "loop_closures_rejected": "loop closure candidates refused by verification",
}


class Metrics:
    """Thread-safe counters and request histograms; gauges are read at scrape time by the caller."""

    def __init__(self):
        self._lock = threading.Lock()
        self._counters: dict[str, float] = dict.fromkeys(COUNTERS, 0.0)
        self._requests: dict[tuple[str, str, str], int] = defaultdict(int)
        # (method, route) -> bucket counts (len(DURATION_BUCKETS_S) + 1, the last is +Inf), sum
        self._durations: dict[tuple[str, str], list] = {}

    def inc(self, name: str, amount: float = 1.0) -> None:
        if amount:
            with self._lock:
                self._counters[name] += amount

    def value(self, name: str) -> float:
        with self._lock:
            return self._counters[name]

    def observe_request(self, method: str, route: str, status: int, duration_s: float) -> None:
        method = method if method in HTTP_METHODS else OTHER_METHOD
        with self._lock:
            self._requests[(method, route, str(status))] += 1
            entry = self._durations.setdefault((method, route), [[0] * (len(DURATION_BUCKETS_S) + 1), 0.0])
            entry[0][bisect.bisect_left(DURATION_BUCKETS_S, duration_s)] += 1
            entry[1] += duration_s

    def render(self, gauges: dict[str, tuple[str, float]]) -> str:
        """The exposition text; ``gauges`` maps name -> (help, value), read by the caller just now."""
        lines: list[str] = []
        with self._lock:
            counters = dict(self._counters)
            requests = dict(self._requests)
            durations = {k: ([*v[0]], v[1]) for k, v in self._durations.items()}
        for name, help_text in COUNTERS.items():
            _family(lines, f"cairn_{name}_total", "counter", help_text)
            lines.append(f"cairn_{name}_total {_number(counters[name])}")
        _family(lines, "cairn_http_requests_total", "counter", "HTTP requests answered, by method, route and status")
        for (method, route, status), n in sorted(requests.items()):
            lines.append(f'cairn_http_requests_total{{{_labels(method=method, route=route, status=status)}}} {n}')
        _family(lines, "cairn_http_request_duration_seconds", "histogram",
                "time from request to the end of the response, s, by method and route")
        for (method, route), (buckets, total) in sorted(durations.items()):
            labels = _labels(method=method, route=route)
            cumulative = 0
            for bound, n in zip((*DURATION_BUCKETS_S, float("inf")), buckets):
                cumulative += n
                le = "+Inf" if bound == float("inf") else repr(bound)
                lines.append(f'cairn_http_request_duration_seconds_bucket{{{labels},le="{le}"}} {cumulative}')
            lines.append(f"cairn_http_request_duration_seconds_sum{{{labels}}} {_number(total)}")
            lines.append(f"cairn_http_request_duration_seconds_count{{{labels}}} {cumulative}")
        for name, (help_text, value) in gauges.items():
            _family(lines, name, "gauge", help_text)
            lines.append(f"{name} {_number(value)}")
        return "\n".join(lines) + "\n"


def process_memory_bytes() -> tuple[float, float]:
    """(resident, peak resident) memory of this process, bytes, from /proc/self/status; NaN elsewhere."""
    rss = peak = float("nan")
    try:
        with open(f"/proc/{os.getpid()}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = float(line.split()[1]) * 1024
                elif line.startswith("VmHWM:"):
                    peak = float(line.split()[1]) * 1024
    except OSError:
        pass
    return rss, peak


def _family(lines: list[str], name: str, kind: str, help_text: str) -> None:
    lines.append(f"# HELP {name} {help_text}")
    lines.append(f"# TYPE {name} {kind}")


def _labels(**labels: str) -> str:
    return ",".join(f'{k}="{_escape(v)}"' for k, v in labels.items())


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(value: float) -> str:
    if value != value:
        return "NaN"
    return repr(int(value)) if float(value).is_integer() else repr(float(value))
