"""replay_log against a fake service on httpx.MockTransport (no server)."""
from __future__ import annotations

import io
import json
import math

import httpx
import numpy as np
import pytest

from cairn.clients.carmen import CarmenLog, CarmenScan
from cairn.clients.client import CairnClient
from cairn.clients.progress import ProgressBar
from cairn.clients.replay import ReplayError, batch_id, replay_log


class FakeService:
    """Records batches; flush times out ``busy_flushes`` times before it succeeds."""

    def __init__(self, busy_flushes: int = 0, fail_first_post: bool = False):
        self.batches: list[dict] = []
        self.flushes = 0
        self.busy_flushes = busy_flushes
        self.fail_first_post = fail_first_post
        self.created: dict | None = None

    def __call__(self, request: httpx.Request) -> httpx.Response:
        path = request.url.path
        if request.method == "POST" and path == "/v1/sessions":
            self.created = json.loads(request.content)
            return httpx.Response(201, json={"id": "s-1", "name": self.created.get("name")})
        if path.endswith("/batches"):
            if self.fail_first_post:
                self.fail_first_post = False
                return httpx.Response(503, json={"title": "restarting", "status": 503, "detail": ""})
            body = json.loads(request.content)
            duplicate = body["batch_id"] in {b["batch_id"] for b in self.batches}
            if not duplicate:
                self.batches.append(body)
            return httpx.Response(202, json={"batch_id": body["batch_id"], "seq": len(self.batches),
                                             "duplicate": duplicate, "odometry": len(body["odometry"]),
                                             "scans": len(body["scans"])})
        if path.endswith("/flush"):
            self.flushes += 1
            if self.flushes <= self.busy_flushes:
                return httpx.Response(504, json={"title": "Flush timed out", "status": 504, "detail": "busy"})
            return httpx.Response(200, json={"processed_seq": len(self.batches), "status": {"keyframes": 3}})
        if path.endswith("/trajectory"):
            return httpx.Response(200, text="1.0 0 0 0 0 0 0 1\n")
        if path.endswith("/map.png"):
            return httpx.Response(200, content=b"\x89PNG fake")
        return httpx.Response(404, json={"title": "not found", "status": 404, "detail": path})


def small_log(n: int = 7, beams: int = 180) -> CarmenLog:
    rng = np.random.default_rng(0)
    scans = [CarmenScan(stamp=10.0 + i, ranges=rng.uniform(0.5, 5.0, beams),
                        odom=(0.1 * i, 0.0, 0.01 * i), reference=(0.1 * i, 0.0, 0.01 * i)) for i in range(n)]
    return CarmenLog(scans=scans, max_range_m=81.83)


def test_replay_batches_consecutive_scans_with_deterministic_ids(tmp_path):
    service = FakeService(busy_flushes=2, fail_first_post=True)
    with CairnClient("http://cairn.test", transport=httpx.MockTransport(service), backoff_s=0.0) as client:
        result = replay_log(client, small_log(), "lab", config={"fusion": "icp"}, batch_size=3,
                            progress=False, tum_path=tmp_path / "t.tum", map_path=tmp_path / "m.png")
    assert service.created == {"name": "lab", "config": {"fusion": "icp"}}
    assert [b["batch_id"] for b in service.batches] == [batch_id("lab", i) for i in range(3)] \
        == ["lab-000000", "lab-000001", "lab-000002"]
    assert [len(b["scans"]) for b in service.batches] == [3, 3, 1]
    assert (result.session_id, result.scans_sent, result.batches) == ("s-1", 7, 3)
    assert service.flushes == 3  # flushed again after each timeout
    assert result.status == {"keyframes": 3}

    first = service.batches[0]
    scan, odom = first["scans"][0], first["odometry"][0]
    assert scan["stamp"] == odom["stamp"] == 10.0
    assert scan["angle_min"] == pytest.approx(-math.pi / 2)
    assert scan["angle_increment"] == pytest.approx(math.pi / 180)
    assert scan["range_max"] == 81.83 and len(scan["ranges"]) == 180
    assert set(odom) == {"stamp", "x", "y", "theta"}
    assert (tmp_path / "t.tum").read_text().startswith("1.0")
    assert (tmp_path / "m.png").read_bytes().startswith(b"\x89PNG")
    assert result.scans_per_s > 0 and "7 scans" in result.summary()


def test_replay_refuses_non_increasing_stamps():
    carmen = small_log(3)
    carmen.scans[2] = CarmenScan(stamp=carmen.scans[1].stamp, ranges=carmen.scans[2].ranges,
                                 odom=carmen.scans[2].odom, reference=carmen.scans[2].reference)
    with CairnClient("http://cairn.test", transport=httpx.MockTransport(FakeService())) as client:
        with pytest.raises(ReplayError, match="with_steady_clock"):
            replay_log(client, carmen, "x", progress=False)


def test_progress_bar_is_silent_off_a_terminal():
    stream = io.StringIO()
    with ProgressBar(10, stream=stream) as bar:
        bar.update(5)
    assert stream.getvalue() == ""

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    tty = Terminal()
    with ProgressBar(10, stream=tty) as bar:
        bar.update(10)
    assert "10/10 scans" in tty.getvalue()
    quiet = Terminal()
    with ProgressBar(10, stream=quiet, quiet=True) as bar:
        bar.update(10)
    assert quiet.getvalue() == ""
