"""/v1/sessions/{id}/map.png|pgm|yaml and graph.g2o, rendered from the last published snapshot."""
from __future__ import annotations

from typing import Annotated

import anyio
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import PlainTextResponse

from cairn.graph.config import MapConfig, SessionConfig
from cairn.server.deps import ManagerDep, ProductsDep
from cairn.server.products import MEDIA_TYPES, MapFormat, MapOverlay
from cairn.server.routes import get_and_head, problem_responses

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["products"])

Resolution = Annotated[float | None, Query(gt=0.005, le=2.0, description="m/cell; default: the session's map.resolution_m")]


Overlay = Annotated[MapOverlay | None, Query(description="draw over the grid: `lines`, the wall landmarks in red")]


async def _map(request: Request, session_id: str, manager, products, resolution: float | None, fmt: MapFormat,
               overlay: MapOverlay | None = None) -> Response:
    # Rendering is CPU work: on the render pool, at most CAIRN_RENDER_CONCURRENCY at once
    return await anyio.to_thread.run_sync(_render_map, session_id, manager, products, resolution, fmt, overlay,
                                          limiter=request.app.state.render_limiter)


def _render_map(session_id: str, manager, products, resolution: float | None, fmt: MapFormat,
                overlay: MapOverlay | None) -> Response:
    worker = manager.worker(session_id)
    cfg: MapConfig = SessionConfig.model_validate(manager.get(session_id).config).map
    product = products.render(session_id, worker.published, cfg, resolution or cfg.resolution_m, fmt, overlay)
    return Response(product.body, media_type=MEDIA_TYPES[fmt], headers=product.headers())


@get_and_head(router, "/map.png", response_class=Response, responses={
    **problem_responses(404, 422), 200: {"content": {"image/png": {}}}})
async def get_map_png(request: Request, session_id: str, manager: ManagerDep, products: ProductsDep,
                      resolution: Resolution = None, overlay: Overlay = None):
    """Occupancy grid: free light, occupied dark, unknown grey; RGB with an overlay.
    Origin and resolution in X-Map-* headers."""
    return await _map(request, session_id, manager, products, resolution, MapFormat.png, overlay)


@get_and_head(router, "/map.pgm", response_class=Response, responses={
    **problem_responses(404, 422), 200: {"content": {"image/x-portable-graymap": {}}}})
async def get_map_pgm(request: Request, session_id: str, manager: ManagerDep, products: ProductsDep,
                      resolution: Resolution = None):
    """The ROS map_server image (pair it with map.yaml)."""
    return await _map(request, session_id, manager, products, resolution, MapFormat.pgm)


@get_and_head(router, "/map.yaml", response_class=Response, responses={
    **problem_responses(404, 422), 200: {"content": {"application/yaml": {}}}})
async def get_map_yaml(request: Request, session_id: str, manager: ManagerDep, products: ProductsDep,
                      resolution: Resolution = None):
    """The ROS map_server metadata; ``image: map.pgm``."""
    return await _map(request, session_id, manager, products, resolution, MapFormat.yaml)


@router.get("/graph.g2o", response_class=PlainTextResponse, responses={
    **problem_responses(404), 200: {"content": {"text/plain": {}}}})
def get_graph_g2o(session_id: str, manager: ManagerDep) -> PlainTextResponse:
    """The keyframe pose graph: VERTEX_SE2 and EDGE_SE2 with information matrices; comment lines give each
    keyframe's stamp (`# CAIRN_STAMP`), each edge's kind and robust kernel (`# CAIRN_EDGE`, `# CAIRN_KERNEL`)."""
    from cairn.server.graph_file import annotated_g2o

    published = manager.worker(session_id).published
    cfg = SessionConfig.model_validate(manager.get(session_id).config)
    status = published.pipeline_status
    return PlainTextResponse(annotated_g2o(published.snapshot, cfg.loop_closure.cauchy_scale,
                                           line_factors=int((status.get("lines") or {}).get("factors", 0)),
                                           spot_factors=int((status.get("spots") or {}).get("factors", 0))))
