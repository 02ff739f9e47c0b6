"""The live view's server side, over HTTP on loopback: the event stream, the pages and their assets."""
from __future__ import annotations

import json
import re
import threading
import time

import httpx
import pytest
from conftest import LiveServer
from server_helpers import sim_batches, sim_run


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("events") / "cairn-data")
    s.start()
    yield s
    s.stop()


def events(response: httpx.Response):
    """(name, data) of each Server-Sent Event of a streaming response."""
    name, data = "message", []
    for line in response.iter_lines():
        if line == "":
            if data:
                yield name, json.loads("\n".join(data))
            name, data = "message", []
        elif line.startswith("event:"):
            name = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


def test_events_follow_batches_and_end_with_the_session(live_server):
    live_server.wait_for_kernels()
    with live_server.client() as c:
        sid = c.post("/v1/sessions", json={"name": "events"}).json()["id"]
        batches = sim_batches(sim_run(40, seed=2), per_batch=10)

        def post():
            with live_server.client() as poster:
                for batch in batches:
                    assert poster.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
                    time.sleep(0.4)

        seen, poster = [], threading.Thread(target=post)
        with httpx.stream("GET", f"{live_server.url}/v1/sessions/{sid}/events", timeout=30.0) as stream:
            assert stream.status_code == 200
            assert stream.headers["content-type"].startswith("text/event-stream")
            for name, data in events(stream):
                seen.append((name, data))
                if len(seen) == 1:    # the stream opens with the estimate as it is
                    assert name == "snapshot" and data["keyframes"] == 0 and data["keyframe_poses"] == []
                    poster.start()
                elif name == "snapshot" and data["scans_processed"] == 40 and data["settled"]:
                    poster.join()
                    assert c.delete(f"/v1/sessions/{sid}").status_code == 204
                elif name == "end":
                    break
    assert seen[-1] == ("end", {"session_id": sid, "reason": "the session was deleted"})
    snapshots = [d for n, d in seen if n == "snapshot"]
    assert [d["version"] for d in snapshots] == sorted({d["version"] for d in snapshots})
    assert len({d["scans_processed"] for d in snapshots}) >= 4      # one event at least per batch
    last = snapshots[-1]
    assert len(last["keyframe_poses"]) == len(last["keyframe_stamps"]) == last["keyframes"] > 3
    assert set(last["loops"]) == {"accepted", "rejected", "retracted", "pending", "corridor"}


def test_events_of_an_unknown_session_are_a_404(live_server):
    with live_server.client() as c:
        reply = c.get("/v1/sessions/nosuchsession/events")
    assert reply.status_code == 404 and reply.headers["content-type"] == "application/problem+json"


def test_pages_and_assets_come_from_the_service(live_server):
    with live_server.client(follow_redirects=False) as c:
        assert c.get("/").headers["location"] == "/viewer"
        page = c.get("/viewer")
        assert page.status_code == 200 and "default-src 'self'" in page.headers["content-security-policy"]
        docs = c.get("/docs").text + c.get("/redoc").text
        assets = re.findall(r'(?:src|href)="([^"]+)"', page.text + docs)
        assert assets and not [a for a in assets if "://" in a], assets
        for asset in assets:
            if asset.startswith("/static/"):
                assert c.get(asset).status_code == 200, asset
        assert "validatorUrl" in docs and "https://" not in c.get("/docs").text
