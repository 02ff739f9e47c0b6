"""Shared fixtures: the real Cairn server as a subprocess on loopback."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
STARTUP_TIMEOUT_S = 60.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# What makes a module slow: a real server, a child process, a whole drive through the pipeline
_SLOW_SIGNS = ("LiveServer(", "AppServer(", "subprocess", "simulate_run(", "simulate_drive(", "read_carmen_log(")


def pytest_collection_modifyitems(config, items):
    """Mark every test of a module that starts servers, child processes or whole drives ``slow``:
    ``make test-fast`` (``-m "not slow"``) runs the rest, ``make test`` everything."""
    verdict: dict[Path, bool] = {}
    for item in items:
        path = Path(item.fspath)
        if path not in verdict:
            text = path.read_text()
            verdict[path] = any(sign in text for sign in _SLOW_SIGNS)
        if verdict[path]:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile the numba kernels into their on-disk cache before any test starts a server: the first
    run after a fresh clone compiles for about a minute, here once, and every server loads them."""
    from cairn.graph.kernels import load_kernels
    load_kernels()


class LiveServer:
    """``python -m cairn.server`` running in a subprocess on one data dir and port.

    ``url``       base URL, e.g. ``http://127.0.0.1:43127``
    ``data_dir``  the server's --data-dir (a pytest tmp_path)
    ``kill()``    SIGKILL, no clean shutdown (what a crash looks like)
    ``restart()`` start again on the same data dir and port, wait for /healthz
    """

    def __init__(self, data_dir: Path, port: int | None = None, env: dict | None = None):
        self.data_dir = Path(data_dir)
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._env = env or {}
        self._proc: subprocess.Popen | None = None
        self._log_path = self.data_dir.parent / f"server-{self.port}.log"

    # -- lifecycle -----------------------------------------------------------
    def start(self) -> None:
        if self.running:
            raise RuntimeError("cairn.server already running")
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
        env.update(self._env)
        log = open(self._log_path, "ab")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "cairn.server", "--host", "127.0.0.1", "--port", str(self.port),
             "--data-dir", str(self.data_dir)],
            cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
        )
        log.close()
        self._wait_healthy()

    def _wait_healthy(self) -> None:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise RuntimeError(f"cairn.server exited with {self._proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"cairn.server not healthy after {STARTUP_TIMEOUT_S} s:\n{self.log()}")

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def kill(self) -> None:
        """SIGKILL the server and wait for it to be gone."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.send_signal(signal.SIGKILL)
            self._proc.wait(timeout=10)

    def stop(self, timeout_s: float = 15.0) -> None:
        """Terminate (SIGTERM) cleanly, SIGKILL if it does not go in time."""
        if self._proc is None or self._proc.poll() is not None:
            return
        self._proc.terminate()
        try:
            self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()

    def restart(self) -> None:
        """Start again on the same data dir and port (after kill() or stop())."""
        self.stop()
        self._wait_port_free()
        self.start()

    def _wait_port_free(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(("127.0.0.1", self.port))
                    return
                except OSError:
                    time.sleep(0.1)

    def log(self) -> str:
        """Everything the server wrote to stdout/stderr so far."""
        try:
            return self._log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for_kernels(self, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        """Until /healthz says the compiled kernels are loaded: a session's first batches then meet
        no start-up wait (tests that time what a session publishes as batches arrive)."""
        deadline = time.monotonic() + timeout_s
        while httpx.get(f"{self.url}/healthz", timeout=5.0).json()["kernels"] != "ready":
            assert time.monotonic() < deadline, "kernels still loading"
            time.sleep(0.1)

    def client(self, **kwargs) -> httpx.Client:
        """An httpx client with base_url set to this server."""
        kwargs.setdefault("timeout", 60.0)
        return httpx.Client(base_url=self.url, **kwargs)


@pytest.fixture
def live_server(tmp_path):
    """The real server on loopback, on a fresh data dir; terminated at teardown."""
    server = LiveServer(tmp_path / "cairn-data")
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def module_server(tmp_path_factory):
    """One real server for a module's tests that neither stop nor restart it (each makes its own sessions)."""
    server = LiveServer(tmp_path_factory.mktemp("server") / "cairn-data")
    server.start()
    try:
        yield server
    finally:
        server.stop()
