"""SessionManager + workers in-process: ordering, flush, and pipeline errors that must not kill a worker."""
from __future__ import annotations

import time

import numpy as np
import pytest

from cairn.frontends.errors import FrontendError
from cairn.graph.snapshot import Snapshot
from cairn.server.manager import SessionManager
from cairn.server.schemas import BatchIn
from cairn.server.store import SqliteStore


class RecordingPipeline:
    """Stand-in for SlamPipeline: records calls; it refuses the scan stamped 2.0 (a CairnError)."""

    def __init__(self, config):
        self.calls = []

    def add_odometry(self, stamp, pose, covariance=None):
        self.calls.append(("odometry", stamp, None if covariance is None else covariance.shape))

    def add_scan(self, scan):
        if scan.stamp == 2.0:
            raise FrontendError("matcher refused the scan")
        self.calls.append(("scan", scan.stamp))

    def status(self):
        return {"keyframes": len(self.calls)}

    def release(self):
        self.calls.append(("release",))

    def snapshot(self, with_covariance=False):
        stamps = np.array([c[1] for c in self.calls if c[0] == "scan"])
        return Snapshot(version=len(self.calls), stamps=stamps, poses=np.zeros((stamps.size, 3)),
                        covariances=np.zeros((stamps.size, 3, 3)) if with_covariance else None,
                        keyframe_index=np.zeros(0, int), keyframe_points=(), base2laser=np.zeros(3),
                        status={"calls": list(self.calls)})


def batch(batch_id, stamps, covariance=None):
    scan = {"angle_min": -1.0, "angle_increment": 0.5, "range_min": 0.1, "range_max": 10.0, "ranges": [1.0, 2.0]}
    return BatchIn.model_validate({
        "batch_id": batch_id,
        "odometry": [{"stamp": t, "x": t, "y": 0.0, "theta": 0.0, "covariance": covariance} for t in stamps],
        "scans": [{**scan, "stamp": t} for t in stamps],
    })


@pytest.fixture
def manager(tmp_path):
    m = SessionManager(SqliteStore(tmp_path / "s.sqlite3"), RecordingPipeline)
    m.start()
    yield m
    m.stop()


def test_batches_reach_the_pipeline_in_order_odometry_first(manager):
    sid = manager.create("t", None).id
    manager.append(sid, batch("a", [0.5, 1.0], covariance=[0.1, 0, 0, 0, 0.1, 0, 0, 0, 0.01]))
    manager.append(sid, batch("b", [1.5]))
    worker = manager.worker(sid)
    assert worker.flush(10.0)
    calls = worker.published.snapshot.status["calls"]
    assert calls == [("odometry", 0.5, (3, 3)), ("odometry", 1.0, (3, 3)), ("scan", 0.5), ("scan", 1.0),
                     ("odometry", 1.5, None), ("scan", 1.5)]
    assert worker.published.settled and worker.published.snapshot.covariances is not None
    assert worker.status()["state"] == "idle"


def test_a_refused_scan_is_counted_and_the_worker_goes_on(manager):
    sid = manager.create("t", None).id
    manager.append(sid, batch("a", [1.0, 2.0, 3.0]))
    worker = manager.worker(sid)
    assert worker.flush(10.0)
    st = worker.status()
    assert st["errors"] == 1 and "matcher refused the scan" in st["last_error"]
    assert st["scans_processed"] == 3
    assert worker.published.snapshot.stamps.tolist() == [1.0, 3.0]
    manager.append(sid, batch("b", [4.0]))
    assert worker.flush(10.0) and worker.published.snapshot.stamps.tolist() == [1.0, 3.0, 4.0]


def test_restart_replays_the_log(tmp_path):
    path = tmp_path / "s.sqlite3"
    m = SessionManager(SqliteStore(path), RecordingPipeline)
    m.start()
    sid = m.create("t", None).id
    m.append(sid, batch("a", [1.0]))
    m.append(sid, batch("b", [3.0]))
    m.stop()
    m = SessionManager(SqliteStore(path), RecordingPipeline)
    m.start()
    try:
        assert m.worker(sid).flush(10.0)
        assert m.worker(sid).published.snapshot.stamps.tolist() == [1.0, 3.0]
        assert m.status(m.get(sid))["batches_processed"] == 2
    finally:
        m.stop()


def test_an_idle_session_releases_its_pipeline_child_and_gets_it_back(tmp_path, monkeypatch):
    monkeypatch.setattr("cairn.server.worker.RELEASE_AFTER_S", 0.3)
    made = []

    def factory(config):
        made.append(RecordingPipeline(config))
        return made[-1]

    m = SessionManager(SqliteStore(tmp_path / "s.sqlite3"), factory)
    m.start()
    try:
        sid = m.create("t", None).id
        m.append(sid, batch("a", [1.0]))
        assert m.worker(sid).flush(10.0)

        def releases():
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and made[0].calls[-1] != ("release",):
                time.sleep(0.05)
            return made[0].calls.count(("release",))

        assert releases() == 1
        time.sleep(0.5)
        assert made[0].calls.count(("release",)) == 1          # once per idle spell
        m.append(sid, batch("b", [3.0]))                       # work again, then idle again
        assert m.worker(sid).flush(10.0) and m.worker(sid).published.snapshot.stamps.tolist() == [1.0, 3.0]
        assert releases() == 2
    finally:
        m.stop()
