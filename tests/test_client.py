"""CairnClient: retries and problem bodies on a mock transport, then the real server on loopback."""
from __future__ import annotations

import math
import threading

import httpx
import pytest

from cairn.clients.client import CairnClient, ClientError, FlushTimedOut, ServerUnavailable
from cairn.frontends.errors import CairnError


def scan(stamp: float, beams: int = 90, range_m: float = 2.0) -> dict:
    return {"stamp": stamp, "angle_min": -math.pi / 2, "angle_increment": math.pi / beams,
            "range_min": 0.0, "range_max": 30.0, "ranges": [range_m] * beams}


def odometry(stamp: float, x: float = 0.0) -> dict:
    return {"stamp": stamp, "x": x, "y": 0.0, "theta": 0.0}


def mock_client(handler) -> CairnClient:
    return CairnClient("http://cairn.test", transport=httpx.MockTransport(handler), backoff_s=0.0)


# -- transport behaviour (no server) --------------------------------------------

def test_post_batch_retries_5xx_and_connection_errors_then_succeeds():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        if len(calls) == 1:
            raise httpx.ConnectError("refused", request=request)
        if len(calls) == 2:
            return httpx.Response(503, json={"title": "Unavailable", "status": 503, "detail": "restarting"})
        return httpx.Response(202, json={"batch_id": "b-1", "seq": 1, "duplicate": False, "odometry": 1, "scans": 1})

    with mock_client(handler) as client:
        ack = client.post_batch("s1", "b-1", [odometry(1.0)], [scan(1.0)])
    assert ack["seq"] == 1 and len(calls) == 3
    # every attempt carried the same batch id, which is what makes the retry safe
    assert {c.content for c in calls} == {calls[0].content}


def test_retries_give_up_with_server_unavailable():
    def handler(request):
        return httpx.Response(500, json={"title": "Internal", "status": 500, "detail": "boom"})

    client = CairnClient("http://cairn.test", transport=httpx.MockTransport(handler), retries=2, backoff_s=0.0)
    with client, pytest.raises(ServerUnavailable) as err:
        client.get_session("s1")
    assert err.value.status == 500


def test_create_session_is_retried_under_one_idempotency_key():
    calls = []

    def handler(request):
        calls.append(request)
        if len(calls) < 3:
            return httpx.Response(502, text="bad gateway")
        return httpx.Response(201, json={"id": "s1", "name": "x"})

    with mock_client(handler) as client:
        assert client.create_session("x")["id"] == "s1"
        client.create_session("y")
    keys = [c.headers["idempotency-key"] for c in calls]
    # the retries carried the first attempt's key, which is what makes them safe; a new create has its own
    assert len(calls) == 4 and keys[0] == keys[1] == keys[2] != keys[3]


def test_4xx_raises_client_error_with_problem_and_no_retry():
    calls = []
    problem = {"type": "urn:cairn:invalid", "title": "Invalid batch", "status": 422, "detail": "bad",
               "errors": [{"field": "scans[0].ranges[3]", "reason": "must be >= 0"}]}

    def handler(request):
        calls.append(request)
        return httpx.Response(422, json=problem)

    with mock_client(handler) as client, pytest.raises(ClientError) as err:
        client.post_batch("s1", "b-1", [], [scan(1.0)])
    assert len(calls) == 1
    assert isinstance(err.value, CairnError) and not isinstance(err.value, ServerUnavailable)
    assert err.value.status == 422 and err.value.problem == problem
    assert err.value.fields == ["scans[0].ranges[3]"]
    assert "scans[0].ranges[3]: must be >= 0" in str(err.value)


def test_flush_timeout_is_its_own_error_and_not_retried():
    calls = []

    def handler(request):
        calls.append(request)
        assert request.url.params["timeout_s"] == "0.5"
        return httpx.Response(504, json={"type": "x", "title": "Flush timed out", "status": 504, "detail": "busy"})

    with mock_client(handler) as client, pytest.raises(FlushTimedOut):
        client.flush("s1", timeout_s=0.5)
    assert len(calls) == 1


def test_api_key_is_sent_as_bearer_token():
    seen = {}

    def handler(request):
        seen.update(request.headers)
        return httpx.Response(200, json={"sessions": []})

    with CairnClient("http://cairn.test/", api_key="k3y", transport=httpx.MockTransport(handler)) as client:
        assert client.list_sessions() == []
    assert seen["authorization"] == "Bearer k3y"


# -- the real server -----------------------------------------------------------

def test_session_lifecycle_and_batch(module_server):
    with CairnClient(module_server.url) as client:
        session = client.create_session("client-test", {})
        sid = session["id"]
        assert session["name"] == "client-test"
        assert sid in {s["id"] for s in client.list_sessions()}

        batch = client.post_batch(sid, "client-test-000000",
                                  odometry=[odometry(1.0), odometry(1.1, x=0.05)],
                                  scans=[scan(1.0), scan(1.1)])
        assert batch["duplicate"] is False
        assert (batch["odometry"], batch["scans"]) == (2, 2)

        # the same batch id again is acknowledged, not applied twice
        again = client.post_batch(sid, "client-test-000000",
                                  odometry=[odometry(1.0), odometry(1.1, x=0.05)],
                                  scans=[scan(1.0), scan(1.1)])
        assert again["duplicate"] is True and again["seq"] == batch["seq"]

        client.flush(sid, timeout_s=60)
        status = client.get_session(sid)["status"]
        assert status["scans_accepted"] == 2 and status["odometry_accepted"] == 2

        tum = client.trajectory(sid, format="tum")
        assert isinstance(tum, str)
        assert isinstance(client.trajectory(sid)["poses"], list)

        client.delete_session(sid)
        with pytest.raises(ClientError) as err:
            client.get_session(sid)
        assert err.value.status == 404


def test_bad_batch_names_the_field(module_server):
    with CairnClient(module_server.url) as client:
        sid = client.create_session("bad-batch")["id"]
        bad = scan(1.0)
        bad["ranges"][7] = -1.0
        with pytest.raises(ClientError) as err:
            client.post_batch(sid, "bad-batch-000000", odometry=[odometry(1.0)], scans=[bad])
        assert 400 <= err.value.status < 500
        assert err.value.problem["status"] == err.value.status
        assert any("scans[0].ranges" in f for f in err.value.fields), err.value.problem
        # nothing of the refused batch was kept
        assert client.get_session(sid)["status"]["scans_accepted"] == 0


def test_unknown_session_is_a_404_problem(module_server):
    with CairnClient(module_server.url) as client, pytest.raises(ClientError) as err:
        client.post_batch("no-such-session", "b-000000", odometry=[odometry(1.0)], scans=[])
    assert err.value.status == 404
    assert {"type", "title", "status", "detail"} <= set(err.value.problem)


def test_client_rides_through_a_server_restart(live_server):
    with CairnClient(live_server.url, retries=10, backoff_s=0.2) as client:
        sid = client.create_session("restart")["id"]
        client.post_batch(sid, "restart-000000", odometry=[odometry(1.0)], scans=[scan(1.0)])
        live_server.kill()
        # the server comes back while the client is retrying against a closed port
        restarter = threading.Timer(0.5, live_server.restart)
        restarter.start()
        try:
            ack = client.post_batch(sid, "restart-000000", odometry=[odometry(1.0)], scans=[scan(1.0)])
        finally:
            restarter.join()
        # the acknowledged batch survived the kill, so the re-send is recognised as a duplicate
        assert ack["duplicate"] is True
        assert client.get_session(sid)["status"]["scans_accepted"] == 1
