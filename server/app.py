"""The FastAPI app factory. Nothing heavy happens at import; the store and workers start in lifespan."""
from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI

from server import problems
from server.limits import BodySizeLimit
from server.manager import SessionManager
from server.products import MapProducts
from server.routes import batches, health, lines, maps, sessions, spots, trajectory
from server.settings import Settings, get_settings
from server.store import SqliteStore
from server.worker import PipelineFactory, default_pipeline

API_VERSION = "0.1.0"


def _description(settings: Settings) -> str:
    return (
        "Robots post batches of odometry and laser scans to a session; a per-session worker "
        "turns them into a GTSAM pose graph; GETs read the last published estimate and never wait.\n\n"
        "Errors are RFC 9457 problems (`application/problem+json`) naming each offending field.\n\n"
        "**Limits** (set with `CAIRN_*` variables): "
        f"request body {settings.max_body_bytes} bytes (`MAX_BODY_BYTES`, 413 beyond); "
        f"{settings.max_scans_per_batch} scans (`MAX_SCANS_PER_BATCH`) and "
        f"{settings.max_odometry_per_batch} odometry messages (`MAX_ODOMETRY_PER_BATCH`) per batch; "
        f"{settings.max_beams_per_scan} beams per scan (`MAX_BEAMS_PER_SCAN`); "
        f"flush waits at most {settings.flush_timeout_s} s (`FLUSH_TIMEOUT_S`)."
    )


def create_app(settings: Settings | None = None, pipeline_factory: PipelineFactory = default_pipeline) -> FastAPI:
    """Build the service on ``settings`` (default: ``get_settings()``, i.e. CAIRN_* variables)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if pipeline_factory is default_pipeline:
            import graph.pipeline  # noqa: F401  -- load GTSAM now, not inside the first session's first batch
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
        description=_description(settings),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.products = MapProducts()
    problems.install(app)
    app.add_middleware(BodySizeLimit, max_body_bytes=settings.max_body_bytes)
    for module in (sessions, batches, trajectory, maps, lines, spots, health):
        app.include_router(module.router)
    return app
