"""The HTTP API against the real server on loopback: sessions, batches, bad input, flush, products."""
from __future__ import annotations

import copy
import io
import json

import httpx
import numpy as np
import pytest
from conftest import LiveServer
from server_helpers import sim_batches, sim_run


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One server for the module (each bad-input case uses its own session)."""
    s = LiveServer(tmp_path_factory.mktemp("api") / "cairn-data")
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def run():
    return sim_run(40, seed=0)


@pytest.fixture
def http(server):
    with server.client() as c:
        yield c


@pytest.fixture
def session(http, run):
    """A session holding one accepted batch (scans 0..9)."""
    sid = http.post("/v1/sessions", json={"name": "api-test"}).json()["id"]
    first = sim_batches(run, per_batch=10)[0]
    assert http.post(f"/v1/sessions/{sid}/batches", json=first).status_code == 202
    return sid


def good_batch(run, batch_id="next"):
    """A valid batch following the `session` fixture's first one (scans 10..19)."""
    batch = copy.deepcopy(sim_batches(run, per_batch=10)[1])
    batch["batch_id"] = batch_id
    return batch


def counters(http, sid):
    st = http.get(f"/v1/sessions/{sid}").json()["status"]
    return st["batches_accepted"], st["odometry_accepted"], st["scans_accepted"]


def assert_problem(resp, status, field):
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    body = resp.json()
    assert {"type", "title", "status", "detail", "errors"} <= body.keys()
    assert body["status"] == status
    fields = [e["field"] for e in body["errors"]]
    assert field in fields, body
    assert all(e["reason"] for e in body["errors"])


# -- sessions -------------------------------------------------------------------
def test_session_lifecycle(http):
    created = http.post("/v1/sessions", json={"name": "lab", "config": {"fusion": "icp",
                                                                     "base2laser": {"x": 0.1}}})
    assert created.status_code == 201
    s = created.json()
    assert s["name"] == "lab" and len(s["id"]) == 12
    assert s["config"]["fusion"] == "icp" and s["config"]["base2laser"]["x"] == 0.1
    assert s["config"]["map"]["resolution_m"] == 0.05     # defaults filled in

    assert s["id"] in [x["id"] for x in http.get("/v1/sessions").json()["sessions"]]
    got = http.get(f"/v1/sessions/{s['id']}").json()
    assert got["name"] == "lab" and got["status"]["batches_accepted"] == 0

    assert http.delete(f"/v1/sessions/{s['id']}").status_code == 204
    assert http.get(f"/v1/sessions/{s['id']}").status_code == 404
    assert s["id"] not in [x["id"] for x in http.get("/v1/sessions").json()["sessions"]]


def test_session_without_body_gets_defaults(http):
    s = http.post("/v1/sessions").json()
    assert s["name"] == s["id"] and s["config"]["fusion"] == "ci"


def test_session_config_typo_is_refused(http):
    resp = http.post("/v1/sessions", json={"config": {"fusoin": "ci"}})
    assert_problem(resp, 422, "config.fusoin")


@pytest.mark.parametrize("method, path", [
    ("GET", ""), ("DELETE", ""), ("POST", "/flush"), ("GET", "/trajectory"), ("GET", "/map.png"),
    ("GET", "/graph.g2o"),
])
def test_unknown_session_is_404(http, method, path):
    resp = http.request(method, f"/v1/sessions/doesnotexist{path}")
    assert resp.status_code == 404
    assert resp.json()["type"] == "/problems/unknown-session"


def test_batch_to_unknown_session_is_404(http, run):
    resp = http.post("/v1/sessions/doesnotexist/batches", json=good_batch(run))
    assert resp.status_code == 404


# -- bad input ------------------------------------------------------------------
def _set(batch, path, value):
    """Set batch[path] where path is like ("scans", 0, "ranges", 17); value None deletes."""
    *parents, last = path
    target = batch
    for p in parents:
        target = target[p]
    if value is _DELETE:
        del target[last]
    else:
        target[last] = value


_DELETE = object()

