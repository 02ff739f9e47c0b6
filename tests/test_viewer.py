"""The live viewer and the API docs in a real headless Chromium (Debian's ``chromium``, driven by Playwright).

Against the real server on loopback with API keys on: the page asks for the key once and
sends it as a header (never in a URL), follows a replay of a ROS bag as it runs (Server-Sent
Events), draws walls where the service's PNG has them, shows a clicked pose's stamp and
covariance; /docs renders Swagger UI; no request leaves the service. Skipped without
/usr/bin/chromium (``.ci/run`` installs it) or without the ``playwright`` package.
"""
from __future__ import annotations

import base64
import io
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import LiveServer
from PIL import Image
from ros_bags import write_bag

from cairn.clients.client import CairnClient
from cairn.clients.rosbag import read_ros_bag
from cairn.bench.sim import l_shaped_floor, simulate_run

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} absent (apt-get install chromium)")
playwright_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")

KEY = "viewer-key-0123456789abcdef"
SCREENSHOT = Path("/tmp/cairn-viewer.png")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
TIMEOUT_MS = 20000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("viewer") / "cairn-data", env={"CAIRN_API_KEYS": KEY})
    s.start()
    yield s
    s.stop()


@pytest.fixture
def page(tmp_path, server):
    """A fresh Chromium profile; every request the page makes is recorded, any off loopback refused."""
    with playwright_api.sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1100, "height": 700})
        requests, outside = [], []

        def route(r):
            if r.request.url.startswith(server.url):
                requests.append((r.request.url, r.request.headers))
                r.continue_()
            else:
                outside.append(r.request.url)
                r.abort()

        context.route("**/*", route)
        page = context.pages[0] if context.pages else context.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        page.requests, page.outside = requests, outside
        try:
            yield page
        finally:
            context.close()


def viewer_state(page) -> dict:
    return page.evaluate("""() => { const s = window.cairnViewer; const c = document.getElementById('map');
        return {view: s.view, snapshot: s.snapshot && {version: s.snapshot.version, keyframes: s.snapshot.keyframes,
                settled: s.snapshot.settled, stamps: s.snapshot.keyframe_stamps, poses: s.snapshot.keyframe_poses},
                grid: s.grid && s.grid.version, width: c.width, height: c.height,
                ratio: window.devicePixelRatio || 1}; }""")


def canvas_gray(page) -> np.ndarray:
    url = page.evaluate("() => document.getElementById('map').toDataURL('image/png')")
    png = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.uint8)


