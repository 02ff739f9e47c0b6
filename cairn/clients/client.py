"""A synchronous Python client for the Cairn HTTP API (``/v1``), over httpx.

    with CairnClient("http://127.0.0.1:8000") as cairn:
        sid = cairn.create_session("lab", {})["id"]
        cairn.post_batch(sid, "lab-000000", odometry=[...], scans=[...])
        cairn.flush(sid)
        tum = cairn.trajectory(sid, format="tum")

Refusals (4xx) raise :class:`ClientError` carrying the server's problem body.
Requests that are safe to repeat (GET, DELETE, batches — a batch id makes a
batch idempotent —, session creation — sent with an ``Idempotency-Key`` — and
flush) are retried with exponential backoff on connection errors and 5xx
replies, so a client rides through a server restart.
"""
from __future__ import annotations

import logging
import time
import uuid
from typing import Any, Iterable, Mapping

import httpx

from cairn.frontends.errors import CairnError

log = logging.getLogger(__name__)

# Replies worth another try: overload and server-side failures
_RETRY_STATUS = frozenset({429, 500, 502, 503, 504})


class ClientError(CairnError):
    """The server refused a request (4xx) or could not be reached.

    status  : HTTP status, or None when no reply came
    problem : the RFC 9457-style body ``{"type", "title", "status", "detail", "errors"}``
    """

    def __init__(self, message: str, status: int | None = None, problem: Mapping[str, Any] | None = None):
        super().__init__(message)
        self.status = status
        self.problem: dict[str, Any] = dict(problem or {})

    @property
    def errors(self) -> list[dict[str, Any]]:
        """The problem's per-field entries ``[{"field", "reason"}, ...]``."""
        return list(self.problem.get("errors") or [])

    @property
    def fields(self) -> list[str]:
        """The offending fields the server named."""
        return [str(e.get("field")) for e in self.errors if isinstance(e, Mapping)]


class ServerUnavailable(ClientError):
    """No usable reply after every retry (connection refused, timeouts, 5xx)."""


class FlushTimedOut(ClientError):
    """``flush`` waited its whole timeout and measurements are still being processed."""


