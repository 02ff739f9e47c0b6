"""SIGKILL while a session is being created or deleted: afterwards it exists whole or not at all.

A create that was acknowledged (201) survives; one that was not may or may not have
happened, and the client's retry with the same ``Idempotency-Key`` finds the session
if it did, so a lost reply never makes two. A delete that was acknowledged (204) stays
done; one that was not leaves the session either gone with its whole log, or there with
every batch, still processing, and deletable by a retry.
"""
from __future__ import annotations

import sqlite3
import threading
import time

import httpx
import numpy as np
import pytest
from conftest import LiveServer
from server_helpers import sim_batches, sim_run

RNG_SEED = 20261219
TRIALS = 4
STRATUM_S = 0.04    # trial k kills within [k, k + 1) strata after sending: a request takes 40-100 ms here


@pytest.fixture
def server(tmp_path):
    s = LiveServer(tmp_path / "cairn-data")
    s.start()
    yield s
    s.stop()


def kill_during(server: LiveServer, request, delay_s: float):
    """Send ``request(client)`` in a thread, SIGKILL the server ``delay_s`` later, restart it; the reply or error."""
    outcome = []

    def send():
        try:
            with server.client(timeout=10) as c:
                outcome.append(request(c))
        except httpx.HTTPError as exc:
            outcome.append(exc)

    thread = threading.Thread(target=send)
    thread.start()
    time.sleep(delay_s)
    server.kill()
    thread.join(15)
    server.restart()
    return outcome[0]


def stored_batches(server: LiveServer, session_id: str) -> int:
    db = sqlite3.connect(server.data_dir / "cairn.sqlite3")
    try:
        return db.execute("SELECT COUNT(*) FROM batches WHERE session_id = ?", (session_id,)).fetchone()[0]
    finally:
        db.close()


def test_sigkill_during_create_leaves_one_session_at_most_and_the_retry_finds_it(server):
    rng = np.random.default_rng(RNG_SEED)
    batch = sim_batches(sim_run(10, seed=2), per_batch=10)[0]
    for trial in range(TRIALS):
        name, key = f"created-{trial}", f"create-key-{trial}"
        reply = kill_during(server, lambda c: c.post("/v1/sessions", json={"name": name},
                                                     headers={"Idempotency-Key": key}),
                            float(rng.uniform(trial, trial + 1) * STRATUM_S))
        with server.client() as c:
            stored = [s["id"] for s in c.get("/v1/sessions").json()["sessions"] if s["name"] == name]
            assert len(stored) <= 1
            if isinstance(reply, httpx.Response):
                assert reply.status_code == 201
                assert stored == [reply.json()["id"]], "an acknowledged session was lost"
            retry = c.post("/v1/sessions", json={"name": name}, headers={"Idempotency-Key": key})
            assert retry.status_code == 201, retry.text
            sid = retry.json()["id"]
            if stored:
                assert sid == stored[0] and retry.headers["idempotent-replayed"] == "true"
            assert [s["id"] for s in c.get("/v1/sessions").json()["sessions"] if s["name"] == name] == [sid]
            # and it is a working session
            assert c.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
            assert c.post(f"/v1/sessions/{sid}/flush").json()["status"]["scans_processed"] == 10


def test_sigkill_during_delete_leaves_the_session_whole_or_gone(server):
    rng = np.random.default_rng(RNG_SEED + 1)
    batches = sim_batches(sim_run(30, seed=3), per_batch=10)
    outcomes = []
    for trial in range(TRIALS):
        with server.client() as c:
            sid = c.post("/v1/sessions", json={"name": f"doomed-{trial}"}).json()["id"]
            for batch in batches:
                assert c.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
            assert c.post(f"/v1/sessions/{sid}/flush").status_code == 200
        reply = kill_during(server, lambda c: c.delete(f"/v1/sessions/{sid}"),
                            float(rng.uniform(trial, trial + 1) * STRATUM_S))
        acknowledged = isinstance(reply, httpx.Response) and reply.status_code == 204
        with server.client() as c:
            got = c.get(f"/v1/sessions/{sid}")
            listed = sid in [s["id"] for s in c.get("/v1/sessions").json()["sessions"]]
            if got.status_code == 404:
                assert not listed and stored_batches(server, sid) == 0
                assert c.delete(f"/v1/sessions/{sid}").status_code == 404
                outcomes.append("gone")
            else:
                assert not acknowledged, "a session whose delete was acknowledged came back"
                assert got.status_code == 200 and listed
                status = c.post(f"/v1/sessions/{sid}/flush").json()["status"]
                assert status["batches_accepted"] == status["batches_processed"] == len(batches)
                assert status["scans_processed"] == 30 and stored_batches(server, sid) == len(batches)
                assert c.delete(f"/v1/sessions/{sid}").status_code == 204
                assert c.get(f"/v1/sessions/{sid}").status_code == 404
                outcomes.append("whole")
    print("after the kills:", outcomes)
