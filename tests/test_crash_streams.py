"""The wheel, IMU and camera-spot streams under SIGKILL, as tests/test_crash_consistency.py drives the poses stream.

Each drive is posted twice into one real server: undisturbed (the reference), then
through the chaos transport, which SIGKILLs and restarts the server at moments drawn
from a seeded rng (before a batch is sent, while it is in flight, after its commit with
the 202 lost) and once during the final flush. Afterwards every batch is acknowledged
once in log order, each stream's counters say every message was accepted and
processed once, and the estimate (and the triangulated spots) equal the reference's.
"""
from __future__ import annotations

import numpy as np
import pytest
from conftest import LiveServer
from server_helpers import odometry_json, scan_json, sim_run
from test_crash_consistency import ChaosTransport, as_carmen, poses
from test_spot_pipeline import RIG

from cairn.clients.client import CairnClient
from cairn.clients.replay import replay_log
from cairn.bench.sim import simulate_run, simulate_spots, square_room
from cairn.graph.config import SpotConfig

N_SCANS = 60
PER_BATCH = 4
N_BATCH_KILLS = 3       # plus one during the final flush
RNG_SEED = 20261220


@pytest.fixture
def server(tmp_path):
    s = LiveServer(tmp_path / "cairn-data")
    s.start()
    yield s
    s.stop()


def chaos(server: LiveServer, n_batches: int, seed: int) -> ChaosTransport:
    rng = np.random.default_rng(seed)
    moments = sorted(rng.choice(np.arange(1, n_batches), size=N_BATCH_KILLS, replace=False).tolist())
    kinds = rng.permutation(["before", "during", "lost-ack"])
    kill_at = {int(i): (str(kind), float(rng.uniform(0.0, 0.05))) for i, kind in zip(moments, kinds)}
    return ChaosTransport(server, kill_at, flush_delay_s=float(rng.uniform(0.0, 0.2)))


def assert_acknowledged_once_in_order(transport: ChaosTransport, n_batches: int) -> None:
    first_seq: dict[str, int] = {}
    for batch_id, seq, _ in transport.acks:
        assert first_seq.setdefault(batch_id, seq) == seq, f"{batch_id} acknowledged as {first_seq[batch_id]} and {seq}"
    assert list(first_seq.values()) == list(range(1, n_batches + 1))
    assert transport.kills == N_BATCH_KILLS + 1


STREAMS = ("batches", "odometry", "scans", "wheels", "imu")


def counters(status: dict) -> dict:
    return {s: (status[f"{s}_accepted"], status[f"{s}_processed"]) for s in STREAMS}


def test_wheel_and_imu_streams_lose_and_double_nothing_under_sigkill(server):
    carmen = as_carmen(sim_run(N_SCANS, seed=8, noise="medium"))
    n_batches = N_SCANS // PER_BATCH
    with CairnClient(server.url, timeout=30.0) as client:
        reference = replay_log(client, carmen, "reference", batch_size=PER_BATCH, progress=False,
                               odometry_source="wheels")
        expected, expected_status = poses(client, reference.session_id), reference.status
        client.delete_session(reference.session_id)
    assert expected_status["wheels_accepted"] > N_SCANS and expected_status["imu_accepted"] > N_SCANS

    transport = chaos(server, n_batches, RNG_SEED)
    with CairnClient(server.url, timeout=30.0, retries=80, backoff_s=0.1, max_backoff_s=1.0,
                     transport=transport) as client:
        result = replay_log(client, carmen, "chaos", batch_size=PER_BATCH, progress=False, odometry_source="wheels")
        transport.join()
        status = client.flush(result.session_id, timeout_s=60.0)["status"]
        got = poses(client, result.session_id)
    assert_acknowledged_once_in_order(transport, n_batches)
    assert counters(status) == counters(expected_status), (counters(status), counters(expected_status))
    assert all(accepted == processed for accepted, processed in counters(status).values())
    assert status["errors"] == 0, status["last_error"]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def spot_batches(run, rig) -> list[dict]:
    rng = np.random.default_rng(3)
    spots = [[{"stamp": s.stamp, "laser_id": s.laser_id, "u": s.u_px, "v": s.v_px, "range": s.range_m,
               "sigma_px": 0.5, "sigma_range": 0.005}
              for s in simulate_spots(run.plan.walls, pose, float(t), rig, rng)]
             for pose, t in zip(run.true_poses, run.stamps)]
    return [{"batch_id": f"spots{k:04d}",
             "odometry": [odometry_json(run.stamps[i], run.odom_poses[i]) for i in range(k, k + PER_BATCH)],
             "scans": [scan_json(run.scans[i]) for i in range(k, k + PER_BATCH)],
             "spots": [s for i in range(k, k + PER_BATCH) for s in spots[i]]}
            for k in range(0, len(run.scans), PER_BATCH)]


def post_drive(client: CairnClient, name: str, config: dict, batches: list[dict]) -> str:
    sid = client.create_session(name, config)["id"]
    for b in batches:
        client.post_batch(sid, b["batch_id"], odometry=b["odometry"], scans=b["scans"], spots=b["spots"])
    return sid


def test_spot_stream_loses_and_doubles_nothing_under_sigkill(server):
    run = simulate_run(square_room(), N_SCANS, np.random.default_rng(7), "high", n_beams=90)
    config = {"spots": {**RIG, "walls": run.plan.walls.tolist()}, "loop_closure": {"enabled": False},
              "fusion": "odometry"}
    batches = spot_batches(run, SpotConfig(**config["spots"]).rig())
    n_spots = sum(len(b["spots"]) for b in batches)
    assert n_spots > N_SCANS
    with CairnClient(server.url, timeout=30.0) as client:
        sid = post_drive(client, "reference", config, batches)
        client.flush(sid, timeout_s=60.0)
        expected, expected_spots = poses(client, sid), client.spots(sid)["spots"]
        client.delete_session(sid)
    assert len(expected_spots) == n_spots

    transport = chaos(server, len(batches), RNG_SEED + 1)
    with CairnClient(server.url, timeout=30.0, retries=80, backoff_s=0.1, max_backoff_s=1.0,
                     transport=transport) as client:
        sid = post_drive(client, "chaos", config, batches)
        transport.join()
        status = client.flush(sid, timeout_s=60.0)["status"]
        got, got_spots = poses(client, sid), client.spots(sid)["spots"]
    assert_acknowledged_once_in_order(transport, len(batches))
    assert (status["batches_accepted"], status["batches_processed"]) == (len(batches), len(batches))
    assert status["errors"] == 0, status["last_error"]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert [(s["stamp"], s["laser_id"]) for s in got_spots] == [(s["stamp"], s["laser_id"]) for s in expected_spots]
    np.testing.assert_allclose([s["point"] for s in got_spots], [s["point"] for s in expected_spots], rtol=0, atol=1e-9)
