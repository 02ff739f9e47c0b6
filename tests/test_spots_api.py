"""Camera spots over HTTP: a known-wall session whose spots pull drifting odometry back, and bad spots."""
from __future__ import annotations

import numpy as np
import pytest
from server_helpers import odometry_json, scan_json
from test_spot_pipeline import RIG

from cairn.clients.client import CairnClient, ClientError
from cairn.bench.sim import simulate_run, simulate_spots, square_room
from cairn.graph.config import SpotConfig


def read_tum(text: str) -> np.ndarray:
    rows = np.array([line.split() for line in text.splitlines() if line and not line.startswith("#")], float)
    return rows[:, 1:3]


def rms_error(xy, truth) -> float:
    return float(np.sqrt(np.mean(np.sum((xy - truth[:, :2]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def room_run():
    return simulate_run(square_room(), 150, np.random.default_rng(7), "high", n_beams=90)


def _config(run, **extra) -> dict:
    return {"spots": {**RIG, "walls": run.plan.walls.tolist()}, "loop_closure": {"enabled": False}, **extra}


def test_spots_pull_the_trajectory_onto_the_known_walls(module_server, room_run):
    run = room_run
    rig = SpotConfig(**_config(run)["spots"]).rig()
    rng = np.random.default_rng(3)
    spots = [[{"stamp": s.stamp, "laser_id": s.laser_id, "u": s.u_px, "v": s.v_px, "range": s.range_m,
               "sigma_px": 0.5, "sigma_range": 0.005}
              for s in simulate_spots(run.plan.walls, pose, float(t), rig, rng)]
             for pose, t in zip(run.true_poses, run.stamps)]
    errors = {}
    with CairnClient(module_server.url, timeout=60.0) as client:
        for name, with_spots in (("odometry", False), ("spots", True)):
            # odometry-only fusion: any gain over the odometry comes from the spots
            sid = client.create_session(name, _config(run, fusion="odometry"))["id"]
            for k in range(0, len(run.scans), 25):
                idx = range(k, min(k + 25, len(run.scans)))
                ack = client.post_batch(sid, f"b{k}", odometry=[odometry_json(run.stamps[i], run.odom_poses[i])
                                                                for i in idx],
                                        scans=[scan_json(run.scans[i]) for i in idx],
                                        spots=[s for i in idx for s in spots[i]] if with_spots else ())
                assert ack["spots"] == (sum(len(spots[i]) for i in idx) if with_spots else 0)
            status = client.flush(sid)["status"]
            assert status["errors"] == 0, status
            errors[name] = rms_error(read_tum(client.trajectory(sid, format="tum")), run.true_poses)
            if with_spots:
                out = client.spots(sid)["spots"]
                assert len(out) == sum(map(len, spots))
                assert sum(s["factor"] for s in out) > 0.9 * len(out)
                assert all(len(s["point"]) == 3 and np.shape(s["covariance"]) == (3, 3) for s in out)
    assert errors["spots"] < 0.3 * errors["odometry"], errors
    assert errors["spots"] < 0.05, errors


@pytest.mark.parametrize("spot, field", [
    ({"laser_id": "left", "u": 900.0, "v": 100.0, "range": 2.0}, "spots[0].u"),
    ({"laser_id": "left", "u": 100.0, "v": -3.0, "range": 2.0}, "spots[0].v"),
    ({"laser_id": "left", "u": 100.0, "v": 100.0, "range": -2.0}, "spots[0].range"),
    ({"laser_id": "nope", "u": 100.0, "v": 100.0, "range": 2.0}, "spots[0].laser_id"),
])
def test_a_bad_spot_is_refused_naming_the_field(module_server, room_run, spot, field):
    with CairnClient(module_server.url, timeout=30.0) as client:
        sid = client.create_session("bad-spots", _config(room_run))["id"]
        with pytest.raises(ClientError) as err:
            client.post_batch(sid, "b0", spots=[{"stamp": 1.0, **spot}])
        assert err.value.status == 422 and field in err.value.fields, err.value.problem
        assert client.get_session(sid)["status"]["batches_accepted"] == 0


def test_a_bad_camera_is_refused_at_session_creation(module_server):
    bad = {"spots": {"cameras": {"camera": {"width_px": 640, "height_px": 480, "fx_px": 500.0, "fy_px": 500.0,
                                            "cx_px": 900.0, "cy_px": 240.0}}}}
    with CairnClient(module_server.url, timeout=30.0) as client:
        with pytest.raises(ClientError) as err:
            client.create_session("bad-camera", bad)
    assert err.value.status == 422
    assert "cx_px" in str(err.value.problem), err.value.problem
