"""Connections: a request head must arrive in time, and silent sockets are not requests.

uvicorn arms its keep-alive timeout only after a response, so a socket that connects
and sends nothing, or a request head a byte at a time, is held for ever; and its
``limit_concurrency`` counts open connections as well as requests, so a few hundred
silent sockets take every place and ``/healthz`` answers 503 (no key needed).

:func:`guarded_h11` gives uvicorn an HTTP protocol (its h11 one, extended) that

- closes a connection whose request head is not complete ``head_timeout_s`` after the
  connection opened, or after the first byte of a later request on it (between
  requests, uvicorn's keep-alive timeout applies as before);
- holds at most ``max_connections`` sockets: one more closes the connection that has
  waited longest for a request head, or, if every one is busy with a request, the newcomer.

The service then runs uvicorn without ``limit_concurrency`` and bounds the requests
in flight itself (:class:`cairn.server.concurrency.RequestLimit`), so only requests count.
"""
from __future__ import annotations

import asyncio
import logging
import time

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger(__name__)


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a request-head deadline and a connection cap (class attributes set by
    :func:`guarded_h11`)."""

    head_timeout_s: float = 5.0
    max_connections: int = 1024

    _head_timer: asyncio.TimerHandle | None = None
    _idle_since: float = 0.0    # monotonic time it began waiting for a request head (or inf while busy)

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._idle_since = time.monotonic()
        self._arm_head_timer()
        if len(self.connections) > self.max_connections:
            self._make_room()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.transport.is_closing():
            return
        if self.conn.their_state is h11.IDLE:
            self._idle_since = min(self._idle_since, time.monotonic())
            if self._head_timer is None:      # the first byte of a request after a response
                self._arm_head_timer()
        else:                                 # a whole request head arrived: the app has it now
            self._idle_since = float("inf")
            self._disarm_head_timer()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and self.conn.their_state is h11.IDLE:
            # waiting for the next request: uvicorn's keep-alive timer runs until its first byte
            self._idle_since = time.monotonic()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_timer()
        super().connection_lost(exc)

    # -- helpers ----------------------------------------------------------------
    def _arm_head_timer(self) -> None:
        self._disarm_head_timer()
        self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_timed_out)

    def _disarm_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            log.debug("closing a connection from %s: no request head within %s s", self.client, self.head_timeout_s)
            self.transport.close()

    def _make_room(self) -> None:
        """Over the cap: close the connection waiting longest for a head (busy ones are left alone)."""
        waiting = [c for c in self.connections
                   if isinstance(c, GuardedH11Protocol) and c._idle_since != float("inf")
                   and not c.transport.is_closing()]
        victim = min(waiting, key=lambda c: c._idle_since, default=self)
        log.warning("%d connections, the most allowed (CAIRN_MAX_CONNECTIONS): closing %s",
                    len(self.connections) - 1, "the longest idle one" if victim is not self else "the new one")
        victim.transport.close()


def guarded_h11(head_timeout_s: float, max_connections: int) -> type[GuardedH11Protocol]:
    """The protocol class to hand uvicorn (``http=``), with these limits."""
    return type("CairnH11Protocol", (GuardedH11Protocol,),
                {"head_timeout_s": float(head_timeout_s), "max_connections": int(max_connections)})
