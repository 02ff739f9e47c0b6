"""Raw wheel ticks and IMU yaw rate over HTTP: end to end against odometry poses, and bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest
from server_helpers import odometry_json, scan_json

from cairn.clients.carmen import CarmenLog, CarmenScan
from cairn.clients.client import CairnClient
from cairn.clients.replay import OdometrySource, replay_log
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import between

WHEELS = {"wheel_diameter_m": 0.15, "ticks_per_revolution": 2048, "track_width_m": 0.4}


def read_tum(text: str) -> np.ndarray:
    rows = np.array([line.split() for line in text.splitlines() if line and not line.startswith("#")], float)
    return np.column_stack([rows[:, 1], rows[:, 2], 2.0 * np.arctan2(rows[:, 6], rows[:, 7])])


def errors_m(estimate, reference) -> np.ndarray:
    """Per-pose translation error, both relative to their first pose."""
    return np.hypot(*(between(estimate[0], estimate)[:, :2] - between(reference[0], reference)[:, :2]).T)


def rms(e) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


def test_wheels_and_imu_replay_matches_the_poses_replay(module_server):
    run = simulate_run(l_shaped_floor(), 200, np.random.default_rng(0), "medium", scan_period_s=0.5, n_beams=180)
    carmen = CarmenLog(scans=[CarmenScan(stamp=float(t), ranges=scan.ranges, odom=odom, reference=true)
                              for t, scan, odom, true in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)],
                       max_range_m=run.scans[0].range_max, range_min_m=run.scans[0].range_min)
    estimates = {}
    with CairnClient(module_server.url, timeout=120.0) as client:
        for source in OdometrySource:
            result = replay_log(client, carmen, f"sim-{source.value}", config={"wheels": WHEELS},
                                batch_size=20, progress=False, odometry_source=source)
            assert result.status["errors"] == 0, result.status
            estimates[source] = read_tum(client.trajectory(result.session_id, format="tum"))
            session = client.get_session(result.session_id)
            if source is OdometrySource.wheels:
                status = session["status"]
                assert status["odometry_source"] == "wheels" and status["odometry_accepted"] == 0
                assert status["wheels_accepted"] == status["wheels_processed"] > 40 * 0.5 * 199
                assert status["imu_accepted"] == status["imu_processed"] > 100 * 0.5 * 199
                # the session states the geometry the ticks were made with
                assert {k: session["config"]["wheels"][k] for k in WHEELS} == WHEELS

    odometry = rms(errors_m(run.odom_poses, run.true_poses))
    poses = rms(errors_m(estimates[OdometrySource.poses], run.true_poses))
    wheels = rms(errors_m(estimates[OdometrySource.wheels], run.true_poses))
    apart = errors_m(estimates[OdometrySource.wheels], estimates[OdometrySource.poses])
    summary = f"rms error: odometry {odometry:.3f} m, poses {poses:.3f} m, wheels {wheels:.3f} m"
    print(summary)
    assert poses < 0.25 * odometry and wheels < 0.25 * odometry, summary
    assert rms(apart) < 0.1 and apart.max() < 0.3, summary


# -- bad input ---------------------------------------------------------------------

@pytest.fixture
def http(module_server):
    with module_server.client() as c:
        yield c


def new_session(http) -> str:
    return http.post("/v1/sessions", json={"name": "wheels", "config": {"wheels": WHEELS}}).json()["id"]


def wheels_batch(batch_id: str, t0: float, n: int = 5) -> dict:
    return {"batch_id": batch_id,
            "wheels": [{"stamp": t0 + 0.025 * k, "left_ticks": 10 * k, "right_ticks": 11 * k} for k in range(n)],
            "imu": [{"stamp": t0 + 0.01 * k, "yaw_rate": 0.05} for k in range(2 * n)]}


def assert_refused(resp, field: str, status: int = 422):
    assert resp.status_code == status, resp.text
    body = resp.json()
    assert field in [e["field"] for e in body["errors"]], body
    assert all(e["reason"] for e in body["errors"])


@pytest.mark.parametrize("edit, field", [
    (lambda b: b["wheels"][2].update(stamp=b["wheels"][1]["stamp"]), "wheels[2].stamp"),
    (lambda b: b["imu"][3].update(stamp=b["imu"][0]["stamp"]), "imu[3].stamp"),
    (lambda b: b["wheels"][1].pop("right_ticks"), "wheels[1].right_ticks"),
    (lambda b: b["imu"][0].update(yaw_rate="fast"), "imu[0].yaw_rate"),
    (lambda b: b["wheels"][0].update(stamp=-1.0), "wheels[0].stamp"),
    (lambda b: b["imu"][0].update(pitch_rate=0.0), "imu[0].pitch_rate"),
    (lambda b: b.update(odometry=[odometry_json(0.0, (0, 0, 0))]), "wheels"),
])
def test_bad_wheel_and_imu_input_is_refused_naming_the_field(http, edit, field):
    sid = new_session(http)
    batch = wheels_batch("b0", 1.0)
    edit(batch)
    assert_refused(http.post(f"/v1/sessions/{sid}/batches", json=batch), field)
    assert http.get(f"/v1/sessions/{sid}").json()["status"]["batches_accepted"] == 0


@pytest.mark.parametrize("literal, field", [("NaN", "imu[1].yaw_rate"), ("Infinity", "wheels[3].left_ticks")])
def test_non_finite_wheel_and_imu_values_are_refused(http, literal, field):
    sid = new_session(http)
    batch = wheels_batch("b0", 1.0)
    stream, index, key = field.replace("[", ".").replace("]", "").split(".")
    batch[stream][int(index)][key] = "__marker__"
    text = json.dumps(batch).replace('"__marker__"', literal)
    resp = http.post(f"/v1/sessions/{sid}/batches", content=text, headers={"content-type": "application/json"})
    assert_refused(resp, field)


def test_stale_wheel_and_imu_stamps_are_refused_per_stream(http):
    sid = new_session(http)
    assert http.post(f"/v1/sessions/{sid}/batches", json=wheels_batch("b0", 1.0)).status_code == 202
    stale = wheels_batch("b1", 1.05)   # wheels start before 1.1, the last accepted wheel stamp
    assert_refused(http.post(f"/v1/sessions/{sid}/batches", json=stale), "wheels[0].stamp")
    stale = wheels_batch("b1", 1.2)
    stale["imu"][0]["stamp"] = 1.05    # the last accepted imu stamp is 1.09
    assert_refused(http.post(f"/v1/sessions/{sid}/batches", json=stale), "imu[0].stamp")
    ok = http.post(f"/v1/sessions/{sid}/batches", json=wheels_batch("b1", 1.2))
    assert ok.status_code == 202 and (ok.json()["wheels"], ok.json()["imu"]) == (5, 10)
    status = http.get(f"/v1/sessions/{sid}").json()["status"]
    assert (status["wheels_accepted"], status["imu_accepted"]) == (10, 20)
    assert status["last_wheels_stamp"] == pytest.approx(1.3) and status["last_imu_stamp"] == pytest.approx(1.29)


def test_one_odometry_source_per_session(http):
    # A wheels session refuses odometry poses ...
    sid = new_session(http)
    assert http.post(f"/v1/sessions/{sid}/batches", json=wheels_batch("b0", 1.0)).status_code == 202
    poses = {"batch_id": "b1", "odometry": [odometry_json(2.0, (0.1, 0, 0))]}
    resp = http.post(f"/v1/sessions/{sid}/batches", json=poses)
    assert_refused(resp, "odometry")
    assert resp.json()["type"].endswith("odometry-source-conflict")
    # ... and a poses session refuses wheels and imu
    sid = new_session(http)
    assert http.post(f"/v1/sessions/{sid}/batches", json=poses).status_code == 202
    assert_refused(http.post(f"/v1/sessions/{sid}/batches", json=wheels_batch("b2", 3.0)), "wheels")
    imu_only = {"batch_id": "b3", "imu": [{"stamp": 3.0, "yaw_rate": 0.0}]}
    assert_refused(http.post(f"/v1/sessions/{sid}/batches", json=imu_only), "imu")
    assert http.get(f"/v1/sessions/{sid}").json()["status"]["odometry_source"] == "odometry"


def test_scans_with_wheels_are_processed_once_covered(http):
    # Wheels at 40 Hz driving straight at 0.2 m/s, scans of a plain wall, IMU in a later batch
    sid = new_session(http)
    metres_per_tick = np.pi * WHEELS["wheel_diameter_m"] / WHEELS["ticks_per_revolution"]
    t = np.arange(0.0, 2.0001, 0.025)
    ticks = np.round(0.2 * t / metres_per_tick)
    ranges = [2.0 / max(np.cos(a), 0.2) for a in np.linspace(-1.0, 1.0, 60)]
    scans = [scan_json(type("S", (), {"stamp": s, "angle_min": -1.0, "angle_increment": 2.0 / 59,
                                      "range_min": 0.1, "range_max": 30.0, "ranges": ranges})) for s in (0.5, 1.5)]
    batch = {"batch_id": "b0", "scans": scans,
             "wheels": [{"stamp": float(s), "left_ticks": int(k), "right_ticks": int(k)} for s, k in zip(t, ticks)]}
    assert http.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
    status = http.post(f"/v1/sessions/{sid}/flush").json()["status"]
    assert status["scans_processed"] == 2 and status["errors"] == 0, status
    assert status["pipeline"].get("scans_pending", 0) == 0
    poses = http.get(f"/v1/sessions/{sid}/trajectory").json()["poses"]
    assert len(poses) == 2


def test_a_version_1_store_gains_the_wheel_columns(tmp_path):
    import sqlite3

    from cairn.server.store import SqliteStore

    path = tmp_path / "v1.sqlite"
    db = sqlite3.connect(path)
    db.executescript("""
        CREATE TABLE sessions (id TEXT PRIMARY KEY, name TEXT NOT NULL, config TEXT NOT NULL, created REAL NOT NULL,
            deleted INTEGER NOT NULL DEFAULT 0, batches INTEGER NOT NULL DEFAULT 0,
            odometry INTEGER NOT NULL DEFAULT 0, scans INTEGER NOT NULL DEFAULT 0,
            last_odometry_stamp REAL, last_scan_stamp REAL);
        INSERT INTO sessions (id, name, config, created) VALUES ('old', 'old', '{}', 0.0);
        PRAGMA user_version=1;""")
    db.close()
    store = SqliteStore(path)
    try:
        result = store.append_batch("old", "b0", {k: v for k, v in wheels_batch("b0", 1.0).items() if k != "batch_id"})
        assert (result.wheels, result.imu) == (5, 10)
        record = store.get_session("old")
        assert (record.wheels, record.imu, record.odometry_source) == (5, 10, "wheels")
    finally:
        store.close()
