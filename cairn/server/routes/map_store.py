"""/v1/maps: upload a ROS map_server map (PGM + YAML) for localisation sessions, read its description."""
from __future__ import annotations

import anyio
from fastapi import APIRouter, Request, status

from cairn.server.auth import CallerDep
from cairn.server.bodies import json_body, read_json
from cairn.server.deps import ManagerDep
from cairn.server.map_schemas import MapPublic, MapUpload
from cairn.server.map_store import get_map, map_from_upload, map_public
from cairn.server.routes import problem_responses

router = APIRouter(prefix="/v1/maps", tags=["maps"])

# Models whose schemas the app adds to OpenAPI (the body is parsed by hand, see server.bodies)
OPENAPI_BODIES = (MapUpload,)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=MapPublic,
             responses=problem_responses(415, 422, 503, 507), openapi_extra=json_body(MapUpload))
async def upload_map(request: Request, manager: ManagerDep, caller: CallerDep) -> MapPublic:
    """Store a map (body: MapUpload) owned by the caller's key; 422 naming `pgm_base64`, `yaml` or the YAML
    field (`yaml.resolution`, `yaml.origin`, ...) when either cannot be read or is out of bounds."""
    body = await read_json(request, MapUpload)
    # decoding and checking a map of a few megabytes is CPU: on a worker thread
    return await anyio.to_thread.run_sync(lambda: map_public(map_from_upload(manager.store, body, caller)))


@router.get("/{map_id}", response_model=MapPublic, responses=problem_responses(404))
def read_map(map_id: str, manager: ManagerDep, caller: CallerDep) -> MapPublic:
    """A stored map's size, resolution, origin and source (another key's map is a 404)."""
    return map_public(get_map(manager.store, map_id, caller))