class CairnClient:
    """One base URL, one connection pool; use as a context manager or call :meth:`close`.

    timeout      : per-request timeout, s (flush extends it by its own wait)
    retries      : further attempts of a safe request after a failure
    backoff_s    : first wait between attempts, s; doubles up to ``max_backoff_s``
    """

    def __init__(self, base_url: str, timeout: float = 30.0, api_key: str | None = None,
                 retries: int = 6, backoff_s: float = 0.25, max_backoff_s: float = 5.0,
                 transport: httpx.BaseTransport | None = None):
        headers = {"Accept": "application/json"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self.base_url = base_url.rstrip("/")
        self.retries, self.backoff_s, self.max_backoff_s = retries, backoff_s, max_backoff_s
        self._http = httpx.Client(base_url=self.base_url, timeout=timeout, headers=headers,
                                  transport=transport)

    # -- lifecycle -------------------------------------------------------------
    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> CairnClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- service ---------------------------------------------------------------
    def health(self) -> dict:
        return self._request("GET", "/healthz").json()

    # -- sessions --------------------------------------------------------------
    def create_session(self, name: str | None = None, config: Mapping[str, Any] | None = None,
                       idempotency_key: str | None = None) -> dict:
        """Create a session; returns its description (``id``, ``name``, ...).

        Every attempt carries one ``Idempotency-Key`` (``idempotency_key``, or a fresh random one), so the
        request is retried like the safe ones: a retry after a lost reply gets the session the first
        attempt made, never a second."""
        body: dict[str, Any] = {}
        if name is not None:
            body["name"] = name
        if config is not None:
            body["config"] = dict(config)
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        return self._request("POST", "/v1/sessions", json=body, headers=headers).json()

    def list_sessions(self) -> list[dict]:
        return self._request("GET", "/v1/sessions").json()["sessions"]

    def get_session(self, session_id: str) -> dict:
        """The session with its status (measurements accepted / processed, keyframes, ...)."""
        return self._request("GET", f"/v1/sessions/{session_id}").json()

    def delete_session(self, session_id: str) -> None:
        self._request("DELETE", f"/v1/sessions/{session_id}")

    # -- measurements ----------------------------------------------------------
    def post_batch(self, session_id: str, batch_id: str, odometry: Iterable[Mapping[str, Any]] = (),
                   scans: Iterable[Mapping[str, Any]] = (), wheels: Iterable[Mapping[str, Any]] = (),
                   imu: Iterable[Mapping[str, Any]] = (), spots: Iterable[Mapping[str, Any]] = ()) -> dict:
        """Send one batch; returns the 202 acknowledgement (``seq``, ``duplicate``, counts).

        ``wheels`` and ``imu`` (raw encoder ticks, yaw rates) replace ``odometry`` in a session
        that sends them; ``spots`` are camera-imaged laser spots ({stamp, laser_id, u, v, range}).
        Retried on failure: the server applies a batch id once however often it arrives.
        """
        body = {"batch_id": batch_id, "odometry": list(odometry), "scans": list(scans)}
        for name, stream in (("wheels", list(wheels)), ("imu", list(imu)), ("spots", list(spots))):
            if stream:
                body[name] = stream
        return self._request("POST", f"/v1/sessions/{session_id}/batches", json=body).json()

    def flush(self, session_id: str, timeout_s: float = 60.0) -> dict:
        """Wait up to ``timeout_s`` until every accepted measurement is processed.

        Returns ``{"processed_seq", "status"}``; raises :class:`FlushTimedOut` if still busy.
        """
        read_s = self._http.timeout.read
        try:
            reply = self._request("POST", f"/v1/sessions/{session_id}/flush", params={"timeout_s": timeout_s},
                                  timeout=None if read_s is None else timeout_s + read_s,
                                  retry_status=_RETRY_STATUS - {504})
        except ClientError as e:
            if e.status == 504:
                raise FlushTimedOut(str(e), status=e.status, problem=e.problem) from None
            raise
        return reply.json()

    # -- products --------------------------------------------------------------
    def trajectory(self, session_id: str, format: str = "json", covariance: bool = False) -> dict | str:
        """Optimised poses: JSON (``{"poses": [{stamp, x, y, theta}, ...]}``) or TUM text."""
        if format not in ("json", "tum"):
            raise ValueError(f"format must be 'json' or 'tum', got {format!r}")
        params: dict[str, Any] = {}
        if format == "tum":
            params["format"] = "tum"
        if covariance:
            params["covariance"] = "true"
        reply = self._request("GET", f"/v1/sessions/{session_id}/trajectory", params=params)
        return reply.text if format == "tum" else reply.json()

    def map_png(self, session_id: str, resolution: float | None = None) -> bytes:
        """Occupancy grid as PNG bytes; ``resolution`` in m/cell (server default 0.05)."""
        params = {} if resolution is None else {"resolution": resolution}
        return self._request("GET", f"/v1/sessions/{session_id}/map.png", params=params).content

    def map_pgm(self, session_id: str, resolution: float | None = None) -> bytes:
        params = {} if resolution is None else {"resolution": resolution}
        return self._request("GET", f"/v1/sessions/{session_id}/map.pgm", params=params).content

    def map_yaml(self, session_id: str, resolution: float | None = None) -> str:
        params = {} if resolution is None else {"resolution": resolution}
        return self._request("GET", f"/v1/sessions/{session_id}/map.yaml", params=params).text

    def spots(self, session_id: str) -> dict:
        """Processed camera spots, triangulated into the map frame: ``{"seq", "spots": [...]}``."""
        return self._request("GET", f"/v1/sessions/{session_id}/spots").json()

    def graph_g2o(self, session_id: str) -> str:
        """The keyframe pose graph as g2o text (stamps, edge kinds and kernels in ``# CAIRN_*`` comments)."""
        return self._request("GET", f"/v1/sessions/{session_id}/graph.g2o").text

    def lines_geojson(self, session_id: str) -> bytes:
        """The line landmarks as a GeoJSON FeatureCollection (UTF-8), map frame, m."""
        return self._request("GET", f"/v1/sessions/{session_id}/lines").content

    # -- transport -------------------------------------------------------------
    def _request(self, method: str, path: str, idempotent: bool = True,
                 retry_status: frozenset[int] = _RETRY_STATUS, **kwargs) -> httpx.Response:
        """Send, retrying safe requests on connection errors and 5xx; raise on refusals."""
        attempts = 1 + max(self.retries, 0)
        wait_s = self.backoff_s
        for attempt in range(1, attempts + 1):
            last = attempt == attempts
            try:
                reply = self._http.request(method, path, **kwargs)
            except httpx.TransportError as e:
                # A refused connection never reached the server: safe to retry any request
                if last or not (idempotent or isinstance(e, httpx.ConnectError)):
                    raise ServerUnavailable(f"{method} {path}: {type(e).__name__}: {e}") from e
                log.info("%s %s failed (%s), retry %d in %.2f s", method, path, e, attempt, wait_s)
            else:
                if reply.status_code < 400:
                    return reply
                if reply.status_code not in retry_status or not idempotent or last:
                    raise _error_from(method, path, reply)
                wait_s = max(wait_s, _retry_after_s(reply))
                log.info("%s %s -> %d, retry %d in %.2f s", method, path, reply.status_code, attempt, wait_s)
            time.sleep(wait_s)
            wait_s = min(wait_s * 2, self.max_backoff_s)
        raise AssertionError("unreachable")


def _error_from(method: str, path: str, reply: httpx.Response) -> ClientError:
    try:
        problem = reply.json()
        if not isinstance(problem, dict):
            problem = {"detail": problem}
    except ValueError:
        problem = {"title": reply.reason_phrase, "detail": reply.text[:500]}
    problem.setdefault("status", reply.status_code)
    title = problem.get("title") or reply.reason_phrase
    detail = problem.get("detail")
    fields = "; ".join(f"{e.get('field')}: {e.get('reason')}" for e in problem.get("errors") or []
                       if isinstance(e, dict))
    message = f"{method} {path} -> {reply.status_code} {title}"
    if detail:
        message += f": {detail}"
    if fields:
        message += f" [{fields}]"
    cls = ServerUnavailable if reply.status_code >= 500 else ClientError
    return cls(message, status=reply.status_code, problem=problem)


def _retry_after_s(reply: httpx.Response) -> float:
    try:
        return min(float(reply.headers.get("Retry-After", 0.0)), 30.0)
    except ValueError:
        return 0.0
