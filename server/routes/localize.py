"""/v1/sessions/{id}/localize: place one scan in a localisation session's map."""
from __future__ import annotations

from fastapi import APIRouter

from server.deps import ManagerDep
from server.map_schemas import LocalizeIn, LocalizeOut
from server.map_store import localize
from server.routes import problem_responses

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["localisation"])


@router.post("/localize", response_model=LocalizeOut, responses=problem_responses(404, 422))
def localize_scan(session_id: str, body: LocalizeIn, manager: ManagerDep) -> LocalizeOut:
    """Corrected base pose, covariance and match quality of a scan from a pose hypothesis;
    without one, global localisation (hypotheses ranked by CAER, seed 004 §8)."""
    return localize(manager, manager.localisation_maps, session_id, body)
