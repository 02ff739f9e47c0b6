"""The one place errors become HTTP: RFC 9457 problem bodies with the offending fields.

Body shape: ``{"type", "title", "status", "detail", "errors": [{"field", "reason"}]}``,
media type ``application/problem+json``. Field paths read like code:
``scans[3].ranges[17]``.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from cairn.frontends.errors import CairnError
from cairn.server.errors import BodyNotJson, FieldError, ServiceError

log = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"
MAX_FIELD_ERRORS = 100  # a million bad beams should not become a million-line reply
_LOCATION_ROOTS = {"body", "query", "path", "header", "cookie"}


def problem_response(status: int, title: str, detail: str, slug: str,
                     errors: Sequence[FieldError] = (), headers: dict | None = None) -> JSONResponse:
    """A problem reply; ``slug`` names the problem type (``/problems/<slug>``)."""
    shown = list(errors)[:MAX_FIELD_ERRORS]
    if len(errors) > MAX_FIELD_ERRORS:
        detail = f"{detail} (first {MAX_FIELD_ERRORS} of {len(errors)} errors shown)"
    body = {
        "type": f"/problems/{slug}", "title": title, "status": status, "detail": detail,
        "errors": [{"field": e.field, "reason": e.reason} for e in shown],
    }
    return JSONResponse(body, status_code=status, media_type=PROBLEM_MEDIA_TYPE, headers=headers)


def field_path(loc: Sequence[str | int]) -> str:
    """('body', 'scans', 3, 'ranges', 17) -> 'scans[3].ranges[17]'."""
    parts = list(loc)
    if parts and parts[0] in _LOCATION_ROOTS:
        parts = parts[1:]
    path = ""
    for p in parts:
        if isinstance(p, int):
            path += f"[{p}]"
        else:
            path += f".{p}" if path else str(p)
    return path or "body"


def _validation_reason(error: dict) -> str:
    reason = error.get("msg", "invalid")
    if reason.startswith("Value error, "):
        reason = reason[len("Value error, "):]
    if error.get("type") in ("missing", "json_invalid"):
        return reason
    value = error.get("input")
    if isinstance(value, (int, float, str, bool)) or value is None:
        text = repr(value)
        if len(text) <= 40:
            reason = f"{reason}, got {text}"
    return reason


async def _on_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    undecodable = [e for e in exc.errors() if e.get("type") == "json_invalid"]
    if undecodable:   # FastAPI's own body parsing: say what server.bodies says
        reason = (undecodable[0].get("ctx") or {}).get("error", "JSON decode error")
        return problem_response(400, BodyNotJson.title, f"body is not JSON: {reason}", BodyNotJson.slug,
                                [FieldError("body", f"not JSON: {reason}")])
    errors = [FieldError(field_path(e.get("loc", ())), _validation_reason(e)) for e in exc.errors()]
    return problem_response(422, "Invalid request", "the request does not match the schema",
                            "validation-error", errors)


async def _on_service_error(request: Request, exc: ServiceError) -> JSONResponse:
    return problem_response(exc.status, exc.title, exc.detail, exc.slug, exc.errors,
                            headers=getattr(exc, "headers", None) or None)


async def _on_cairn_error(request: Request, exc: CairnError) -> JSONResponse:
    # A core error reaching a route is a bad request the core refused, e.g. a frontend precondition.
    return problem_response(400, "Refused by the core", str(exc), type(exc).__name__.lower())


async def _on_http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    title = {404: "Not found", 405: "Method not allowed"}.get(exc.status_code, "HTTP error")
    return problem_response(exc.status_code, title, str(exc.detail), f"http-{exc.status_code}",
                            headers=getattr(exc, "headers", None))


class CatchAll:
    """ASGI middleware: an unexpected exception becomes a 500 problem, and the connection stays usable.

    (Starlette's own ``Exception`` handler re-raises after replying, which drops the connection.)
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message):
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:
            log.exception("unhandled error on %s %s", scope.get("method"), scope.get("path"))
            if started:
                raise
            response = problem_response(500, "Internal error", f"{type(exc).__name__}: {exc}", "internal-error")
            await response(scope, receive, send)


def install(app: FastAPI) -> None:
    """Register every handler on ``app``."""
    app.add_exception_handler(RequestValidationError, _on_validation_error)
    app.add_exception_handler(ServiceError, _on_service_error)
    app.add_exception_handler(CairnError, _on_cairn_error)
    app.add_exception_handler(StarletteHTTPException, _on_http_error)
    app.add_middleware(CatchAll)
