"""/v1/sessions/{id}/localize: place one scan in a localisation session's map."""
from __future__ import annotations

import anyio
from fastapi import APIRouter, Request

from cairn.server.bodies import json_body, read_json
from cairn.server.deps import ManagerDep, SettingsDep
from cairn.server.map_schemas import LocalizeIn, LocalizeOut
from cairn.server.map_store import localize
from cairn.server.routes import problem_responses

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["localisation"])

# Models whose schemas the app adds to OpenAPI (the body is parsed by hand, see server.bodies)
OPENAPI_BODIES = (LocalizeIn,)


@router.post("/localize", response_model=LocalizeOut, responses=problem_responses(404, 413, 415, 422, 503),
             openapi_extra=json_body(LocalizeIn))
async def localize_scan(request: Request, session_id: str, manager: ManagerDep, settings: SettingsDep) -> LocalizeOut:
    """Corrected base pose, covariance and match quality of a scan (body: LocalizeIn) from a pose hypothesis;
    without one, global localisation (hypotheses ranked by CAER, seed 004 §8): its estimated cost is bounded
    (CAIRN_MAX_GLOBAL_LOCALIZE_RAYS, 422 beyond) and CAIRN_GLOBAL_LOCALIZE_CONCURRENCY run at once (503 beyond)."""
    body = await read_json(request, LocalizeIn)
    return await anyio.to_thread.run_sync(localize, manager, manager.localisation_maps, session_id, body, settings,
                                          request.app.state.global_localize_slots)