BAD_INPUTS = [
    # (what, path to change, new value, expected status, expected field)
    ("wrong type", ("scans", 0, "ranges"), "far", 422, "scans[0].ranges"),
    ("wrong element type", ("scans", 3, "ranges", 4), "x", 422, "scans[3].ranges[4]"),
    ("missing field", ("scans", 2, "angle_min"), _DELETE, 422, "scans[2].angle_min"),
    ("missing batch_id", ("batch_id",), _DELETE, 422, "batch_id"),
    ("unknown field", ("odometry", 0, "z"), 1.0, 422, "odometry[0].z"),
    ("negative range", ("scans", 3, "ranges", 17), -0.5, 422, "scans[3].ranges[17]"),
    ("range_min >= range_max", ("scans", 1, "range_min"), 40.0, 422, "scans[1].range_min"),
    ("zero angle increment", ("scans", 0, "angle_increment"), 0.0, 422, "scans[0].angle_increment"),
    ("intensities length", ("scans", 0, "intensities"), [1.0, 2.0], 422, "scans[0].intensities"),
    ("too few beams", ("scans", 0, "ranges"), [1.0], 422, "scans[0].ranges"),
    ("covariance length", ("odometry", 2, "covariance"), [1.0] * 4, 422, "odometry[2].covariance"),
    ("covariance asymmetric", ("odometry", 2, "covariance"), [1, 0.5, 0, 0, 1, 0, 0, 0, 1], 422,
     "odometry[2].covariance"),
    ("covariance not PSD", ("odometry", 2, "covariance"), [1, 2, 0, 2, 1, 0, 0, 0, 1], 422,
     "odometry[2].covariance"),
    ("scan stamps out of order", ("scans", 5, "stamp"), 0.0, 422, "scans[5].stamp"),
    ("odometry stamps repeated", ("odometry", 4, "stamp"), "__prev__", 422, "odometry[4].stamp"),
    ("scan older than accepted", ("scans", 0, "stamp"), 0.1, 422, "scans[0].stamp"),
    ("odometry older than accepted", ("odometry", 0, "stamp"), 1.8, 422, "odometry[0].stamp"),
]


@pytest.mark.parametrize("what, path, value, status, field", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_batch_is_refused_naming_the_field_and_nothing_is_stored(http, run, session, what, path, value,
                                                                       status, field):
    before = counters(http, session)
    batch = good_batch(run)
    if value == "__prev__":
        value = batch[path[0]][path[1] - 1]["stamp"]
    _set(batch, path, value)
    assert_problem(http.post(f"/v1/sessions/{session}/batches", json=batch), status, field)
    assert counters(http, session) == before
    # and the same batch id is still free: the corrected batch goes in as new
    ok = http.post(f"/v1/sessions/{session}/batches", json=good_batch(run))
    assert ok.status_code == 202 and not ok.json()["duplicate"]


@pytest.mark.parametrize("literal, path, field", [
    ("NaN", ("scans", 2, "ranges", 7), "scans[2].ranges[7]"),
    ("Infinity", ("odometry", 1, "x"), "odometry[1].x"),
    ("-Infinity", ("scans", 0, "angle_min"), "scans[0].angle_min"),
])
def test_nan_and_infinity_are_refused(http, run, session, literal, path, field):
    before = counters(http, session)
    batch = good_batch(run)
    _set(batch, path, "__marker__")
    text = json.dumps(batch).replace('"__marker__"', literal)
    resp = http.post(f"/v1/sessions/{session}/batches", content=text,
                     headers={"content-type": "application/json"})
    assert_problem(resp, 422, field)
    assert counters(http, session) == before


@pytest.mark.parametrize("body", [b'{"batch_id": "x", "scans": [', b"hello", b"\xff\xfe{}", b""],
                         ids=["truncated", "text", "not-utf8", "empty"])
def test_a_body_that_is_not_json_is_400_saying_so(http, session, body):
    before = counters(http, session)
    resp = http.post(f"/v1/sessions/{session}/batches", content=body, headers={"content-type": "application/json"})
    assert_problem(resp, 400, "body")
    assert resp.json()["type"] == "/problems/body-not-json" and "body is not JSON" in resp.json()["detail"]
    assert counters(http, session) == before


@pytest.mark.parametrize("path", ["/v1/sessions", "/v1/maps", "/v1/sessions/{sid}/localize"])
def test_other_bodies_that_are_not_json_are_400_too(http, session, path):
    resp = http.post(path.format(sid=session), content=b"{'single': 'quotes'}",
                     headers={"content-type": "application/json"})
    assert_problem(resp, 400, "body")
    assert resp.json()["type"] == "/problems/body-not-json"


@pytest.mark.parametrize("depth", [1000, 200_000])
@pytest.mark.parametrize("path", ["/v1/sessions/{sid}/batches", "/v1/sessions", "/v1/maps",
                                  "/v1/sessions/{sid}/localize"])
def test_deeply_nested_json_is_a_4xx_problem(http, session, path, depth):
    before = counters(http, session)
    body = b'{"batch_id": "deep", "name": ' + b"[" * depth + b"]" * depth + b"}"
    resp = http.post(path.format(sid=session), content=body, headers={"content-type": "application/json"})
    assert_problem(resp, 400, "body")
    assert resp.json()["type"] == "/problems/body-too-deep", resp.text
    assert "Recursion" not in resp.text
    assert counters(http, session) == before
    assert http.get("/healthz").status_code == 200


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data",
                                          None])
