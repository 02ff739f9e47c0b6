"""What clients see while a session's worker is held: backlogs, flush deadlines, deletions, the service's session cap.

The service runs in this process (tests/app_server.py: real uvicorn on loopback, real
SQLite file) with a pipeline that holds each odometry message until the test opens its gate.
"""
from __future__ import annotations

import threading
import time

import pytest
from app_server import AppServer

KEY_A = "key-a-0123456789abcdef"
KEY_B = "key-b-fedcba9876543210"


def batch(k: int) -> dict:
    return {"batch_id": f"b{k}", "odometry": [{"stamp": float(k), "x": 0.1 * k, "y": 0.0, "theta": 0.0}]}


def problem_type(reply) -> str:
    assert reply.headers["content-type"].startswith("application/problem+json"), reply.text
    return reply.json()["type"]


@pytest.fixture
def gate():
    g = threading.Event()
    yield g
    g.set()


# -- backlog ----------------------------------------------------------------------
def test_a_retry_of_a_stored_batch_gets_its_duplicate_ack_while_the_session_is_backlogged(tmp_path, gate):
    with AppServer(tmp_path, gate, max_pending_batches=2) as server, server.client() as c:
        sid = c.post("/v1/sessions").json()["id"]
        first = c.post(f"/v1/sessions/{sid}/batches", json=batch(1))
        assert first.status_code == 202
        assert c.post(f"/v1/sessions/{sid}/batches", json=batch(2)).status_code == 202
        refused = c.post(f"/v1/sessions/{sid}/batches", json=batch(3))
        assert refused.status_code == 429 and problem_type(refused) == "/problems/session-backlogged"
        # the retry of a batch the store holds is acknowledged as it was, backlog or not
        again = c.post(f"/v1/sessions/{sid}/batches", json=batch(1))
        assert again.status_code == 202, again.text
        assert again.json() == {**first.json(), "duplicate": True}
        # and the same id with other content is still the conflict it always was
        changed = {**batch(1), "odometry": [{"stamp": 1.0, "x": 9.0, "y": 0.0, "theta": 0.0}]}
        assert c.post(f"/v1/sessions/{sid}/batches", json=changed).status_code == 409
        gate.set()
        assert c.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 10}).json()["processed_seq"] == 2


def test_replaying_the_stored_log_after_a_restart_is_not_a_backlog(tmp_path, gate):
    gate.set()
    with AppServer(tmp_path, gate, max_pending_batches=2) as server, server.client() as c:
        sid = c.post("/v1/sessions").json()["id"]
        for k in range(1, 6):
            assert c.post(f"/v1/sessions/{sid}/batches", json=batch(k)).status_code == 202
            assert c.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 10}).status_code == 200
    held = threading.Event()
    with AppServer(tmp_path, held, max_pending_batches=2) as server, server.client() as c:
        # the worker replays the five stored batches and is held in the first: they are not a backlog
        assert c.post(f"/v1/sessions/{sid}/batches", json=batch(6)).status_code == 202
        assert c.post(f"/v1/sessions/{sid}/batches", json=batch(7)).status_code == 202
        # two batches accepted since the start wait: that is the limit
        refused = c.post(f"/v1/sessions/{sid}/batches", json=batch(8))
        assert refused.status_code == 429 and refused.headers["retry-after"] == "1"
        assert c.get("/metrics").text.count("cairn_queue_depth_batches 7") == 1   # the gauge tells the whole queue
        held.set()
        assert c.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 10}).json()["processed_seq"] == 7


# -- flush --------------------------------------------------------------------------
def test_flush_waits_as_long_as_its_timeout_and_no_longer_than_the_cap(tmp_path, gate):
    with AppServer(tmp_path, gate, flush_timeout_s=2.0) as server, server.client() as c:
        sid = c.post("/v1/sessions").json()["id"]
        assert c.post(f"/v1/sessions/{sid}/batches", json=batch(1)).status_code == 202
        t0 = time.monotonic()
        short = c.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 0.3})
        short_s = time.monotonic() - t0
        assert short.status_code == 504 and problem_type(short) == "/problems/flush-timeout"
        assert 0.3 <= short_s < 1.2, short_s
        t0 = time.monotonic()
        capped = c.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 100})
        capped_s = time.monotonic() - t0
        assert capped.status_code == 504 and "2.0 s" in capped.json()["detail"]
        assert 2.0 <= capped_s < 3.0, capped_s
        gate.set()
        t0 = time.monotonic()
        done = c.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 10})
        assert done.status_code == 200 and done.json()["processed_seq"] == 1
        assert time.monotonic() - t0 < 2.0


# -- deletion -------------------------------------------------------------------------
def test_listing_sessions_while_one_is_being_deleted_lists_the_others(tmp_path, gate):
    with AppServer(tmp_path, gate) as server, server.client() as c:
        kept = c.post("/v1/sessions", json={"name": "kept"}).json()["id"]
        victim = c.post("/v1/sessions", json={"name": "victim"}).json()["id"]
        assert c.post(f"/v1/sessions/{victim}/batches", json=batch(1)).status_code == 202  # its worker is held
        deleted = []
        deleting = threading.Thread(target=lambda: deleted.append(c.delete(f"/v1/sessions/{victim}").status_code))
        deleting.start()
        deadline = time.monotonic() + 10
        while c.get(f"/v1/sessions/{victim}").status_code != 404:   # the deletion has begun
            assert time.monotonic() < deadline, "the deletion never began"
            time.sleep(0.02)
        for _ in range(5):
            listed = c.get("/v1/sessions")
            assert listed.status_code == 200, listed.text
            assert [s["id"] for s in listed.json()["sessions"]] == [kept]
            assert c.get("/healthz").json()["sessions"] == 1
        assert deleting.is_alive()   # still stopping its worker
        gate.set()
        deleting.join(15)
        assert deleted == [204]
        assert [s["id"] for s in c.get("/v1/sessions").json()["sessions"]] == [kept]


# -- the service's session cap -----------------------------------------------------------
def test_sessions_in_all_are_capped_across_keys(tmp_path, gate):
    gate.set()
    with AppServer(tmp_path, gate, api_keys=f"{KEY_A},{KEY_B}", max_sessions_per_key=3, max_sessions=4) as server:
        with server.client(headers={"Authorization": f"Bearer {KEY_A}"}) as a, \
                server.client(headers={"Authorization": f"Bearer {KEY_B}"}) as b:
            made = [a.post("/v1/sessions").json()["id"] for _ in range(3)]
            assert b.post("/v1/sessions").status_code == 201
            full = b.post("/v1/sessions")
            assert full.status_code == 503 and problem_type(full) == "/problems/service-full"
            assert "CAIRN_MAX_SESSIONS" in full.json()["detail"]
            per_key = a.post("/v1/sessions")          # the key's own limit still speaks first for A
            assert per_key.status_code == 422 and problem_type(per_key) == "/problems/session-limit"
            assert a.delete(f"/v1/sessions/{made[0]}").status_code == 204
            assert b.post("/v1/sessions").status_code == 201   # a place freed, for any key
