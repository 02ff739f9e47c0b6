"""/v1/sessions/{id}/events: Server-Sent Events, one each time the session publishes a new estimate.

Each ``snapshot`` event carries what a live view redraws at once: the counters, the keyframe
poses (map frame, mm and 0.1 mrad) with their stamps, and the accepted loop closures as
keyframe pairs; the map image, line and spot landmarks stay behind their own GETs, which the
viewer asks for only after an event says the estimate moved. Events come at most every
``MIN_INTERVAL_S`` (the latest estimate then), a comment every ``KEEP_ALIVE_S`` keeps proxies
from closing an idle stream, and an ``end`` event closes it when the session is deleted.
The stream reads the worker's published reference (never waits for the optimiser).
"""
from __future__ import annotations

import json
import time

import anyio
from fastapi import APIRouter
from fastapi.responses import StreamingResponse

from cairn.server.deps import ManagerDep
from cairn.server.errors import UnknownSession
from cairn.server.routes import problem_responses
from cairn.server.worker import Published

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["products"])

EVENT_STREAM = "text/event-stream"
POLL_S = 0.1            # how often the stream looks at the published estimate
MIN_INTERVAL_S = 0.25   # at most four events a second
KEEP_ALIVE_S = 15.0


def snapshot_event(session_id: str, published: Published, state: str) -> dict:
    """The ``snapshot`` event's data: counters, keyframe poses and stamps, accepted loops (keyframe pairs)."""
    snap = published.snapshot
    status = published.pipeline_status
    loops = status.get("loop_closures") or {}
    kf = snap.keyframe_poses
    return {
        "session_id": session_id, "seq": published.seq, "version": snap.version, "settled": published.settled,
        "state": state, "scans_processed": published.scans_processed, "keyframes": int(len(kf)),
        "loops": {k: int(loops.get(k, 0)) for k in ("accepted", "rejected", "retracted", "pending", "corridor")},
        "lines": int((status.get("lines") or {}).get("landmarks", 0)), "spots": len(snap.spots),
        "keyframe_poses": [[round(float(x), 3), round(float(y), 3), round(float(t), 4)] for x, y, t in kf],
        "keyframe_stamps": [round(float(t), 4) for t in snap.stamps[snap.keyframe_index]],
        "loop_edges": [[int(e.i), int(e.j)] for e in snap.edges if e.kind == "loop"],
    }


def _event(name: str, data: dict, event_id: int | None = None) -> str:
    head = f"event: {name}\n" + (f"id: {event_id}\n" if event_id is not None else "")
    return head + f"data: {json.dumps(data, separators=(',', ':'))}\n\n"


@router.get("/events", response_class=StreamingResponse, responses={
    **problem_responses(404), 200: {"content": {EVENT_STREAM: {}},
                                    "description": "`snapshot` events (JSON data), `end` when the session is deleted"}})
async def session_events(session_id: str, manager: ManagerDep) -> StreamingResponse:
    """A Server-Sent Events stream of the session's estimate: a `snapshot` event now and after each new one."""
    manager.worker(session_id)   # 404 before the stream starts

    async def stream():
        yield "retry: 2000\n\n"
        sent, sent_at, spoke_at = None, 0.0, time.monotonic()
        while True:
            try:
                worker = manager.worker(session_id)
            except UnknownSession:
                yield _event("end", {"session_id": session_id, "reason": "the session was deleted"})
                return
            published = worker.published
            key = (published.seq, published.snapshot.version, published.settled)
            now = time.monotonic()
            if key != sent and now - sent_at >= MIN_INTERVAL_S:
                data = await anyio.to_thread.run_sync(snapshot_event, session_id, published, worker.status()["state"])
                yield _event("snapshot", data, published.snapshot.version)
                sent, sent_at, spoke_at = key, now, now
            elif now - spoke_at >= KEEP_ALIVE_S:
                yield ": keep-alive\n\n"
                spoke_at = now
            await anyio.sleep(POLL_S)

    return StreamingResponse(stream(), media_type=EVENT_STREAM,
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})
