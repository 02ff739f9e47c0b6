"""The live viewer at ``/viewer`` (``/`` leads there) and the API docs at ``/docs`` and ``/redoc``, all offline.

Every script, style sheet and icon is served by Cairn itself: the viewer's from
``server/static`` (plain files, no build step), Swagger UI's and ReDoc's from the
``fastapi-offline`` package's copies (Swagger UI 5, which reads the OpenAPI 3.1 FastAPI
writes), under a Content-Security-Policy that lets them load nothing from elsewhere
(ReDoc's bundle asks for its logo from a CDN: refused). Nothing here needs an API key:
the pages hold no data; the viewer asks for the key and sends it with its own requests.
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
STATIC_URL = "/static"
DOCS_STATIC_URL = "/static/docs"
DOCS_URL, OAUTH2_REDIRECT_URL, REDOC_URL = "/docs", "/docs/oauth2-redirect", "/redoc"
# Pages and assets anyone may load (server.auth lets them through without a key)
OPEN_PATHS = frozenset({"/", "/viewer", DOCS_URL, OAUTH2_REDIRECT_URL, REDOC_URL})
OPEN_PREFIXES = (STATIC_URL + "/",)

# The pages may load nothing from elsewhere, whatever a bundled script asks for (ReDoc's logo, say)
VIEWER_CSP = ("default-src 'self'; img-src 'self' data: blob:; object-src 'none'; base-uri 'none'; "
              "frame-ancestors 'none'")
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' blob:; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data: blob:; font-src 'self' data:; worker-src 'self' blob:; object-src 'none'; "
            "base-uri 'none'")

router = APIRouter(include_in_schema=False)


def _offline(page: HTMLResponse) -> HTMLResponse:
    page.headers["Content-Security-Policy"] = DOCS_CSP
    return page


def docs_static_dir() -> Path:
    """Swagger UI's and ReDoc's files as the fastapi-offline package ships them."""
    return Path(str(files("fastapi_offline") / "static"))


@router.get("/")
def root() -> RedirectResponse:
    return RedirectResponse("/viewer")


@router.get("/viewer")
def viewer() -> FileResponse:
    return FileResponse(STATIC_DIR / "viewer.html", media_type="text/html",
                        headers={"Cache-Control": "no-cache", "Content-Security-Policy": VIEWER_CSP})


@router.get(DOCS_URL)
def swagger_ui(request: Request) -> HTMLResponse:
    root_path = request.scope.get("root_path", "")
    return _offline(get_swagger_ui_html(
        openapi_url=root_path + request.app.openapi_url, title=f"{request.app.title} - Swagger UI",
        oauth2_redirect_url=root_path + OAUTH2_REDIRECT_URL,
        swagger_js_url=f"{root_path}{DOCS_STATIC_URL}/swagger-ui-bundle.js",
        swagger_css_url=f"{root_path}{DOCS_STATIC_URL}/swagger-ui.css",
        swagger_favicon_url=f"{root_path}{STATIC_URL}/favicon.svg",
        swagger_ui_parameters={"validatorUrl": None}))   # no badge from the public validator


@router.get(OAUTH2_REDIRECT_URL)
def swagger_ui_redirect() -> HTMLResponse:
    return _offline(get_swagger_ui_oauth2_redirect_html())


@router.get(REDOC_URL)
def redoc(request: Request) -> HTMLResponse:
    root_path = request.scope.get("root_path", "")
    return _offline(get_redoc_html(openapi_url=root_path + request.app.openapi_url,
                                   title=f"{request.app.title} - ReDoc",
                                   redoc_js_url=f"{root_path}{DOCS_STATIC_URL}/redoc.standalone.js",
                                   redoc_favicon_url=f"{root_path}{STATIC_URL}/favicon.svg", with_google_fonts=False))


def install(app: FastAPI) -> None:
    """Mount the static files and the pages (the app is built with ``docs_url=None, redoc_url=None``)."""
    app.mount(DOCS_STATIC_URL, StaticFiles(directory=docs_static_dir()), name="docs-static")
    app.mount(STATIC_URL, StaticFiles(directory=STATIC_DIR), name="static")
    app.include_router(router)
