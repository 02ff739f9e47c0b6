"""SIGKILL and restart: every acknowledged measurement comes back, and the same trajectory."""
from __future__ import annotations

import numpy as np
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
