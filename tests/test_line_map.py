"""The vector line map: walls of a simulated room as landmarks, its GeoJSON, /lines and map.png?overlay=lines."""
from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
from PIL import Image

from cairn.bench.sim import square_room, simulate_run
from cairn.frontends.pose2d import wrap_angle
from cairn.graph.line_map import line_map_from_snapshot, to_geojson
from cairn.graph.pipeline import SlamPipeline
from server_helpers import sim_batches
from worlds import feed_run

WALL_TOL_M = 0.03
WALL_TOL_RAD = math.radians(1.0)


@pytest.fixture(scope="module")
def room_run():
    return simulate_run(square_room(), 250, np.random.default_rng(0), "low")


@pytest.fixture(scope="module")
def room_landmarks(room_run):
    pipeline = SlamPipeline()
    feed_run(pipeline, room_run)
    return line_map_from_snapshot(pipeline.snapshot())


def wall_line(wall) -> tuple[np.ndarray, float]:
    """Unit normal (2,) and offset c of the wall's line n·p = c (map frame)."""
    a, b = np.asarray(wall[:2], float), np.asarray(wall[2:], float)
    d = (b - a) / np.linalg.norm(b - a)
    n = np.array([-d[1], d[0]])
    return n, float(n @ a)


def on_wall(lm, wall) -> bool:
    """The landmark's line is the wall's within a few cm at both ends and about 1 degree."""
    n, c = wall_line(wall)
    lm_n = np.array([math.cos(lm.alpha), math.sin(lm.alpha)])
    angle = abs(float(wrap_angle(math.atan2(lm_n[1], lm_n[0]) - math.atan2(n[1], n[0]))))
    angle = min(angle, math.pi - angle)
    return angle <= WALL_TOL_RAD and bool(np.all(np.abs(lm.endpoints @ n - c) <= WALL_TOL_M))


def test_one_landmark_per_wall_on_the_true_line(room_run, room_landmarks):
    # The estimate's map frame is the first pose's, which the simulator starts at the truth
    walls = room_run.plan.walls
    long_landmarks = [lm for lm in room_landmarks if np.linalg.norm(lm.endpoints[1] - lm.endpoints[0]) > 2.0]
    assert len(long_landmarks) == len(walls)
    for wall in walls:
        matches = [lm for lm in long_landmarks if on_wall(lm, wall)]
        assert len(matches) == 1, f"wall {wall}: {len(matches)} landmarks on it"
        # and it spans most of the wall
        length = np.linalg.norm(matches[0].endpoints[1] - matches[0].endpoints[0])
        assert length > 0.8 * np.linalg.norm(wall[2:] - wall[:2])


def test_line_map_is_deterministic(room_run, room_landmarks):
    pipeline = SlamPipeline()
    feed_run(pipeline, room_run)
    again = line_map_from_snapshot(pipeline.snapshot())
    assert [(lm.id, lm.rho, lm.alpha) for lm in again] == [(lm.id, lm.rho, lm.alpha) for lm in room_landmarks]


def assert_valid_geojson(collection: dict, n_features: int | None = None) -> None:
    assert collection["type"] == "FeatureCollection"
    assert collection["properties"]["frame"] == "map" and collection["properties"]["units"] == "m"
    if n_features is not None:
        assert len(collection["features"]) == n_features
    for feature in collection["features"]:
        assert feature["type"] == "Feature"
        assert feature["geometry"]["type"] == "LineString"
        coords = feature["geometry"]["coordinates"]
        assert len(coords) >= 2 and all(len(p) == 2 and all(math.isfinite(v) for v in p) for p in coords)
        props = feature["properties"]
        assert {"id", "rho", "alpha", "endpoints", "observations", "covariance"} <= props.keys()
        assert np.asarray(props["covariance"]).shape == (2, 2)
        assert props["rho"] >= 0 and -math.pi <= props["alpha"] < math.pi and props["observations"] >= 1
        assert props["endpoints"] == coords


def test_geojson_is_valid_and_round_trips_through_json(room_landmarks):
    collection = json.loads(json.dumps(to_geojson(room_landmarks)))
    assert_valid_geojson(collection, len(room_landmarks))
    assert [f["properties"]["id"] for f in collection["features"]] == [lm.id for lm in room_landmarks]


def test_empty_map_gives_empty_collection():
    assert_valid_geojson(to_geojson([]), 0)


# -- over HTTP ------------------------------------------------------------------

@pytest.fixture
def room_session(module_server, room_run):
    with module_server.client() as http:
        sid = http.post("/v1/sessions", json={"name": "lines"}).json()["id"]
        for batch in sim_batches(room_run, per_batch=50):
            assert http.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
        assert http.post(f"/v1/sessions/{sid}/flush").status_code == 200
        yield http, sid


def test_lines_and_overlay_over_http(room_session):
    http, sid = room_session
    resp = http.get(f"/v1/sessions/{sid}/lines")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("application/geo+json")
    collection = resp.json()
    assert_valid_geojson(collection)
    assert len(collection["features"]) >= 4

    png = http.get(f"/v1/sessions/{sid}/map.png", params={"overlay": "lines"})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    image = Image.open(io.BytesIO(png.content))
    assert image.mode == "RGB"
    rgb = np.asarray(image).astype(int)
    red = (rgb[..., 0] > 180) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)
    assert red.sum() > 100   # four 8 m walls at 5 cm per pixel
    plain = Image.open(io.BytesIO(http.get(f"/v1/sessions/{sid}/map.png").content))
    assert plain.mode == "L"   # the cache keeps the two apart


def test_unknown_overlay_is_422_naming_the_field(room_session):
    http, sid = room_session
    resp = http.get(f"/v1/sessions/{sid}/map.png", params={"overlay": "walls"})
    assert resp.status_code == 422
    assert resp.headers["content-type"].startswith("application/problem+json")
    assert "overlay" in [e["field"] for e in resp.json()["errors"]]


def test_lines_of_unknown_session_is_404(module_server):
    with module_server.client() as http:
        resp = http.get("/v1/sessions/doesnotexist/lines")
    assert resp.status_code == 404 and resp.json()["type"] == "/problems/unknown-session"


def test_render_draws_segments_in_colour():
    from cairn.graph.occupancy import OccupancyGrid
    from cairn.graph.render import render_png

    grid = OccupancyGrid.unknown(np.zeros(2), (40, 40), 0.05)
    png = render_png(grid, segments=[[[0.2, 1.0], [1.8, 1.0]]])
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    red_rows = np.flatnonzero(((rgb[..., 0] > 180) & (rgb[..., 1] < 80)).any(axis=1))
    assert red_rows.size and abs(red_rows.mean() - (40 - 1.0 / 0.05)) <= 1.5   # y = 1 m, north up
    with pytest.raises(ValueError, match="segments"):
        render_png(grid, segments=np.zeros((3, 2)))