def test_a_batch_must_say_it_is_json(http, run, session, content_type):
    before = counters(http, session)
    headers = {"content-type": content_type} if content_type else {}
    resp = http.post(f"/v1/sessions/{session}/batches", content=json.dumps(good_batch(run)).encode(), headers=headers)
    assert_problem(resp, 415, "Content-Type")
    assert "application/json" in resp.json()["detail"]
    assert counters(http, session) == before
    created = http.post("/v1/sessions", content=b'{"name": "cross-site"}', headers=headers)
    assert_problem(created, 415, "Content-Type")


def test_json_with_a_charset_is_json(http, run, session):
    resp = http.post(f"/v1/sessions/{session}/batches", content=json.dumps(good_batch(run, "charset")).encode(),
                     headers={"content-type": "application/json; charset=utf-8"})
    assert resp.status_code == 202, resp.text


def test_too_many_beams_is_over_the_limit(http, run, session):
    before = counters(http, session)
    batch = good_batch(run)
    batch["scans"][4]["ranges"] = [1.0] * 8193
    assert_problem(http.post(f"/v1/sessions/{session}/batches", json=batch), 413, "scans[4].ranges")
    assert counters(http, session) == before


def test_too_many_scans_is_over_the_limit(http, session):
    before = counters(http, session)
    scan = {"angle_min": -1.0, "angle_increment": 0.5, "range_min": 0.1, "range_max": 10.0, "ranges": [1.0, 1.0]}
    batch = {"batch_id": "many", "scans": [{**scan, "stamp": 100.0 + 0.01 * k} for k in range(2001)]}
    assert_problem(http.post(f"/v1/sessions/{session}/batches", json=batch), 413, "scans")
    assert counters(http, session) == before


def test_huge_body_is_413(http, session):
    before = counters(http, session)
    body = b'{"batch_id": "huge", "scans": [], "odometry": [], "pad": "' + b"x" * (17 * 1024 * 1024) + b'"}'
    resp = http.post(f"/v1/sessions/{session}/batches", content=body, headers={"content-type": "application/json"})
    assert resp.status_code == 413 and resp.json()["type"] == "/problems/body-too-large"
    assert counters(http, session) == before


def test_huge_streamed_body_is_413(server, session):
    chunk = b"x" * (1024 * 1024)

    def body():
        yield b'{"batch_id": "huge", "pad": "'
        for _ in range(17):
            yield chunk
        yield b'"}'

    # No Content-Length: the server has to count the streamed bytes.
    with server.client() as c:
        try:
            resp = c.post(f"/v1/sessions/{session}/batches", content=body(),
                          headers={"content-type": "application/json"})
            assert resp.status_code == 413
        except httpx.HTTPError:
            pass  # the server may close before the client finished sending; also a refusal
    with server.client() as c:
        assert counters(c, session)[0] == 1


# -- duplicates, flush, products -------------------------------------------------
def test_duplicate_batch_is_acknowledged_and_not_applied_twice(http, run, session):
    batch = good_batch(run, "dup")
    first = http.post(f"/v1/sessions/{session}/batches", json=batch).json()
    again = http.post(f"/v1/sessions/{session}/batches", json=batch)
    assert again.status_code == 202
    assert again.json() == {**first, "duplicate": True}
    assert first["duplicate"] is False and first["scans"] == 10
    assert counters(http, session) == (2, 20, 20)
    st = http.post(f"/v1/sessions/{session}/flush").json()["status"]
    assert (st["odometry_processed"], st["scans_processed"], st["errors"]) == (20, 20, 0)
    assert len(http.get(f"/v1/sessions/{session}/trajectory").json()["poses"]) == 20

    changed = copy.deepcopy(batch)
    changed["scans"][0]["ranges"][0] += 0.01
    assert_problem(http.post(f"/v1/sessions/{session}/batches", json=changed), 409, "batch_id")


