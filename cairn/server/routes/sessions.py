"""/v1/sessions: create, list, inspect, delete."""
from __future__ import annotations

import re
from typing import Annotated

import anyio
from fastapi import APIRouter, Header, Request, Response, status

from cairn.server.auth import CallerDep
from cairn.server.bodies import json_body, read_json
from cairn.server.deps import ManagerDep
from cairn.server.errors import BadIdempotencyKey, FieldError
from cairn.server.manager import SessionManager
from cairn.server.map_store import session_config_for
from cairn.server.routes import problem_responses
from cairn.server.schemas import SessionCreate, SessionList, SessionPublic, SessionStatus
from cairn.server.store import SessionRecord, batch_digest

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])

# Models whose schemas the app adds to OpenAPI (the body is parsed by hand, see server.bodies)
OPENAPI_BODIES = (SessionCreate,)

# draft-ietf-httpapi-idempotency-key-header: a client-chosen token; here visible ASCII, at most 255 characters
IDEMPOTENCY_KEY = re.compile(r"[\x21-\x7e]{1,255}")
REPLAYED_HEADER = "Idempotent-Replayed"

IdempotencyKey = Annotated[str | None, Header(
    description="a client-chosen token (visible ASCII, 1-255 characters) naming this create: a retry with the "
                "same key and body gets the session the first made (201, `Idempotent-Replayed: true`) instead "
                "of a second one; the same key with another body is a 422. Per API key, while the session lives.",
    json_schema_extra={"pattern": f"^{IDEMPOTENCY_KEY.pattern}$"})]


def session_public(manager: SessionManager, record: SessionRecord, status_: dict | None = None) -> SessionPublic:
    return SessionPublic(id=record.id, name=record.name, created=record.created, config=record.config,
                         status=SessionStatus(**(status_ if status_ is not None else manager.status(record))))


@router.post("", status_code=status.HTTP_201_CREATED, response_model=SessionPublic,
             responses=problem_responses(404, 409, 415, 422, 503, 507),
             openapi_extra=json_body(SessionCreate, required=False))
async def create_session(request: Request, response: Response, manager: ManagerDep, caller: CallerDep,
                         idempotency_key: IdempotencyKey = None) -> SessionPublic:
    """A new session (body: SessionCreate, optional), owned by the caller's API key (422 once the key holds
    CAIRN_MAX_SESSIONS_PER_KEY, 503 once the service holds CAIRN_MAX_SESSIONS).

    With ``map``, a localisation session in a stored map or in another session's map (404 if unknown)."""
    if idempotency_key is not None and not IDEMPOTENCY_KEY.fullmatch(idempotency_key):
        raise BadIdempotencyKey("Idempotency-Key must be 1 to 255 visible ASCII characters",
                                [FieldError("Idempotency-Key", f"got {len(idempotency_key)} characters, "
                                                               "not all visible ASCII or too many")])
    body = await read_json(request, SessionCreate, required=False) or SessionCreate()
    record, replayed = await anyio.to_thread.run_sync(_create, manager, caller, body, idempotency_key)
    if replayed:
        response.headers[REPLAYED_HEADER] = "true"
    return await anyio.to_thread.run_sync(session_public, manager, record)


def _create(manager: SessionManager, caller: str | None, body: SessionCreate,
            idempotency_key: str | None) -> tuple[SessionRecord, bool]:
    digest = batch_digest(body.model_dump(mode="json")) if idempotency_key is not None else None
    if idempotency_key is not None:
        existing = manager.created_with(caller, idempotency_key, digest)
        if existing is not None:
            return existing, True
    # With a map source: a localisation session in that map (server.map_store)
    config = session_config_for(manager, body.config, body.map, body.initial_pose, caller)
    return manager.create(body.name, config, owner=caller, idempotency_key=idempotency_key,
                          request_digest=digest), False


@router.get("", response_model=SessionList)
def list_sessions(manager: ManagerDep, caller: CallerDep) -> SessionList:
    """The caller's sessions (every session in open mode); one being deleted is not listed."""
    records = manager.list(owner=caller, all_owners=caller is None)
    return SessionList(sessions=[session_public(manager, r, s) for r, s in manager.statuses(records)])


@router.get("/{session_id}", response_model=SessionPublic, responses=problem_responses(404))
def get_session(session_id: str, manager: ManagerDep) -> SessionPublic:
    return session_public(manager, manager.get(session_id))


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT, responses=problem_responses(404, 503, 507))
def delete_session(session_id: str, manager: ManagerDep) -> Response:
    manager.delete(session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
