"""/healthz: the process is up and its store answers."""
from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from server.deps import ManagerDep

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
    sessions: int


@router.get("/healthz", response_model=Health)
def healthz(manager: ManagerDep) -> Health:
    return Health(status="ok", sessions=len(manager.list()))