def test_flush_then_trajectory_follows_the_drive(http, run):
    sid = http.post("/v1/sessions", json={"name": "flush"}).json()["id"]
    for batch in sim_batches(run, per_batch=8):
        assert http.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
    flushed = http.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 60})
    assert flushed.status_code == 200
    st = flushed.json()["status"]
    assert st["state"] == "idle" and st["errors"] == 0
    assert st["scans_processed"] == st["scans_accepted"] == len(run.scans)
    assert st["batches_processed"] == st["batches_accepted"] == flushed.json()["processed_seq"]
    assert st["keyframes"] >= 1 and "optimiser" in st["pipeline"]

    traj = http.get(f"/v1/sessions/{sid}/trajectory", params={"covariance": True}).json()
    poses = np.array([[p["x"], p["y"], p["theta"]] for p in traj["poses"]])
    assert [p["stamp"] for p in traj["poses"]] == pytest.approx(run.stamps.tolist())
    # the map frame starts at the first odometry pose, which the simulator puts at the true start; the
    # service reaches 0.024 m at most on this short, low-noise drive (tests/test_replay_e2e.py tells
    # matching from odometry on longer ones)
    assert np.abs(poses[:, :2] - run.true_poses[:, :2]).max() < 0.03
    assert traj["covariance_available"] and len(traj["poses"][-1]["covariance"]) == 9


def test_ros_covariance_is_accepted(http, run, session):
    batch = good_batch(run, "ros-cov")
    cov6 = np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.002]).ravel().tolist()
    for odo in batch["odometry"]:
        odo["covariance"] = cov6
    resp = http.post(f"/v1/sessions/{session}/batches", json=batch)
    assert resp.status_code == 202, resp.text
    st = http.post(f"/v1/sessions/{session}/flush").json()["status"]
    assert st["errors"] == 0 and st["odometry_processed"] == 20


def test_a_retried_create_with_its_idempotency_key_gives_back_the_same_session(http):
    key = "create-lab-robot-7-0001"
    body = {"name": "idempotent", "config": {"fusion": "icp"}}
    first = http.post("/v1/sessions", json=body, headers={"Idempotency-Key": key})
    again = http.post("/v1/sessions", json=body, headers={"Idempotency-Key": key})
    assert first.status_code == again.status_code == 201, again.text
    assert again.json()["id"] == first.json()["id"] and again.headers["idempotent-replayed"] == "true"
    assert "idempotent-replayed" not in first.headers
    assert [s["name"] for s in http.get("/v1/sessions").json()["sessions"]].count("idempotent") == 1
    # the key names this request: another body under it is refused, naming the header
    other = http.post("/v1/sessions", json={"name": "something else"}, headers={"Idempotency-Key": key})
    assert_problem(other, 422, "Idempotency-Key")
    # once the session is deleted the key is free again
    assert http.delete(f"/v1/sessions/{first.json()['id']}").status_code == 204
    fresh = http.post("/v1/sessions", json=body, headers={"Idempotency-Key": key})
    assert fresh.status_code == 201 and fresh.json()["id"] != first.json()["id"]
    assert http.delete(f"/v1/sessions/{fresh.json()['id']}").status_code == 204


@pytest.mark.parametrize("key", ["", "x" * 256, "tab\there"])
def test_a_malformed_idempotency_key_is_refused(http, key):
    resp = http.post("/v1/sessions", json={"name": "bad-key"}, headers={"Idempotency-Key": key})
    assert_problem(resp, 400, "Idempotency-Key")


def test_flush_timeout_is_504(http, run):
    sid = http.post("/v1/sessions").json()["id"]
    for batch in sim_batches(run, per_batch=5):
        http.post(f"/v1/sessions/{sid}/batches", json=batch)
    resp = http.post(f"/v1/sessions/{sid}/flush", params={"timeout_s": 1e-6})
    if resp.status_code != 200:   # a very fast machine may finish within the microsecond
        assert resp.status_code == 504 and resp.json()["type"] == "/problems/flush-timeout"


