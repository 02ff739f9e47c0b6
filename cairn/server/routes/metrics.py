"""/metrics: process-wide totals in the Prometheus text format (no per-session labels)."""
from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from cairn.server.deps import ManagerDep
from cairn.server.metrics import process_memory_bytes

router = APIRouter(tags=["health"])

PROMETHEUS_MEDIA_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/metrics", response_class=PlainTextResponse, responses={
    200: {"content": {"text/plain": {"example": "cairn_batches_accepted_total 12\n"}}}})
def metrics(request: Request, manager: ManagerDep) -> PlainTextResponse:
    """Counters (batches, scans, optimisation time, loop closures, HTTP requests by route) and gauges
    (sessions, work-queue depth, memory), Prometheus text exposition format 0.0.4."""
    pending = manager.pending_batches()
    rss, peak = process_memory_bytes()
    gauges = {
        "cairn_sessions": ("live sessions", len(pending)),
        "cairn_queue_depth_batches": ("accepted batches not yet processed, all sessions", sum(pending)),
        "cairn_queue_depth_max_batches": ("the largest queue of one session, batches", max(pending, default=0)),
        "process_resident_memory_bytes": ("resident memory of the server process, bytes", rss),
        "cairn_process_peak_resident_memory_bytes": ("peak resident memory (VmHWM), bytes", peak),
    }
    return PlainTextResponse(request.app.state.metrics.render(gauges), media_type=PROMETHEUS_MEDIA_TYPE)
