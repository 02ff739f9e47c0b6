"""/v1/maps: upload a ROS map_server map (PGM + YAML) for localisation sessions, read its description."""
from __future__ import annotations

from fastapi import APIRouter, status

from server.auth import CallerDep
from server.deps import ManagerDep
from server.map_schemas import MapPublic, MapUpload
from server.map_store import get_map, map_from_upload, map_public
from server.routes import problem_responses

router = APIRouter(prefix="/v1/maps", tags=["maps"])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=MapPublic, responses=problem_responses(422))
def upload_map(body: MapUpload, manager: ManagerDep, caller: CallerDep) -> MapPublic:
    """Store a map owned by the caller's key; 422 naming `pgm_base64` or `yaml` when either cannot be read."""
    return map_public(map_from_upload(manager.store, body, caller))


@router.get("/{map_id}", response_model=MapPublic, responses=problem_responses(404))
def read_map(map_id: str, manager: ManagerDep, caller: CallerDep) -> MapPublic:
    """A stored map's size, resolution, origin and source (another key's map is a 404)."""
    return map_public(get_map(manager.store, map_id, caller))
