"""/v1/sessions/{id}/spots: the camera spots of the last published snapshot, triangulated, map frame."""
from __future__ import annotations

from fastapi import APIRouter

from cairn.server.deps import ManagerDep
from cairn.server.routes import problem_responses
from cairn.server.schemas import SpotOut, SpotsOut

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["products"])


@router.get("/spots", response_model=SpotsOut, responses=problem_responses(404))
def get_spots(session_id: str, manager: ManagerDep) -> SpotsOut:
    """Each processed spot: where the camera and laser put it (map frame, at the current trajectory
    estimate), its covariance from pixel and range noise, and the wall it was put on."""
    published = manager.worker(session_id).published
    return SpotsOut(session_id=session_id, seq=published.seq,
                    spots=[SpotOut(**s) for s in published.snapshot.spots])
