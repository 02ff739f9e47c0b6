"""/v1/sessions/{id}/trajectory: the optimised base poses, JSON or TUM."""
from __future__ import annotations

import io
from enum import Enum
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import PlainTextResponse

from cairn.server.deps import ManagerDep
from cairn.server.routes import problem_responses
from cairn.server.schemas import TrajectoryOut, TrajectoryPose

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["products"])


class TrajectoryFormat(str, Enum):
    json = "json"
    tum = "tum"


@router.get("/trajectory", response_model=TrajectoryOut, responses={
    **problem_responses(404), 200: {"content": {"text/plain": {"example": "12.5 1.0 2.0 0 0 0 0.38 0.92\n"}}}})
def get_trajectory(session_id: str, manager: ManagerDep,
                   covariance: Annotated[bool, Query(description="include 3x3 marginals when computed")] = False,
                   format: TrajectoryFormat = TrajectoryFormat.json):
    """One pose per processed scan, in the map frame, from the last published snapshot (never waits)."""
    snap = manager.worker(session_id).published.snapshot
    if format is TrajectoryFormat.tum:
        from cairn.graph.exports import write_tum_trajectory

        out = io.StringIO()
        write_tum_trajectory(out, snap.stamps, snap.poses)
        return PlainTextResponse(out.getvalue())
    covs = snap.covariances if covariance else None
    poses = [TrajectoryPose(stamp=float(t), x=float(p[0]), y=float(p[1]), theta=float(p[2]),
                            covariance=None if covs is None else covs[k].ravel().tolist())
             for k, (t, p) in enumerate(zip(snap.stamps, snap.poses))]
    return TrajectoryOut(session_id=session_id, snapshot_version=snap.version,
                         covariance_available=snap.covariances is not None, poses=poses)
