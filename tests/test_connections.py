"""Silent and slow connections against the real server: closed in time, and never counted as requests."""
from __future__ import annotations

import selectors
import socket
import time

import httpx
import pytest
from conftest import LiveServer

HEAD_TIMEOUT_S = 5.0      # the default CAIRN_REQUEST_HEAD_TIMEOUT_S
SLACK_S = 2.5
IDLE_SOCKETS = 256        # as many as the default CAIRN_LIMIT_CONCURRENCY


def open_sockets(server: LiveServer, n: int) -> list[socket.socket]:
    return [socket.create_connection(("127.0.0.1", server.port), timeout=10) for _ in range(n)]


def seconds_until_closed(socks: list[socket.socket], limit_s: float) -> list[float]:
    """For each socket, when the server closed it (EOF or reset), from now; inf if still open after ``limit_s``."""
    t0 = time.monotonic()
    closed = {s: float("inf") for s in socks}
    selector = selectors.DefaultSelector()
    for s in socks:
        s.setblocking(False)
        selector.register(s, selectors.EVENT_READ)
    while any(v == float("inf") for v in closed.values()) and time.monotonic() - t0 < limit_s:
        for key, _ in selector.select(timeout=0.2):
            s = key.fileobj
            try:
                data = s.recv(65536)
            except (ConnectionResetError, BlockingIOError):
                data = b""
            if not data:
                closed[s] = time.monotonic() - t0
                selector.unregister(s)
    selector.close()
    return [closed[s] for s in socks]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("connections") / "cairn-data")
    s.start()
    yield s
    s.stop()


def test_idle_sockets_do_not_take_the_service_and_are_closed_in_time(server):
    socks = open_sockets(server, IDLE_SOCKETS)
    try:
        time.sleep(0.5)   # every one accepted by now
        with server.client(timeout=10) as c:
            health = c.get("/healthz")
            assert health.status_code == 200, health.text
            sid = c.post("/v1/sessions").json()["id"]
            assert c.get(f"/v1/sessions/{sid}").status_code == 200
        closed_after = seconds_until_closed(socks, HEAD_TIMEOUT_S + SLACK_S)
        assert max(closed_after) <= HEAD_TIMEOUT_S + SLACK_S, \
            f"{sum(t == float('inf') for t in closed_after)} of {len(socks)} silent sockets still open"
    finally:
        for s in socks:
            s.close()
    with server.client() as c:
        assert c.get("/healthz").status_code == 200


def test_a_request_head_sent_slowly_is_closed_at_the_deadline(server):
    partial, trickle, after_reply = open_sockets(server, 3)
    try:
        partial.sendall(b"GET /healthz HTTP/1.1\r\nHost: cairn\r\n")          # never the blank line
        after_reply.sendall(b"GET /healthz HTTP/1.1\r\nHost: cairn\r\n\r\n")   # one request, answered ...
        reply = after_reply.recv(65536)
        assert reply.startswith(b"HTTP/1.1 200")
        after_reply.sendall(b"GET /healthz HTTP/1.1\r\n")                      # ... then a head that stalls
        t0 = time.monotonic()
        for byte in b"GET /healthz HTTP/1.1\r\nHost: cairn\r\nX-Slow: yes\r\n":   # a byte every 0.25 s
            if time.monotonic() - t0 > HEAD_TIMEOUT_S + SLACK_S:
                break
            try:
                trickle.sendall(bytes([byte]))
            except OSError:
                break   # closed under us: what we want
            time.sleep(0.25)
        closed_after = seconds_until_closed([partial, trickle, after_reply],
                                            max(0.0, HEAD_TIMEOUT_S + SLACK_S - (time.monotonic() - t0)))
        assert all(t != float("inf") for t in closed_after), closed_after
    finally:
        for s in (partial, trickle, after_reply):
            s.close()


def test_requests_in_flight_over_the_limit_get_a_503_problem_and_idle_sockets_do_not_count(tmp_path):
    server = LiveServer(tmp_path / "cairn-data", env={"CAIRN_LIMIT_CONCURRENCY": "4"})
    server.start()
    try:
        idle = open_sockets(server, 32)
        with server.client() as c:
            assert c.get("/healthz").status_code == 200     # 32 idle sockets, limit 4: still served
            sid = c.post("/v1/sessions").json()["id"]
        # four uploads in flight: each sent its head and part of its body
        busy = open_sockets(server, 4)
        for s in busy:
            s.sendall(f"POST /v1/sessions/{sid}/batches HTTP/1.1\r\nHost: cairn\r\nContent-Type: application/json\r\n"
                      f"Content-Length: 1000\r\n\r\n{{\"batch_id\": ".encode())
        time.sleep(0.5)
        with server.client() as c:
            refused = c.get("/healthz")
            assert refused.status_code == 503
            assert refused.headers["content-type"].startswith("application/problem+json")
            assert refused.json()["type"] == "/problems/over-capacity" and refused.headers["retry-after"] == "1"
        for s in busy:
            s.close()
        time.sleep(0.5)
        with server.client() as c:
            assert c.get("/healthz").status_code == 200
        for s in idle:
            s.close()
    finally:
        server.stop()


def test_connections_over_the_cap_close_the_longest_idle_first(tmp_path):
    server = LiveServer(tmp_path / "cairn-data", env={"CAIRN_MAX_CONNECTIONS": "16"})
    server.start()
    try:
        oldest = open_sockets(server, 16)
        time.sleep(0.3)
        newer = open_sockets(server, 4)     # four over the cap: the four oldest go
        closed_after = seconds_until_closed(oldest[:4], 2.0)
        assert all(t < 2.0 for t in closed_after), closed_after
        with httpx.Client(base_url=server.url, timeout=5) as c:   # a newcomer is still served
            assert c.get("/healthz").status_code == 200
        for s in oldest + newer:
            s.close()
    finally:
        server.stop()


def test_a_client_gone_mid_body_is_no_server_error(server):
    with server.client() as c:
        sid = c.post("/v1/sessions").json()["id"]
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    s.sendall(f"POST /v1/sessions/{sid}/batches HTTP/1.1\r\nHost: cairn\r\nContent-Type: application/json\r\n"
              f"Content-Length: 1000\r\nX-Request-ID: gone-mid-body\r\n\r\n{{\"batch_id\": ".encode())
    time.sleep(0.3)
    s.close()
    time.sleep(0.5)
    lines = [line for line in server.log().splitlines() if "gone-mid-body" in line]
    assert lines and all("level=error" not in line and "Traceback" not in line for line in lines), lines
    assert "status=499" in lines[-1]
    with server.client() as c:
        assert 'status="499"' in c.get("/metrics").text and 'status="500"' not in c.get("/metrics").text
        assert c.get(f"/v1/sessions/{sid}").json()["status"]["batches_accepted"] == 0
