"""Localisation over HTTP: upload a PGM + YAML map, localise a simulated drive in it, /localize, bad uploads."""
from __future__ import annotations

import base64
import math
import threading
import time

import numpy as np
import pytest
from conftest import LiveServer
from localisation_helpers import floor_map_files, position_rmse
from server_helpers import scan_json, sim_batches, sim_run

from cairn.bench.sim import l_shaped_floor, simulate_scan, square_room


def upload(client, pgm: bytes, yaml: str):
    return client.post("/v1/maps", json={"name": "floor", "pgm_base64": base64.b64encode(pgm).decode(), "yaml": yaml})


def test_upload_then_localise_a_drive_end_to_end(module_server):
    run = sim_run(60, seed=4, noise="high")
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with module_server.client() as c:
        r = upload(c, pgm, yaml)
        assert r.status_code == 201, r.text
        map_id = r.json()["id"]
        described = c.get(f"/v1/maps/{map_id}").json()
        assert described["resolution_m"] == 0.05 and described["source"] == "upload"
        x0 = run.true_poses[0]
        r = c.post("/v1/sessions", json={"name": "loc", "map": {"map_id": map_id},
                                          "initial_pose": {"x": x0[0], "y": x0[1], "theta": x0[2]},
                                          "config": {"base2laser": dict(zip(("x", "y", "theta"),
                                                                            map(float, run.base2laser)))}})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert r.json()["config"]["localisation"]["map_id"] == map_id
        for b in sim_batches(run):
            assert c.post(f"/v1/sessions/{sid}/batches", json=b).status_code == 202
        assert c.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 30}).status_code == 200
        traj = c.get(f"/v1/sessions/{sid}/trajectory", params={"covariance": "true"}).json()
        est = np.array([[p["x"], p["y"], p["theta"]] for p in traj["poses"]])
        assert len(est) == 60 and traj["covariance_available"]
        assert position_rmse(est, run.true_poses) < 0.05 < position_rmse(run.odom_poses, run.true_poses)
        # One scan from an offset hypothesis: corrected, with covariance and quality
        truth = run.true_poses[30]
        r = c.post(f"/v1/sessions/{sid}/localize", json={
            "scan": scan_json(run.scans[30]), "pose": {"x": truth[0] + 0.15, "y": truth[1] - 0.1, "theta": truth[2]}})
        assert r.status_code == 200, r.text
        out = r.json()
        assert np.hypot(out["pose"]["x"] - truth[0], out["pose"]["y"] - truth[1]) < 0.05, out
        assert len(out["covariance"]) == 9 and out["matcher"] == "icp" and "rmse_m" in out["quality"]
        # A localisation session made from this session's own map
        r = c.post("/v1/sessions", json={"map": {"session_id": sid}})
        assert r.status_code == 201, r.text
        assert c.get(f"/v1/maps/{r.json()['config']['localisation']['map_id']}").json()["source"] == f"session:{sid}"


