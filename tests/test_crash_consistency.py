"""Crash consistency: SIGKILL the real server at random moments of a replay, restart it, and lose nothing.

A simulated drive is replayed twice through ``cairn.clients.replay.replay_log`` into one
server on loopback with a real data dir: once undisturbed (the reference), once
while a chaos transport SIGKILLs the server at six moments drawn from a seeded
rng and restarts it on the same data dir. A batch-POST kill is one of three kinds:
before the request reaches the server, while it is in flight (a random delay
after sending: before, during or after its commit), or right after the server
committed it with the 202 then lost on the way (the client sees a broken
connection). One more kill lands during the final flush. The client only retries, as it
would against any flaky service. Then:

- every batch was acknowledged, each with one seq, the seqs 1..n in log order;
  a retried batch came back as a duplicate with its first seq (nothing doubled);
- the session's counters say every batch and scan was accepted and processed once;
- the trajectory equals the undisturbed run's (the pipeline is deterministic given
  the same measurements in the same order).
"""
from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest
from conftest import LiveServer
from server_helpers import sim_run

from cairn.clients.carmen import CarmenLog, CarmenScan
from cairn.clients.client import CairnClient
from cairn.clients.replay import replay_log

N_SCANS = 120
PER_BATCH = 4
N_BATCH_KILLS = 5       # plus one during the final flush
RNG_SEED = 20261214


class ChaosTransport(httpx.BaseTransport):
    """Forward requests; at scheduled batch POSTs, SIGKILL the server, then restart it.

    kill_at   : index of a batch (as first sent) -> (kind, delay s): "before" it is sent, "during"
                (``delay`` after sending it) or "lost-ack" (after its 202, which the client then never sees)
    flush_delay_s : a kill this long after the first flush request (None: no kill there)
    acks      : (batch_id, seq, duplicate) of every 202 the client received
    """

    def __init__(self, server: LiveServer, kill_at: dict[int, float], flush_delay_s: float | None):
        self._inner = httpx.HTTPTransport()
        self._server = server
        self._kill_at = dict(kill_at)
        self._flush_delay_s = flush_delay_s
        self._sent: list[str] = []
        self._chaos: threading.Thread | None = None
        self.acks: list[tuple[str, int, bool]] = []
        self.kills = 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        path = request.url.path
        if request.method == "POST" and path.endswith("/batches"):
            batch_id = httpx.Response(200, content=request.read()).json()["batch_id"]
            if batch_id not in self._sent:
                self._sent.append(batch_id)
                kind, delay = self._kill_at.pop(len(self._sent) - 1, (None, 0.0))
                if kind == "before":
                    self._schedule_kill(0.0)
                    self.join(kill_only=True)
                elif kind == "during":
                    self._schedule_kill(delay)
                elif kind == "lost-ack":
                    response = self._inner.handle_request(request)
                    response.read()
                    self._schedule_kill(0.0)
                    self.join(kill_only=True)
                    raise httpx.ReadError(f"chaos: the server died before {batch_id}'s "
                                          f"{response.status_code} reached the client", request=request)
        elif request.method == "POST" and path.endswith("/flush") and self._flush_delay_s is not None:
            self._schedule_kill(self._flush_delay_s)
            self._flush_delay_s = None
        response = self._inner.handle_request(request)
        if response.status_code == 202 and path.endswith("/batches"):
            response.read()
            ack = response.json()
            self.acks.append((ack["batch_id"], ack["seq"], ack["duplicate"]))
        return response

    def _schedule_kill(self, delay_s: float) -> None:
        self.join()   # one crash at a time: the previous restart is done before the next kill
        self._killed = threading.Event()

        def crash_and_restart():
            time.sleep(delay_s)
            self._server.kill()
            self.kills += 1
            self._killed.set()
            self._server.restart()

        self._chaos = threading.Thread(target=crash_and_restart, name="chaos", daemon=True)
        self._chaos.start()

    def join(self, kill_only: bool = False) -> None:
        """Wait for the pending crash's restart (or, with ``kill_only``, just for the kill)."""
        if kill_only:
            assert self._killed.wait(30)
        elif self._chaos is not None:
            self._chaos.join(timeout=120)
            assert not self._chaos.is_alive(), "the server did not come back"

    def close(self) -> None:
        self._inner.close()


