"""SIGKILL and restart, a full disk, a damaged file: what was acknowledged comes back, or the service says why not."""
from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from conftest import LiveServer
from server_helpers import sim_batches, sim_run


def trajectory(c, sid):
    poses = c.get(f"/v1/sessions/{sid}/trajectory").json()["poses"]
    return np.array([[p["stamp"], p["x"], p["y"], p["theta"]] for p in poses])


def accepted(c, sid):
    st = c.get(f"/v1/sessions/{sid}").json()["status"]
    return {k: st[k] for k in ("batches_accepted", "odometry_accepted", "scans_accepted",
                               "last_odometry_stamp", "last_scan_stamp")}


def test_sigkill_and_restart_lose_nothing_acknowledged(live_server):
    run = sim_run(80, seed=3, noise="medium")
    batches = sim_batches(run, per_batch=10)
    with live_server.client() as c:
        # a: everything posted and processed before the kill
        a = c.post("/v1/sessions", json={"name": "processed"}).json()["id"]
        for batch in batches:
            assert c.post(f"/v1/sessions/{a}/batches", json=batch).status_code == 202
        assert c.post(f"/v1/sessions/{a}/flush").status_code == 200
        before = trajectory(c, a)
        assert before.shape == (len(run.scans), 4)
        # b: the same batches acknowledged, then killed at once (likely mid-processing)
        b = c.post("/v1/sessions", json={"name": "acknowledged", "config": {"fusion": "ci"}}).json()["id"]
        for batch in batches:
            assert c.post(f"/v1/sessions/{b}/batches", json=batch).status_code == 202
        # gone: deleted before the kill, must stay deleted
        gone = c.post("/v1/sessions", json={"name": "deleted"}).json()["id"]
        assert c.delete(f"/v1/sessions/{gone}").status_code == 204
        counts = {sid: accepted(c, sid) for sid in (a, b)}
        listed = sorted((s["id"], s["name"]) for s in c.get("/v1/sessions").json()["sessions"])

    live_server.kill()
    live_server.restart()

    with live_server.client() as c:
        assert sorted((s["id"], s["name"]) for s in c.get("/v1/sessions").json()["sessions"]) == listed
        assert c.get(f"/v1/sessions/{gone}").status_code == 404
        for sid in (a, b):
            assert accepted(c, sid) == counts[sid]
            flushed = c.post(f"/v1/sessions/{sid}/flush").json()["status"]
            assert flushed["scans_processed"] == len(run.scans) and flushed["errors"] == 0
        # replaying the log gives back exactly the estimate from before the kill
        np.testing.assert_allclose(trajectory(c, a), before, rtol=0, atol=1e-9)
        np.testing.assert_allclose(trajectory(c, b), before, rtol=0, atol=1e-9)
        # a retry of a batch acknowledged before the kill is still recognised
        again = c.post(f"/v1/sessions/{b}/batches", json=batches[3]).json()
        assert again["duplicate"] and again["seq"] == 4
        assert accepted(c, b) == counts[b]


def test_restart_twice_keeps_appending_after_the_log(live_server):
    run = sim_run(30, seed=4)
    batches = sim_batches(run, per_batch=10)
    with live_server.client() as c:
        sid = c.post("/v1/sessions").json()["id"]
        c.post(f"/v1/sessions/{sid}/batches", json=batches[0])
    live_server.kill()
    live_server.restart()
    with live_server.client() as c:
        assert c.post(f"/v1/sessions/{sid}/batches", json=batches[1]).json()["seq"] == 2
    live_server.restart()   # a clean stop this time
    with live_server.client() as c:
        assert c.post(f"/v1/sessions/{sid}/batches", json=batches[2]).json()["seq"] == 3
        st = c.post(f"/v1/sessions/{sid}/flush").json()["status"]
        assert st["scans_processed"] == st["scans_accepted"] == 30


