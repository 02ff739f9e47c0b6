"""Refuse request bodies over ``Settings.max_body_bytes`` before the app reads them.

Pure ASGI middleware: a declared Content-Length over the limit is refused at
once; otherwise the body is read (counting bytes, so a chunked upload cannot
sneak past) and replayed to the app only if it stayed within the limit.
"""
from __future__ import annotations

from server.errors import FieldError
from server.problems import problem_response


class BodySizeLimit:
    def __init__(self, app, max_body_bytes: int):
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            await self._refuse(scope, receive, send, f"Content-Length {int(declared)} bytes")
            return
        messages, size = [], 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break  # client went away; let the app see it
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
