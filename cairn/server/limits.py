"""Refuse request bodies over ``Settings.max_body_bytes``, or slower than ``body_timeout_s``, before the app reads them.

Pure ASGI middleware: a declared Content-Length over the limit is refused at
once; otherwise the body is read (counting bytes, so a chunked upload cannot
sneak past) and replayed to the app only if it stayed within the limit and
arrived in time. Reading waits on the event loop, never on a thread, so a slow
uploader costs a coroutine and a buffer of at most the limit; the timeout bounds
how long it may hold them (a slow-body attack, slowloris style, gets a 408).
"""
from __future__ import annotations

import time

import anyio

from cairn.server.errors import FieldError
from cairn.server.problems import problem_response


class BodySizeLimit:
    def __init__(self, app, max_body_bytes: int, body_timeout_s: float = 60.0):
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            await self._refuse(scope, receive, send, f"Content-Length {int(declared)} bytes")
            return
        messages, size = [], 0
        deadline = time.monotonic() + self.body_timeout_s
        while True:
            message = None
            with anyio.move_on_after(max(deadline - time.monotonic(), 0.0)):
                message = await receive()
            if message is None:
                await self._too_slow(scope, receive, send, size)
                return
            if message["type"] != "http.request":
                return  # the client went away mid-body: no one to answer, nothing to do (logged as 499)
            messages.append(message)
            size += len(message.get("body", b""))
            if size > self.max_body_bytes:
                await self._refuse(scope, receive, send, f"more than {self.max_body_bytes} bytes streamed")
                return
            if not message.get("more_body", False):
                break

        async def replay():
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, scope, receive, send, what: str):
        response = problem_response(
            413, "Request body too large",
            f"{what}; the limit is {self.max_body_bytes} bytes (CAIRN_MAX_BODY_BYTES)",
            "body-too-large", [FieldError("body", f"over {self.max_body_bytes} bytes")],
            headers={"Connection": "close"},
        )
        await response(scope, receive, send)

    async def _too_slow(self, scope, receive, send, received: int):
        response = problem_response(
            408, "Request body too slow",
            f"{received} bytes of the body arrived in {self.body_timeout_s} s, the longest a body may take "
            "(CAIRN_BODY_TIMEOUT_S)", "body-timeout", [FieldError("body", "not received in time")],
            headers={"Connection": "close"},
        )
        await response(scope, receive, send)
