"""API keys: who is calling, and which sessions they may see.

Keys come from ``CAIRN_API_KEYS``; the service keeps only their SHA-256 (the
store records a session's owner as that hash, never the key). Two layers:

- :class:`ApiKeyAuth`, ASGI middleware outside everything that reads a body:
  a request without a known ``Authorization: Bearer <key>`` is refused with 401
  before its body is read; a known key's hash is put in ``scope["state"]["owner"]``.
- :func:`authorize_session`, a route dependency: a session of another key is
  reported exactly as an unknown one (404, same body), so ids cannot be probed.

With no key configured the service is in open mode (local use): no checks, owner None.
"""
from __future__ import annotations

import hmac
from collections.abc import Iterable
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import HTTPBearer

from cairn.server.errors import Unauthorized, UnknownSession
from cairn.server.problems import problem_response
from cairn.server.routes import viewer
from cairn.server.settings import hash_api_key

# Paths anyone may ask: liveness, metrics (totals only), the API description, the viewer's page and assets
OPEN_PATHS = frozenset({"/healthz", "/metrics", "/openapi.json"}) | viewer.OPEN_PATHS


def is_open(path: str) -> bool:
    return path in OPEN_PATHS or path.startswith(viewer.OPEN_PREFIXES)


def match_key(key_hashes: Iterable[str], presented: str) -> str | None:
    """The stored hash equal to the presented key's, compared in constant time against every one."""
    digest = hash_api_key(presented)
    found = None
    for stored in key_hashes:
        if hmac.compare_digest(stored, digest):
            found = stored
    return found


def bearer_token(headers: list[tuple[bytes, bytes]]) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, or None."""
    for name, value in headers:
        if name == b"authorization":
            scheme, _, token = value.decode("latin-1").strip().partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
            return None
    return None


class ApiKeyAuth:
    """Refuse unauthenticated requests (401 problem + WWW-Authenticate) before anything reads them."""

    def __init__(self, app, key_hashes: tuple[str, ...]):
        self.app = app
        self.key_hashes = key_hashes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        state = scope.setdefault("state", {})
        state["owner"] = None
        if self.key_hashes and not is_open(scope["path"]):
            token = bearer_token(scope["headers"])
            owner = match_key(self.key_hashes, token) if token is not None else None
            if owner is None:
                error = (Unauthorized("an API key is required: send Authorization: Bearer <key>", False)
                         if token is None else Unauthorized("the API key is not valid", True))
                response = problem_response(error.status, error.title, error.detail, error.slug,
                                            headers=error.headers)
                await response(scope, receive, send)
                return
            state["owner"] = owner
        await self.app(scope, receive, send)


async def get_caller(request: Request) -> str | None:
    """The hashed key of the caller; None in open mode."""
    return getattr(request.state, "owner", None)


CallerDep = Annotated[str | None, Depends(get_caller)]


async def authorize_session(request: Request) -> None:
    """A route with ``{session_id}`` answers only for the caller's sessions: others are 404, as unknown ids."""
    owner = getattr(request.state, "owner", None)
    session_id = request.path_params.get("session_id")
    if owner is None or session_id is None:
        return
    if not request.app.state.manager.owned_by(session_id, owner):
        raise UnknownSession(session_id)


_bearer = HTTPBearer(auto_error=False, description="an API key from CAIRN_API_KEYS")


def route_dependencies(auth_enabled: bool) -> list:
    """Dependencies of every /v1 router: the session check, and the Bearer scheme in OpenAPI when keys are on."""
    return [Depends(authorize_session)] + ([Security(_bearer)] if auth_enabled else [])
