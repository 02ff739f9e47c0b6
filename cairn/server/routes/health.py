"""/healthz: the process is up and its store answers."""
from __future__ import annotations

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from cairn.server.deps import ManagerDep

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
    sessions: int
    kernels: str = Field(description="`ready`, or `loading` while the service warms up at start-up: the "
                                     "compiled kernels load and one small simulated session is mapped "
                                     "(sessions wait for it; the first start after an install compiles "
                                     "for about a minute)")


@router.get("/healthz", response_model=Health)
def healthz(request: Request, manager: ManagerDep) -> Health:
    loaded = getattr(request.app.state, "kernels_loaded", None)
    return Health(status="ok", sessions=len(manager.list()),
                  kernels="loading" if loaded is not None and not loaded.is_set() else "ready")
