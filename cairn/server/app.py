"""The FastAPI app factory. Nothing heavy happens at import; the store and workers start in lifespan."""
from __future__ import annotations

import logging
import threading
from contextlib import asynccontextmanager

import anyio
from fastapi import FastAPI

from cairn.server import auth, problems
from cairn.server.bodies import document_bodies
from cairn.server.concurrency import RequestLimit
from cairn.server.limits import BodySizeLimit
from cairn.server.localize_limits import GlobalLocalizeSlots
from cairn.server.manager import SessionManager
from cairn.server.metrics import Metrics
from cairn.server.products import MapProducts
from cairn.server.request_context import RequestContext
from cairn.server.routes import batches, events, health, lines, localize, map_store, maps, metrics, sessions, spots, trajectory
from cairn.server.routes import viewer
from cairn.server.routes import problem_responses
from cairn.server.settings import Settings, get_settings
from cairn.server.store import SqliteStore, StoreError
from cairn.server.worker import PipelineFactory, default_pipeline

API_VERSION = "0.1.0"

log = logging.getLogger("cairn.server")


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
        f"flush waits at most {settings.flush_timeout_s} s (`FLUSH_TIMEOUT_S`); "
        f"{settings.max_sessions_per_key} live sessions per API key (`MAX_SESSIONS_PER_KEY`, 422 beyond); "
        f"{settings.max_sessions} live sessions in all (`MAX_SESSIONS`, 503 beyond); "
        f"{settings.max_pending_batches} unprocessed batches per session (`MAX_PENDING_BATCHES`, "
        "429 with Retry-After beyond); "
        f"{settings.limit_concurrency} requests in flight (`LIMIT_CONCURRENCY`, 503 beyond); a request head "
        f"must arrive within {settings.request_head_timeout_s} s (`REQUEST_HEAD_TIMEOUT_S`); "
        f"global localisation: about {settings.max_global_localize_rays:.3g} map-scan rays "
        f"(`MAX_GLOBAL_LOCALIZE_RAYS`, 422 beyond), {settings.global_localize_concurrency} at once "
        "(`GLOBAL_LOCALIZE_CONCURRENCY`, 503 beyond). Bodies are JSON (`Content-Type: application/json`, "
        "415 otherwise).\n\n"
        + ("**Auth**: every `/v1` request needs `Authorization: Bearer <key>` (401 without or with an unknown "
           "key); a session belongs to the key that created it, and another key's session is a 404."
           if settings.auth_enabled else "**Auth**: open mode (no API keys configured).")
    )


def _warmed(factory: PipelineFactory, loaded: threading.Event) -> PipelineFactory:
    """``factory`` once the process is warmed up (graph.warmup: GTSAM and the compiled kernels
    loaded, one small simulated session mapped): a thread does it at start-up (a minute of
    compiling on the first start after an install, about a second later on), so the service
    answers at once and no session's first scans wait for a compiler or pay for paging in the
    libraries' code. ``loaded`` is set once it is done."""

    def load() -> None:
        try:
            import cairn.graph.pipeline  # noqa: F401  -- GTSAM
            from cairn.graph.warmup import warm_up
            warm_up()
        except Exception:   # each kernel then compiles on its first call instead
            log.exception("warming up (the compiled kernels, a simulated session) failed")
        finally:
            loaded.set()

    threading.Thread(target=load, name="cairn-kernels", daemon=True).start()

    def when_loaded(config):
        loaded.wait()
        return factory(config)

    return when_loaded


def create_app(settings: Settings | None = None, pipeline_factory: PipelineFactory = default_pipeline) -> FastAPI:
    """Build the service on ``settings`` (default: ``get_settings()``, i.e. CAIRN_* variables)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if pipeline_factory is default_pipeline:
            app.state.kernels_loaded = threading.Event()     # /healthz says "loading" until then
            factory = _warmed(pipeline_factory, app.state.kernels_loaded)
        else:
            factory = pipeline_factory
        try:
            store = SqliteStore(settings.store_path, max_bytes=settings.max_store_bytes)
        except StoreError as exc:   # a damaged store: stop here rather than start without its sessions
            log.critical("refusing to start: %s", exc)
            raise
        manager = SessionManager(store, factory, max_sessions_per_key=settings.max_sessions_per_key,
                                 max_sessions=settings.max_sessions, max_pending_batches=settings.max_pending_batches,
                                 metrics=app.state.metrics, compute_slots=settings.compute_concurrency)
        manager.start()
        app.state.manager = manager
        # Thread pools of their own: renders (CPU) and flush waits cannot take the batch POSTs' threads
        app.state.render_limiter = anyio.CapacityLimiter(settings.render_concurrency)
        app.state.flush_limiter = anyio.CapacityLimiter(settings.flush_concurrency)
        # global localisation: seconds of CPU each, a few at once, refused beyond (server.localize_limits)
        app.state.global_localize_slots = GlobalLocalizeSlots(settings.global_localize_concurrency)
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
        docs_url=None, redoc_url=None,   # served from local files by server.routes.viewer
    )
    app.state.settings = settings
    app.state.products = MapProducts()
    app.state.metrics = Metrics()
    problems.install(app)
    # Outermost last: request id and logging, the requests in flight, auth (before any body is read), body limits
    app.add_middleware(BodySizeLimit, max_body_bytes=settings.max_body_bytes, body_timeout_s=settings.body_timeout_s)
    app.add_middleware(auth.ApiKeyAuth, key_hashes=settings.api_key_hashes)
    app.add_middleware(RequestLimit, limit=settings.limit_concurrency)
    app.add_middleware(RequestContext, metrics=app.state.metrics)
    guarded = {"dependencies": auth.route_dependencies(settings.auth_enabled),
               "responses": problem_responses(400, *((401,) if settings.auth_enabled else ()), 422)}
    for module in (sessions, batches, trajectory, maps, lines, spots, events, map_store, localize, health):
        app.include_router(module.router, **({} if module is health else guarded))
    app.include_router(metrics.router)
    viewer.install(app)
    document_bodies(app, *batches.OPENAPI_BODIES, *sessions.OPENAPI_BODIES, *map_store.OPENAPI_BODIES,
                    *localize.OPENAPI_BODIES)
    return app
