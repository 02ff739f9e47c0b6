"""/v1/sessions: create, list, inspect, delete."""
from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.auth import CallerDep
from server.deps import ManagerDep
from server.manager import SessionManager
from server.map_store import session_config_for
from server.routes import problem_responses
from server.schemas import SessionCreate, SessionList, SessionPublic, SessionStatus
from server.store import SessionRecord

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])


def session_public(manager: SessionManager, record: SessionRecord) -> SessionPublic:
    return SessionPublic(id=record.id, name=record.name, created=record.created, config=record.config,
                         status=SessionStatus(**manager.status(record)))


@router.post("", status_code=status.HTTP_201_CREATED, response_model=SessionPublic,
             responses=problem_responses(404, 422))
def create_session(manager: ManagerDep, caller: CallerDep, body: SessionCreate | None = None) -> SessionPublic:
    """A new session, owned by the caller's API key (422 once the key holds CAIRN_MAX_SESSIONS_PER_KEY).

    With ``map``, a localisation session in a stored map or in another session's map (404 if unknown)."""
    body = body or SessionCreate()
    # With a map source: a localisation session in that map (server.map_store)
    config = session_config_for(manager, body.config, body.map, body.initial_pose, caller)
    return session_public(manager, manager.create(body.name, config, owner=caller))


@router.get("", response_model=SessionList)
def list_sessions(manager: ManagerDep, caller: CallerDep) -> SessionList:
    """The caller's sessions (every session in open mode)."""
    return SessionList(sessions=[session_public(manager, r)
                                 for r in manager.list(owner=caller, all_owners=caller is None)])


@router.get("/{session_id}", response_model=SessionPublic, responses=problem_responses(404))
def get_session(session_id: str, manager: ManagerDep) -> SessionPublic:
    return session_public(manager, manager.get(session_id))


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT, responses=problem_responses(404))
def delete_session(session_id: str, manager: ManagerDep) -> Response:
    manager.delete(session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
