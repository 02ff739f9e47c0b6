"""The service in this process: a real uvicorn on loopback and a real SQLite file, with a pipeline the test paces.

``AppServer`` runs ``cairn.server.app.create_app`` under uvicorn in a thread, so a test can hold
a session's worker where it likes (``GatedPipeline``) and see what clients see meanwhile:
backlogs, flush timeouts, deletions in progress. Everything but the SLAM core is the real service.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx
import uvicorn
from conftest import free_port

from cairn.graph.snapshot import Snapshot
from cairn.server.app import create_app
from cairn.server.settings import Settings


class GatedPipeline:
    """A pipeline that holds every odometry message until ``gate`` is set, and computes nothing."""

    def __init__(self, gate: threading.Event, hold_s: float = 30.0):
        self.gate = gate
        self.hold_s = hold_s

    def add_odometry(self, *args, **kwargs):
        self.gate.wait(self.hold_s)

    def add_scan(self, *args, **kwargs):
        pass

    def add_wheel_ticks(self, *args, **kwargs):
        pass

    def add_imu(self, *args, **kwargs):
        pass

    def add_spot(self, *args, **kwargs):
        pass

    def snapshot(self, with_covariance=False):
        return Snapshot.empty((0.0, 0.0, 0.0))

    def status(self):
        return {}


class AppServer:
    """``with AppServer(data_dir, gate, max_pending_batches=2) as server: server.client() ...``

    Settings beyond ``data_dir`` and ``port`` are passed to :class:`cairn.server.settings.Settings`;
    ``pipeline_factory`` (config -> pipeline) replaces the gated one.
    """

    def __init__(self, data_dir: Path, gate: threading.Event, pipeline_factory=None, **settings):
        self.settings = Settings(data_dir=Path(data_dir), port=free_port(), **settings)
        self.url = f"http://127.0.0.1:{self.settings.port}"
        self.gate = gate
        app = create_app(self.settings, pipeline_factory=pipeline_factory or (lambda config: GatedPipeline(gate)))
        self._server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.settings.port,
                                                     log_config=None, access_log=False, lifespan="on"))
        self._thread = threading.Thread(target=self._server.run, name="app-server", daemon=True)

    def __enter__(self) -> AppServer:
        self._thread.start()
        deadline = time.monotonic() + 30.0
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the in-process server did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc) -> None:
        self.gate.set()   # held workers finish, so the service stops at once
        self._server.should_exit = True
        self._thread.join(30.0)

    def client(self, **kwargs) -> httpx.Client:
        kwargs.setdefault("timeout", 30.0)
        return httpx.Client(base_url=self.url, **kwargs)