def test_a_full_disk_refuses_batches_acknowledges_only_what_is_stored_and_recovers(tmp_path):
    """The store capped small (CAIRN_MAX_STORE_BYTES: SQLite's max_page_count on the real file) fills up mid-drive."""
    server = LiveServer(tmp_path / "cairn-data", env={"CAIRN_MAX_STORE_BYTES": str(256 * 1024)})
    server.start()
    drive = sim_batches(sim_run(200, seed=6), per_batch=5, prefix="drive")
    filling = sim_batches(sim_run(200, seed=7), per_batch=5, prefix="fill")
    acked, refused = [], []
    try:
        with server.client() as c:
            filler = c.post("/v1/sessions", json={"name": "filler"}).json()["id"]
            sid = c.post("/v1/sessions", json={"name": "drive"}).json()["id"]
            for k, batch in enumerate(drive):
                assert k < len(filling), "the store never filled up"
                c.post(f"/v1/sessions/{filler}/batches", json=filling[k])
                r = c.post(f"/v1/sessions/{sid}/batches", json=batch)
                if r.status_code == 202:
                    acked.append(batch["batch_id"])
                    continue
                assert r.status_code == 507, r.text
                assert r.headers["content-type"].startswith("application/problem+json")
                assert r.json()["type"] == "/problems/storage-full" and "CAIRN_MAX_STORE_BYTES" in r.text
                refused.append(batch["batch_id"])
                break
            assert len(acked) >= 3 and refused, (acked, refused)
            # a robot retries the same batch: still refused while full; reads go on
            assert c.post(f"/v1/sessions/{sid}/batches", json=drive[len(acked)]).status_code == 507
            assert c.get("/healthz").status_code == 200
            status = c.post(f"/v1/sessions/{sid}/flush").json()["status"]
            assert status["batches_accepted"] == status["batches_processed"] == len(acked)
            # space comes back when the filler goes: the drive resumes where it stopped
            assert c.delete(f"/v1/sessions/{filler}").status_code == 204
            resumed = drive[len(acked):len(acked) + 3]
            seqs = [c.post(f"/v1/sessions/{sid}/batches", json=b).json()["seq"] for b in resumed]
            assert seqs == [len(acked) + 1, len(acked) + 2, len(acked) + 3]
            st = c.post(f"/v1/sessions/{sid}/flush").json()["status"]
            assert st["batches_processed"] == len(acked) + 3 and st["errors"] == 0
    finally:
        server.kill()
    # on disk, after a crash: exactly the drive's acknowledged batches, in order
    db = sqlite3.connect(server.data_dir / "cairn.sqlite3")
    try:
        stored = [row[0] for row in db.execute("SELECT batch_id FROM batches WHERE session_id = ? ORDER BY seq",
                                               (sid,))]
    finally:
        db.close()
    assert stored == acked + [b["batch_id"] for b in resumed]


@pytest.mark.parametrize("damage", ["garbage", "truncated", "page"])
def test_a_damaged_store_stops_the_start_with_a_clear_message(tmp_path, damage):
    server = LiveServer(tmp_path / "cairn-data")
    server.start()
    run = sim_run(40, seed=3)
    with server.client() as c:
        sid = c.post("/v1/sessions").json()["id"]
        for batch in sim_batches(run, per_batch=2):
            assert c.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
    server.stop()
    path = server.data_dir / "cairn.sqlite3"
    data = path.read_bytes()
    page = 4096 * (len(data) // 4096 // 2)
    path.write_bytes({"garbage": b"\x00garbage" * 512, "truncated": data[: len(data) // 3],
                      "page": data[:page] + bytes(4096) + data[page + 4096:]}[damage])
    damaged = path.read_bytes()
    try:
        with pytest.raises(RuntimeError, match="cairn.server exited") as failed:
            server.start()
    finally:
        server.stop()   # if it started after all
    message = str(failed.value)
    assert "refusing to start" in message and str(path) in message and "backup" in message, message[-2000:]
    assert path.read_bytes() == damaged       # nothing was overwritten or started afresh
