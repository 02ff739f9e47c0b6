"""Localisation over HTTP: upload a PGM + YAML map, localise a simulated drive in it, /localize, bad uploads."""
from __future__ import annotations

import base64

import numpy as np

from localisation_helpers import floor_map_files, position_rmse
from server_helpers import sim_batches, sim_run, scan_json

from clients.sim import l_shaped_floor


def upload(client, pgm: bytes, yaml: str):
    return client.post("/v1/maps", json={"name": "floor", "pgm_base64": base64.b64encode(pgm).decode(), "yaml": yaml})


def test_upload_then_localise_a_drive_end_to_end(live_server):
    run = sim_run(60, seed=4, noise="high")
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with live_server.client() as c:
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


def test_malformed_uploads_are_refused_naming_the_problem(live_server):
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with live_server.client() as c:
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