def test_map_products(http, run, session):
    http.post(f"/v1/sessions/{session}/flush")
    png = http.get(f"/v1/sessions/{session}/map.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert float(png.headers["x-map-resolution"]) == pytest.approx(0.05)
    float(png.headers["x-map-origin-x"]), float(png.headers["x-map-origin-y"])
    coarse = http.get(f"/v1/sessions/{session}/map.png", params={"resolution": 0.2})
    assert float(coarse.headers["x-map-resolution"]) == pytest.approx(0.2)
    assert len(coarse.content) < len(png.content)
    assert http.get(f"/v1/sessions/{session}/map.png", params={"resolution": -1}).status_code == 422

    pgm = http.get(f"/v1/sessions/{session}/map.pgm")
    assert pgm.status_code == 200 and pgm.content[:2] == b"P5"
    yaml = http.get(f"/v1/sessions/{session}/map.yaml").text
    assert "image: map.pgm" in yaml and "resolution" in yaml

    head = http.head(f"/v1/sessions/{session}/map.png")
    assert head.status_code == 200 and head.headers["x-map-resolution"] and head.content == b""


def _cells(xy: np.ndarray, origin_xy, resolution_m: float, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) in a north-up image of map-frame points (n, 2)."""
    col = np.floor((xy[:, 0] - origin_xy[0]) / resolution_m).astype(int)
    row = height - 1 - np.floor((xy[:, 1] - origin_xy[1]) / resolution_m).astype(int)
    return row, col


def test_map_shows_free_occupied_and_unknown_cells_apart(http, run):
    """Free near-white (254), occupied black (0), unknown the grey 205 (graph.render): each where it belongs."""
    from PIL import Image

    sid = http.post("/v1/sessions", json={"name": "map-cells"}).json()["id"]
    for batch in sim_batches(run, per_batch=10):
        assert http.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
    assert http.post(f"/v1/sessions/{sid}/flush").status_code == 200
    png = http.get(f"/v1/sessions/{sid}/map.png")
    image = np.asarray(Image.open(io.BytesIO(png.content)).convert("L"))
    pgm = http.get(f"/v1/sessions/{sid}/map.pgm").content
    origin = (float(png.headers["x-map-origin-x"]), float(png.headers["x-map-origin-y"]))
    res = float(png.headers["x-map-resolution"])
    h, w = image.shape
    assert pgm.endswith(image.tobytes()), "map.pgm and map.png differ"
    assert set(np.unique(image)) == {0, 205, 254}, np.unique(image)

    # where the true beams went: their middles crossed free space, their ends hit walls,
    # and a little beyond an end, behind the wall, nothing was seen
    middles, ends, beyond = [], [], []
    for pose, scan in zip(run.true_poses, run.scans):
        r, a = scan.ranges[scan.valid], scan.angles[scan.valid] + pose[2]
        direction = np.column_stack([np.cos(a), np.sin(a)])
        middles.append(pose[:2] + 0.5 * r[:, None] * direction)
        ends.append(pose[:2] + r[:, None] * direction)
        beyond.append(pose[:2] + (r[:, None] + 0.2) * direction)
    middles, ends, beyond = (np.concatenate(x) for x in (middles, ends, beyond))

    rows, cols = _cells(middles, origin, res, h)
    # (the map holds the keyframes' beams only, and a cell needs a few misses to read free: most, not all)
    assert (image[rows, cols] == 254).mean() > 0.75, "free space is not white: is ray tracing on?"
    assert (image[rows, cols] == 0).mean() < 0.01
    rows, cols = _cells(ends, origin, res, h)
    near = np.min([image[np.clip(rows + dr, 0, h - 1), np.clip(cols + dc, 0, w - 1)]
                   for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=0)
    assert (near == 0).mean() > 0.85, "beam end points are not occupied (black)"
    behind_outer_wall = beyond[:, 1] < -0.1       # the south wall y = 0 has nothing behind it
    rows, cols = _cells(beyond[behind_outer_wall], origin, res, h)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    assert inside.sum() > 20
    assert (image[rows[inside], cols[inside]] == 205).mean() > 0.95, "unseen cells are not the unknown grey 205"
    assert (image == 254).mean() > 0.05 and (image == 205).mean() > 0.1 and (image == 0).mean() > 0.003


def test_tum_and_g2o_exports(http, run, session):
    http.post(f"/v1/sessions/{session}/flush")
    tum = http.get(f"/v1/sessions/{session}/trajectory", params={"format": "tum"})
    assert tum.status_code == 200 and tum.headers["content-type"].startswith("text/plain")
    rows = [line.split() for line in tum.text.splitlines() if line and not line.startswith("#")]
    assert len(rows) == 10 and all(len(r) == 8 for r in rows)
    assert float(rows[0][0]) == pytest.approx(run.stamps[0])
    g2o = http.get(f"/v1/sessions/{session}/graph.g2o")
    assert g2o.status_code == 200 and "VERTEX_SE2" in g2o.text


def test_health_and_docs(http):
    assert http.get("/healthz").json()["status"] == "ok"
    spec = http.get("/openapi.json").json()
    assert "/v1/sessions/{session_id}/batches" in spec["paths"]
    assert "BatchIn" in spec["components"]["schemas"] and "Problem" in spec["components"]["schemas"]
    assert http.get("/docs").status_code == 200
    resp = http.get("/v1/nothing-here")
    assert resp.status_code == 404 and resp.json()["status"] == 404
