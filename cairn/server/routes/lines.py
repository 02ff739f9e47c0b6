"""/v1/sessions/{id}/lines: the wall landmarks of the last published snapshot as GeoJSON."""
from __future__ import annotations

from fastapi import APIRouter, Response

from cairn.server.deps import ManagerDep, ProductsDep
from cairn.server.products import GEOJSON_MEDIA_TYPE
from cairn.server.routes import get_and_head, problem_responses

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["products"])


@get_and_head(router, "/lines", response_class=Response, responses={
    **problem_responses(404), 200: {"content": {GEOJSON_MEDIA_TYPE: {}}}})
def get_lines(session_id: str, manager: ManagerDep, products: ProductsDep) -> Response:
    """Line landmarks: a FeatureCollection of LineStrings in the map frame (m), with id, rho (m),
    alpha (rad), endpoints, observations and the (rho, alpha) covariance of each."""
    published = manager.worker(session_id).published
    return Response(products.lines_geojson(session_id, published), media_type=GEOJSON_MEDIA_TYPE)