def as_carmen(run) -> CarmenLog:
    return CarmenLog(scans=[CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
                            for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)],
                     max_range_m=run.scans[0].range_max, range_min_m=run.scans[0].range_min)


def poses(client: CairnClient, session_id: str) -> np.ndarray:
    return np.array([[p["stamp"], p["x"], p["y"], p["theta"]] for p in client.trajectory(session_id)["poses"]])


@pytest.fixture
def server(tmp_path):
    s = LiveServer(tmp_path / "cairn-data")
    s.start()
    yield s
    s.stop()


def test_random_sigkills_during_a_replay_lose_and_double_nothing(server):
    carmen = as_carmen(sim_run(N_SCANS, seed=5, noise="medium"))
    n_batches = N_SCANS // PER_BATCH

    with CairnClient(server.url, timeout=30.0) as client:
        reference = replay_log(client, carmen, "reference", batch_size=PER_BATCH, progress=False)
        expected = poses(client, reference.session_id)
        client.delete_session(reference.session_id)   # so the restarts below do not replay it
    assert expected.shape == (N_SCANS, 4)

    rng = np.random.default_rng(RNG_SEED)
    moments = sorted(rng.choice(np.arange(1, n_batches), size=N_BATCH_KILLS, replace=False).tolist())
    # a kill lands just after the request left (before or during its commit), or later (mid-processing)
    kinds = ["before", "during", "lost-ack", *rng.choice(["before", "during", "lost-ack"], N_BATCH_KILLS - 3)]
    kill_at = {int(i): (str(kind), float(rng.uniform(0.0, 0.05)))
               for i, kind in zip(moments, rng.permutation(kinds))}
    chaos = ChaosTransport(server, kill_at, flush_delay_s=float(rng.uniform(0.0, 0.2)))
    with CairnClient(server.url, timeout=30.0, retries=80, backoff_s=0.1, max_backoff_s=1.0,
                     transport=chaos) as client:
        result = replay_log(client, carmen, "chaos", batch_size=PER_BATCH, progress=False)
        chaos.join()
        # the restart after the last kill replays the log: wait for it, then read
        status = client.flush(result.session_id, timeout_s=60.0)["status"]
        got = poses(client, result.session_id)
    assert chaos.kills == N_BATCH_KILLS + 1, server.log()[-3000:]

    # every batch acknowledged; one seq per batch id, 1..n in log order; retries were duplicates of it
    first_seq: dict[str, int] = {}
    for batch_id, seq, duplicate in chaos.acks:
        assert first_seq.setdefault(batch_id, seq) == seq, f"{batch_id} acknowledged as {first_seq[batch_id]} and {seq}"
    assert list(first_seq.values()) == list(range(1, n_batches + 1))
    duplicates = sum(duplicate for _, _, duplicate in chaos.acks)
    print(f"{chaos.kills} kills at batches {kill_at} (+ flush); {len(chaos.acks)} acks, {duplicates} duplicates")
    assert duplicates >= sum(kind == "lost-ack" for kind, _ in kill_at.values())   # the retries of lost acks
    assert (status["batches_accepted"], status["batches_processed"]) == (n_batches, n_batches)
    assert (status["scans_accepted"], status["scans_processed"]) == (N_SCANS, N_SCANS)
    assert (status["odometry_accepted"], status["odometry_processed"]) == (N_SCANS, N_SCANS)
    assert status["errors"] == 0, status["last_error"]

    # the interrupted run's estimate is the undisturbed run's
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)

