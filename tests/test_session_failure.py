"""A session whose pipeline fails says so and refuses further batches; a refused measurement does not fail it."""
from __future__ import annotations

import threading
import time

from app_server import AppServer
from server_helpers import sim_batches, sim_run

from cairn.graph.errors import OutOfOrder
from cairn.graph.pipeline import SlamPipeline


class FailingPipeline(SlamPipeline):
    """The real pipeline, whose optimiser gives up at its 20th scan as iSAM2 does on an indeterminate system."""

    def add_scan(self, scan):
        if self.status()["scans_received"] == 20:
            raise RuntimeError("Indeterminant linear system detected while working near variable x21")
        super().add_scan(scan)


class RefusingPipeline(SlamPipeline):
    """The real pipeline, refusing one odometry message as out of order (a domain error)."""

    def add_odometry(self, stamp, pose, covariance=None, transition=None):
        if 2.0 <= stamp < 2.15:
            raise OutOfOrder(f"odometry stamp {stamp} refused")
        super().add_odometry(stamp, pose, covariance, transition)


def _status(client, sid):
    return client.get(f"/v1/sessions/{sid}").json()["status"]


def test_a_failed_pipeline_fails_the_session_and_its_next_batch_gets_a_problem(tmp_path):
    batches = sim_batches(sim_run(60), per_batch=10)
    with AppServer(tmp_path, threading.Event(), pipeline_factory=FailingPipeline) as server, server.client() as c:
        sid = c.post("/v1/sessions", json={}).json()["id"]
        for b in batches[:3]:
            assert c.post(f"/v1/sessions/{sid}/batches", json=b).status_code == 202
        deadline = time.monotonic() + 30
        while _status(c, sid)["state"] != "failed" and time.monotonic() < deadline:
            time.sleep(0.05)
        status = _status(c, sid)
        assert status["state"] == "failed"
        assert "Indeterminant linear system" in status["last_error"]
        r = c.post(f"/v1/sessions/{sid}/batches", json=batches[3])
        assert r.status_code == 409 and r.json()["type"].endswith("session-failed")
        assert "Indeterminant linear system" in r.json()["detail"]
        assert c.post(f"/v1/sessions/{sid}/flush").status_code in (200, 504)   # a flush does not hang
        assert c.delete(f"/v1/sessions/{sid}").status_code == 204


def test_a_refused_measurement_is_counted_and_the_session_goes_on(tmp_path):
    batches = sim_batches(sim_run(60), per_batch=10)
    with AppServer(tmp_path, threading.Event(), pipeline_factory=RefusingPipeline) as server, server.client() as c:
        sid = c.post("/v1/sessions", json={}).json()["id"]
        for b in batches:
            assert c.post(f"/v1/sessions/{sid}/batches", json=b).status_code == 202
        assert c.post(f"/v1/sessions/{sid}/flush").status_code == 200
        status = _status(c, sid)
        assert status["state"] in ("idle", "settling") and status["errors"] >= 1
        assert status["scans_processed"] == 60


def test_a_scan_no_odometry_covers_is_reported_as_waiting_not_as_processed(tmp_path):
    run = sim_run(12)
    batches = sim_batches(run, per_batch=12)
    batch = batches[0]
    batch["odometry"] = batch["odometry"][:6]                 # odometry stops before the last scans
    with AppServer(tmp_path, threading.Event(), pipeline_factory=SlamPipeline) as server, server.client() as c:
        sid = c.post("/v1/sessions", json={}).json()["id"]
        assert c.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
        flushed = c.post(f"/v1/sessions/{sid}/flush").json()["status"]
        assert flushed["scans_processed"] == flushed["pipeline"]["scans_processed"]
        assert flushed["scans_pending"] == flushed["pipeline"]["scans_pending"] > 0
        assert flushed["scans_processed"] + flushed["scans_pending"] == flushed["scans_handed"] == 12
        assert "wait for odometry covering stamp" in flushed["waiting"]
