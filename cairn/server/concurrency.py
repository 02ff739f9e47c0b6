"""Requests in flight at once: beyond ``Settings.limit_concurrency``, a 503 problem with Retry-After.

uvicorn's own ``limit_concurrency`` counts open connections too, so idle sockets
would take the places of requests (see :mod:`cairn.server.connections`); this counts only
requests, from the moment their head arrived until their response is sent.
"""
from __future__ import annotations

from cairn.server.errors import FieldError
from cairn.server.problems import problem_response

RETRY_AFTER_S = 1


class RequestLimit:
    """Pure ASGI middleware; the event loop is single-threaded, so a plain counter suffices."""

    def __init__(self, app, limit: int):
        self.app = app
        self.limit = limit
        self.in_flight = 0

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.limit:
            response = problem_response(
                503, "Too many requests in flight",
                f"the service is answering {self.in_flight} requests, the most it takes at once "
                "(CAIRN_LIMIT_CONCURRENCY); retry after Retry-After seconds", "over-capacity",
                [FieldError("request", f"over {self.limit} requests in flight")],
                headers={"Retry-After": str(RETRY_AFTER_S)})
            await response(scope, receive, send)
            return
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1