def test_viewer_follows_a_replay_and_draws_the_map(server, page, tmp_path):
    run = simulate_run(l_shaped_floor(), 120, np.random.default_rng(0), "medium", scan_period_s=0.4,
                       n_beams=180, base2laser=(0.2, 0.0, 0.0), start_stamp_s=1000.0)
    drive = read_ros_bag(write_bag(tmp_path / "drive.mcap", run, "plain-mcap"))
    with CairnClient(server.url, api_key=KEY) as client:
        sid = client.create_session("live", drive.session_config())["id"]

    # The page asks for the key once (a 401 opens the dialog), then uses it as a header
    page.goto(f"{server.url}/viewer#session={sid}")
    page.wait_for_selector("#key-dialog[open]")
    page.fill("#key-input", KEY)
    with_key = len(page.requests)
    page.click("#key-save")
    page.wait_for_function("() => document.getElementById('live').classList.contains('on')")

    # A replay at a robot's pace: the page must change while batches arrive
    def replay():
        lo = -np.inf
        with CairnClient(server.url, api_key=KEY) as c:
            for k, start in enumerate(range(0, len(drive.scans), 10)):
                chunk = drive.scans[start:start + 10]
                hi = chunk[-1]["stamp"] if start + 10 < len(drive.scans) else np.inf
                c.post_batch(sid, f"live-{k}", odometry=[m for m in drive.odometry if lo < m["stamp"] <= hi],
                             scans=chunk)
                lo = hi
                time.sleep(0.25)

    replaying = threading.Thread(target=replay)
    replaying.start()
    seen = set()
    while replaying.is_alive():
        state = viewer_state(page)
        if state["snapshot"]:
            seen.add((state["snapshot"]["version"], state["snapshot"]["keyframes"]))
        time.sleep(0.1)
    replaying.join()
    keyframe_counts = sorted({k for _, k in seen})
    assert len(keyframe_counts) >= 3, f"the page saw only {sorted(seen)} while the replay ran"

    with CairnClient(server.url, api_key=KEY) as client:
        client.flush(sid)
        reply = client._request("GET", f"/v1/sessions/{sid}/map.png")
        final = client.get_session(sid)["status"]
    page.wait_for_function("() => { const s = window.cairnViewer; return s.snapshot && s.snapshot.settled"
                           f" && s.snapshot.keyframes === {final['keyframes']} && s.grid"
                           " && s.grid.version === s.snapshot.version; }")
    page.click("#fit")

    # The drawn walls are the PNG's: every dark map cell is dark on the canvas, and the other way round
    for layer in ("trajectory", "loops", "lines", "spots"):
        page.uncheck(f"input[data-layer={layer}]")
    state, drawn = viewer_state(page), canvas_gray(page)
    png = np.asarray(Image.open(io.BytesIO(reply.content)).convert("L"), dtype=np.uint8)
    x0, y0 = float(reply.headers["X-Map-Origin-X"]), float(reply.headers["X-Map-Origin-Y"])
    res = float(reply.headers["X-Map-Resolution"])
    view = state["view"]
    rows, cols = np.nonzero(png < 80)
    wx, wy = x0 + (cols + 0.5) * res, y0 + (png.shape[0] - rows - 0.5) * res
    px = np.round(state["width"] / 2 + (wx - view["cx"]) * view["scale"]).astype(int)
    py = np.round(state["height"] / 2 - (wy - view["cy"]) * view["scale"]).astype(int)
    inside = (px >= 0) & (px < drawn.shape[1]) & (py >= 0) & (py < drawn.shape[0])
    assert inside.mean() > 0.99, "fit leaves walls outside the canvas"
    assert rows.size > 300 and (drawn[py[inside], px[inside]] < 80).mean() > 0.97
    dark_y, dark_x = np.nonzero(drawn < 80)
    col = np.floor((view["cx"] + (dark_x + 0.5 - state["width"] / 2) / view["scale"] - x0) / res).astype(int)
    row = png.shape[0] - 1 - np.floor((view["cy"] - (dark_y + 0.5 - state["height"] / 2) / view["scale"] - y0)
                                      / res).astype(int)
    ok = (row >= 0) & (row < png.shape[0]) & (col >= 0) & (col < png.shape[1])
    assert ok.all() and (png[row, col] < 80).mean() > 0.97, "the canvas has walls the PNG does not"

    # A click on a keyframe shows its stamp and covariance
    page.check("input[data-layer=trajectory]")
    k = len(state["snapshot"]["poses"]) // 2
    x, y, _ = state["snapshot"]["poses"][k]
    ratio = state["ratio"]
    box = page.locator("#map").bounding_box()
    page.mouse.click(box["x"] + (state["width"] / 2 + (x - view["cx"]) * view["scale"]) / ratio,
                     box["y"] + (state["height"] / 2 - (y - view["cy"]) * view["scale"]) / ratio)
    page.wait_for_selector("#pose >> text=σ x")
    assert page.inner_text("#pose-stamp") == f"{state['snapshot']['stamps'][k]:.3f} s"
    for layer in ("loops", "lines", "spots"):
        page.check(f"input[data-layer={layer}]")
    page.screenshot(path=str(tmp_path / "viewer.png"))
    shutil.copy(tmp_path / "viewer.png", SCREENSHOT)

    # The key went only as a header, never in a URL; nothing was fetched from outside the service
    assert page.evaluate("() => sessionStorage.getItem('cairn.apiKey')") == KEY
    assert not [u for u, _ in page.requests if KEY in u]
    api = [(u, h) for u, h in page.requests[with_key:] if "/v1/" in u]
    assert {u.split("/v1/")[1].split("?")[0].split("/")[-1] for u, _ in api} >= {"sessions", "events", "map.png",
                                                                                  "lines", "spots", "trajectory"}
    assert all(h.get("authorization") == f"Bearer {KEY}" for _, h in api)
    assert page.outside == []


def test_docs_render_offline(server, page):
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".swagger-ui .info .title >> text=Cairn")
    assert page.locator(".opblock").count() > 10
    page.goto(f"{server.url}/redoc")
    page.wait_for_selector("text=Factor-graph 2D laser SLAM over HTTP")
    assert page.outside == [], page.outside
