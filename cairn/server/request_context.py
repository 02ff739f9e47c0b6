"""Request ids, one structured log line per request, and the HTTP metrics.

Every response carries ``X-Request-ID``: the client's own when it sent a sane one
(letters, digits and ``._:-``, at most 128 characters), else a fresh one. The id is
in a context variable while the request runs (see :mod:`cairn.server.logs`), so every
log line the request causes carries it.
"""
from __future__ import annotations

import logging
import re
import time
import uuid

from cairn.server.logs import request_id_var, session_id_var
from cairn.server.metrics import Metrics

log = logging.getLogger("cairn.request")

REQUEST_ID_HEADER = b"x-request-id"
_SANE_ID = re.compile(rb"[A-Za-z0-9._:\-]{1,128}")
# Logged and counted for a request whose client went away before any response (nginx's convention)
CLIENT_CLOSED = 499
# Polled endpoints: their request lines go to debug, not info
_QUIET_PATHS = frozenset({"/healthz", "/metrics"})


def request_id_from(headers: list[tuple[bytes, bytes]]) -> str:
    for name, value in headers:
        if name == REQUEST_ID_HEADER and _SANE_ID.fullmatch(value):
            return value.decode()
    return uuid.uuid4().hex


class RequestContext:
    """Outermost ASGI middleware: assign the request id, time the request, log it, count it."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = request_id_from(scope["headers"])
        token = request_id_var.set(request_id)
        session_token = session_id_var.set(None)
        t0 = time.perf_counter()
        status = CLIENT_CLOSED   # until a response starts: what is logged if the app answers no one

        async def send_with_id(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", []), (REQUEST_ID_HEADER, request_id.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except BaseException:
            if status == CLIENT_CLOSED:
                status = 500
            raise
        finally:
            duration_s = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            session_id = (scope.get("path_params") or {}).get("session_id")
            self.metrics.observe_request(scope["method"], route, status, duration_s)
            level = logging.DEBUG if scope["path"] in _QUIET_PATHS else logging.INFO
            log.log(level, "request", extra={
                "method": scope["method"], "path": scope["path"], "route": route, "status": status,
                "duration_ms": round(duration_s * 1000, 2), "session_id": session_id,
                "client": (scope.get("client") or ("?",))[0]})
            session_id_var.reset(session_token)
            request_id_var.reset(token)
