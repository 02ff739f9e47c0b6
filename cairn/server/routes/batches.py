"""/v1/sessions/{id}/batches and /flush: durable appends, and waiting for processing."""
from __future__ import annotations

from typing import Annotated

import anyio
from fastapi import APIRouter, Query, Request, status

from cairn.graph.config import SpotConfig
from cairn.server.bodies import json_body, parse_body, require_json
from cairn.server.deps import ManagerDep, SettingsDep
from cairn.server.errors import FlushTimeout, InvalidBatch
from cairn.server.routes import problem_responses
from cairn.server.schemas import (
    BatchAccepted,
    BatchIn,
    FlushResult,
    SessionStatus,
    angular_step_error,
    check_batch_limits,
    spot_errors,
)

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["batches"])


# Models whose schemas the app adds to OpenAPI (the batch body is parsed by hand, see below)
OPENAPI_BODIES = (BatchIn,)


@router.post("/batches", status_code=status.HTTP_202_ACCEPTED, response_model=BatchAccepted,
             responses=problem_responses(404, 409, 413, 415, 422, 429, 503, 507), openapi_extra=json_body(BatchIn))
async def post_batch(request: Request, session_id: str, manager: ManagerDep, settings: SettingsDep) -> BatchAccepted:
    """Append a batch (body: BatchIn, Content-Type application/json); the reply is sent only after it is
    durably stored. Processing is asynchronous. 429 with Retry-After while the session's worker is
    CAIRN_MAX_PENDING_BATCHES behind; 507 when the store is full (nothing stored)."""
    # Parsing a big body is CPU: on a worker thread, so the event loop keeps serving everyone else
    body = await request.body()
    require_json(request.headers.get("content-type"))
    return await anyio.to_thread.run_sync(_accept_batch, session_id, body, manager, settings)


def _accept_batch(session_id: str, body: bytes, manager, settings) -> BatchAccepted:
    manager.worker(session_id)  # 404 before any other complaint
    batch = parse_body(BatchIn, body)
    check_batch_limits(batch, settings)
    errors = batch.field_errors()
    errors += [e for i, scan in enumerate(batch.scans)
               if (e := angular_step_error(scan, f"scans[{i}]", settings.max_beams_per_scan)) is not None]
    if errors:
        raise InvalidBatch("the batch breaks a rule the schema cannot express", errors)
    if batch.spots:
        rig = SpotConfig(**manager.get(session_id).config.get("spots", {})).rig()
        if errors := spot_errors(batch, rig):
            raise InvalidBatch("a spot does not fit the session's camera and lasers (config spots)", errors)
    result = manager.append(session_id, batch)
    return BatchAccepted(batch_id=batch.batch_id, seq=result.seq, duplicate=result.duplicate,
                         odometry=result.odometry, scans=result.scans, wheels=result.wheels, imu=result.imu,
                         spots=len(batch.spots))


@router.post("/flush", response_model=FlushResult, responses=problem_responses(404, 504))
async def flush(request: Request, session_id: str, manager: ManagerDep, settings: SettingsDep,
                timeout_s: Annotated[float | None,
                                     Query(gt=0, description="s; default and cap: CAIRN_FLUSH_TIMEOUT_S")] = None,
                ) -> FlushResult:
    """Return once every batch accepted before this call is processed and its snapshot published."""
    # The wait parks a thread: on the flush pool, so waiting clients cannot take the batch POSTs' threads
    return await anyio.to_thread.run_sync(_flush, session_id, manager, settings, timeout_s,
                                          limiter=request.app.state.flush_limiter)


def _flush(session_id: str, manager, settings, timeout_s: float | None) -> FlushResult:
    worker = manager.worker(session_id)
    timeout_s = min(timeout_s or settings.flush_timeout_s, settings.flush_timeout_s)
    if not worker.flush(timeout_s):
        raise FlushTimeout(f"not everything accepted was processed within {timeout_s} s "
                           f"(state {worker.status()['state']}); try again")
    record = manager.get(session_id)
    return FlushResult(processed_seq=worker.published.seq, status=SessionStatus(**manager.status(record)))
