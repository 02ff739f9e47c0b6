"""The FastAPI app factory. Nothing heavy happens at import; the store and workers start in lifespan."""
from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI

from server import problems
from server.limits import BodySizeLimit
from server.manager import SessionManager
from server.products import MapProducts
from server.routes import batches, health, maps, sessions, trajectory
from server.settings import Settings, get_settings
from server.store import SqliteStore
from server.worker import PipelineFactory, default_pipeline

API_VERSION = "0.1.0"


def create_app(settings: Settings | None = None, pipeline_factory: PipelineFactory = default_pipeline) -> FastAPI:
    """Build the service on ``settings`` (default: ``get_settings()``, i.e. CAIRN_* variables)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        manager = SessionManager(SqliteStore(settings.store_path), pipeline_factory)
        manager.start()
        app.state.manager = manager
        try:
            yield
        finally:
            manager.stop()

    app = FastAPI(
        title="Cairn",
        version=API_VERSION,
        summary="Factor-graph 2D laser SLAM over HTTP: post odometry and scans, get trajectories and maps.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.products = MapProducts()
    problems.install(app)
    app.add_middleware(BodySizeLimit, max_body_bytes=settings.max_body_bytes)
    for module in (sessions, batches, trajectory, maps, health):
        app.include_router(module.router)
    return app