def test_malformed_uploads_are_refused_naming_the_problem(module_server):
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with module_server.client() as c:
        bad_header = upload(c, b"P7\n10 10\n255\n" + bytes(100), yaml)
        no_resolution = upload(c, pgm, "\n".join(line for line in yaml.splitlines() if "resolution" not in line))
        short_body = upload(c, pgm[: len(pgm) // 2], yaml)
        no_origin = upload(c, pgm, "\n".join(line for line in yaml.splitlines() if "origin" not in line))
        not_base64 = c.post("/v1/maps", json={"pgm_base64": "***", "yaml": yaml})
        unknown = c.post("/v1/sessions", json={"map": {"map_id": "nope"}})
    for r, field, words in ((bad_header, "pgm_base64", "PGM"), (no_resolution, "yaml", "resolution"),
                            (short_body, "pgm_base64", "holds only"), (no_origin, "yaml", "origin"),
                            (not_base64, "pgm_base64", "base64")):
        assert r.status_code == 422, r.text
        body = r.json()
        assert field in [e["field"] for e in body["errors"]] and words in r.text, body
    assert unknown.status_code == 404


# -- /localize: bounded cost ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def loc_server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("localize") / "cairn-data")
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def room_session(loc_server):
    """A localisation session in the small square room's map (global localisation takes a second or two)."""
    pgm, yaml = floor_map_files(square_room().walls)
    with loc_server.client() as c:
        map_id = upload(c, pgm, yaml).json()["id"]
        return c.post("/v1/sessions", json={"name": "room", "map": {"map_id": map_id}}).json()["id"]


def _with(yaml: str, key: str, value: str) -> str:
    return "\n".join(f"{key}: {value}" if line.startswith(f"{key}:") else line for line in yaml.splitlines())


@pytest.mark.parametrize("key, value, field", [
    ("origin", "[1e308, 1e308, 0]", "yaml.origin"),
    ("origin", "[nan, 0, 0]", "yaml.origin"),
    ("origin", "[0, inf, 0]", "yaml.origin"),
    ("origin", "[0, 0, nan]", "yaml.origin"),
    ("origin", "[2e6, 0, 0]", "yaml.origin"),
    ("resolution", "nan", "yaml.resolution"),
    ("resolution", "inf", "yaml.resolution"),
    ("resolution", "1e-300", "yaml.resolution"),
    ("resolution", "1e300", "yaml.resolution"),
    ("resolution", "0.0001", "yaml.resolution"),
    ("resolution", "-0.05", "yaml.resolution"),
    ("occupied_thresh", "nan", "yaml.occupied_thresh"),
    ("occupied_thresh", "1.5", "yaml.occupied_thresh"),
    ("free_thresh", "0.9", "yaml.free_thresh"),
])
def test_map_yaml_extremes_are_422_naming_the_field(loc_server, key, value, field):
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with loc_server.client() as c:
        r = upload(c, pgm, _with(yaml, key, value))
        assert r.status_code == 422, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert field in [e["field"] for e in r.json()["errors"]], r.json()
        assert c.get("/healthz").status_code == 200


def test_map_segments_far_away_are_422(loc_server):
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with loc_server.client() as c:
        r = c.post("/v1/maps", json={"pgm_base64": base64.b64encode(pgm).decode(), "yaml": yaml,
                                     "segments": [[0, 0, 1, 1], [1e308, 0, -1e308, 1]]})
    assert r.status_code == 422, r.text
    assert "segments[1]" in [e["field"] for e in r.json()["errors"]]


def test_sensible_maps_still_upload(loc_server):
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with loc_server.client() as c:
        for resolution, origin in (("0.01", "[-1.0, -1.0, 0.0]"), ("1.0", "[-500000.0, 999.5, 0.0]")):
            r = upload(c, pgm, _with(_with(yaml, "resolution", resolution), "origin", origin))
            assert r.status_code == 201, r.text


def room_scan(n_beams: int = 90, fov_rad: float = math.pi) -> dict:
    scan = simulate_scan(square_room().walls, np.array([3.0, 2.5, 0.3]), 1.0, np.random.default_rng(0),
                         n_beams=n_beams, fov_rad=fov_rad)
    return scan_json(scan)


def test_global_localize_over_its_ray_budget_is_422_at_once(loc_server, room_session):
    with loc_server.client() as c:
        t0 = time.monotonic()
        r = c.post(f"/v1/sessions/{room_session}/localize", json={"scan": room_scan(8192, 2 * math.pi)})
        assert time.monotonic() - t0 < 5.0
    assert r.status_code == 422, r.text
    assert "scan.ranges" in [e["field"] for e in r.json()["errors"]] and "CAIRN_MAX_GLOBAL_LOCALIZE_RAYS" in r.text


def test_a_scan_with_a_needle_fine_angular_step_is_refused(loc_server, room_session):
    scan = {**room_scan(), "angle_increment": 1e-9}
    with loc_server.client() as c:
        t0 = time.monotonic()
        r = c.post(f"/v1/sessions/{room_session}/localize", json={"scan": scan})
        assert time.monotonic() - t0 < 5.0
    assert r.status_code == 422, r.text
    assert "scan.angle_increment" in [e["field"] for e in r.json()["errors"]]


def test_a_localize_scan_is_held_to_the_beam_limit(loc_server, room_session):
    scan = {**room_scan(), "ranges": [2.0] * 8193, "angle_increment": 2 * math.pi / 8193}
    with loc_server.client() as c:
        r = c.post(f"/v1/sessions/{room_session}/localize", json={"scan": scan, "pose": {"x": 3, "y": 2.5}})
    assert r.status_code == 413, r.text
    assert "scan.ranges" in [e["field"] for e in r.json()["errors"]]


def test_global_localisations_take_turns_on_their_own_limiter(loc_server, room_session):
    """Four global localisations at once: one runs, those that arrive while it does are turned away."""
    results, go = [], threading.Barrier(5)

    def ask():
        with loc_server.client(timeout=120) as c:
            go.wait()
            results.append(c.post(f"/v1/sessions/{room_session}/localize", json={"scan": room_scan()}))

    workers = [threading.Thread(target=ask) for _ in range(4)]
    for w in workers:
        w.start()
    with loc_server.client() as c:
        go.wait()
        time.sleep(0.05)
        # batch POSTs and reads are not held up meanwhile
        t0 = time.monotonic()
        assert c.get("/healthz").status_code == 200 and c.get("/v1/sessions").status_code == 200
        assert time.monotonic() - t0 < 1.0
    for w in workers:
        w.join(120)
    codes = sorted(r.status_code for r in results)
    assert codes[0] == 200 and codes[-1] == 503, codes
    busy = next(r for r in results if r.status_code == 503)
    assert busy.json()["type"] == "/problems/localize-busy" and busy.headers["retry-after"]
    done = next(r for r in results if r.status_code == 200)   # (the square room is symmetric: a pose,
    assert len(done.json()["covariance"]) == 9                # not necessarily the true one)
