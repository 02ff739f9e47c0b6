"""API keys and per-key limits, against the real server on loopback (keys from CAIRN_API_KEYS).

Also the limits that protect one client from another: sessions per key, a session's
backlog (429 + Retry-After), a body that arrives too slowly (408).
"""
from __future__ import annotations

import asyncio
import base64
import sqlite3
import threading

import httpx
import pytest
from conftest import LiveServer
from localisation_helpers import floor_map_files
from server_helpers import scan_json, sim_batches, sim_run

from cairn.clients.client import CairnClient, ClientError
from cairn.bench.sim import l_shaped_floor
from cairn.server.errors import SessionBacklogged
from cairn.server.limits import BodySizeLimit
from cairn.server.manager import SessionManager
from cairn.server.schemas import BatchIn
from cairn.server.settings import Settings, hash_api_key
from cairn.server.store import SqliteStore

KEY_A = "key-a-0123456789abcdef"
KEY_B = "key-b-fedcba9876543210"
MAX_SESSIONS = 3


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("auth") / "cairn-data",
                   env={"CAIRN_API_KEYS": f"{KEY_A}, {KEY_B}", "CAIRN_MAX_SESSIONS_PER_KEY": str(MAX_SESSIONS)})
    s.start()
    yield s
    s.stop()


def as_key(server, key: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return server.client(headers=headers)


@pytest.fixture(scope="module")
def a_session(server):
    """A session of key A holding one batch."""
    with as_key(server, KEY_A) as a:
        sid = a.post("/v1/sessions", json={"name": "secret-name-of-a"}).json()["id"]
        assert a.post(f"/v1/sessions/{sid}/batches", json=sim_batches(sim_run(10), per_batch=10)[0]).status_code == 202
    return sid


@pytest.mark.parametrize("headers, challenge", [
    ({}, 'Bearer realm="cairn"'),
    ({"Authorization": "Bearer not-a-key-of-this-service"}, 'Bearer realm="cairn", error="invalid_token"'),
    ({"Authorization": f"Basic {KEY_A}"}, 'Bearer realm="cairn"'),
    ({"Authorization": "Bearer"}, 'Bearer realm="cairn"'),
])
@pytest.mark.parametrize("method, path", [("GET", "/v1/sessions"), ("POST", "/v1/sessions"),
                                          ("GET", "/v1/sessions/abc/trajectory"), ("GET", "/v1/nowhere")])
def test_without_a_valid_key_is_401_problem(server, headers, challenge, method, path):
    with server.client(headers=headers) as c:
        r = c.request(method, path, json={} if method == "POST" else None)
    assert r.status_code == 401
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.headers["www-authenticate"] == challenge
    assert r.json()["type"] == "/problems/unauthorized"


def test_401_comes_before_the_body_is_read(server):
    # an unauthenticated client cannot make the server buffer or parse anything
    with server.client() as c:
        r = c.post("/v1/sessions/abc/batches", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 401


def test_health_metrics_and_docs_stay_open(server):
    with server.client() as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/metrics").status_code == 200
        spec = c.get("/openapi.json")
        assert spec.status_code == 200
        assert "HTTPBearer" in spec.json()["components"]["securitySchemes"]


def test_a_session_belongs_to_the_key_that_created_it(server, a_session):
    with as_key(server, KEY_A) as a, as_key(server, KEY_B) as b:
        assert a.get(f"/v1/sessions/{a_session}").status_code == 200
        assert a_session in [s["id"] for s in a.get("/v1/sessions").json()["sessions"]]
        assert a_session not in [s["id"] for s in b.get("/v1/sessions").json()["sessions"]]


OTHER_KEYS_REQUESTS = [
    ("GET", ""), ("DELETE", ""), ("GET", "/trajectory"), ("GET", "/trajectory?format=tum"),
    ("GET", "/map.png"), ("HEAD", "/map.png"), ("GET", "/map.yaml"), ("GET", "/graph.g2o"), ("GET", "/lines"),
    ("GET", "/spots"), ("POST", "/flush?timeout_s=1"), ("POST", "/batches"),
]


@pytest.mark.parametrize("method, suffix", OTHER_KEYS_REQUESTS)
def test_another_keys_session_is_404_like_an_unknown_one(server, a_session, method, suffix):
    unknown = "f" * len(a_session)
    batch = sim_batches(sim_run(10, seed=1), per_batch=10, prefix="intruder")[0]
    with as_key(server, KEY_B) as b:
        body = batch if method == "POST" and suffix == "/batches" else None
        theirs = b.request(method, f"/v1/sessions/{a_session}{suffix}", json=body)
        nobody = b.request(method, f"/v1/sessions/{unknown}{suffix}", json=body)
    assert theirs.status_code == nobody.status_code == 404
    # the same reply, byte for byte once the id asked for is blanked out: nothing about the session leaks
    assert theirs.content.replace(a_session.encode(), b"ID") == nobody.content.replace(unknown.encode(), b"ID")
    assert b"secret-name-of-a" not in theirs.content
    drop = {"date", "x-request-id"}
    assert ({k: v for k, v in theirs.headers.items() if k not in drop}
            == {k: v for k, v in nobody.headers.items() if k not in drop})
    with as_key(server, KEY_A) as a:   # and the owner's session is untouched
        st = a.get(f"/v1/sessions/{a_session}").json()["status"]
        assert st["batches_accepted"] == 1


def test_the_python_client_sends_its_key(server):
    with CairnClient(server.url, api_key=KEY_B) as cairn:
        sid = cairn.create_session("from-client")["id"]
        assert sid in [s["id"] for s in cairn.list_sessions()]
        cairn.delete_session(sid)
    with CairnClient(server.url, retries=0) as anonymous, pytest.raises(ClientError) as refused:
        anonymous.list_sessions()
    assert refused.value.status == 401


def test_sessions_per_key_are_limited_and_deleting_frees_a_place(server, a_session):
    with as_key(server, KEY_A) as a, as_key(server, KEY_B) as b:
        held = len(a.get("/v1/sessions").json()["sessions"])
        made = [a.post("/v1/sessions").json()["id"] for _ in range(MAX_SESSIONS - held)]
        refused = a.post("/v1/sessions")
        assert refused.status_code == 422 and refused.json()["type"] == "/problems/session-limit"
        assert b.post("/v1/sessions").status_code == 201       # the limit is per key
        assert a.delete(f"/v1/sessions/{made[-1]}").status_code == 204
        assert a.post("/v1/sessions").status_code == 201


def test_keys_are_stored_hashed_never_in_clear(server, a_session):
    db = sqlite3.connect(server.data_dir / "cairn.sqlite3")
    try:
        owners = {row[0] for row in db.execute("SELECT owner FROM sessions")}
    finally:
        db.close()
    assert hash_api_key(KEY_A) in owners
    for path in server.data_dir.iterdir():
        assert KEY_A.encode() not in path.read_bytes() and KEY_B.encode() not in path.read_bytes()


def test_short_keys_are_refused_at_start():
    with pytest.raises(ValueError, match="shorter than 16"):
        Settings(api_keys="tiny")
    assert not Settings().auth_enabled and Settings(api_keys=f"{KEY_A},").api_key_hashes == (hash_api_key(KEY_A),)
    assert KEY_A not in repr(Settings(api_keys=KEY_A))


def test_a_database_without_owners_opens_and_its_sessions_are_open_modes(tmp_path):
    """A file from before auth (schema 2, no owner column) migrates on open; its sessions belong to no key."""
    path = tmp_path / "v2.sqlite3"
    db = sqlite3.connect(path)
    db.executescript("""
        CREATE TABLE sessions (id TEXT PRIMARY KEY, name TEXT NOT NULL, config TEXT NOT NULL, created REAL NOT NULL,
            deleted INTEGER NOT NULL DEFAULT 0, batches INTEGER NOT NULL DEFAULT 0,
            odometry INTEGER NOT NULL DEFAULT 0, scans INTEGER NOT NULL DEFAULT 0,
            last_odometry_stamp REAL, last_scan_stamp REAL, wheels INTEGER NOT NULL DEFAULT 0,
            imu INTEGER NOT NULL DEFAULT 0, last_wheels_stamp REAL, last_imu_stamp REAL);
        INSERT INTO sessions (id, name, config, created) VALUES ('old', 'old', '{}', 0.0);
        PRAGMA user_version=2;""")
    db.close()
    store = SqliteStore(path)
    try:
        [old] = store.list_sessions()
        assert (old.id, old.owner) == ("old", None)
        mine = store.create_session("new", "new", {}, owner=hash_api_key(KEY_A))
        assert store.get_session("new").owner == mine.owner == hash_api_key(KEY_A)
    finally:
        store.close()
    manager = SessionManager(SqliteStore(path), lambda config: _BlockingPipeline(threading.Event()))
    manager.start()
    try:
        assert not manager.owned_by("old", hash_api_key(KEY_A))   # hidden once keys are on
        assert manager.owned_by("new", hash_api_key(KEY_A)) and not manager.owned_by("new", hash_api_key(KEY_B))
        assert [r.id for r in manager.list(owner=hash_api_key(KEY_A), all_owners=False)] == ["new"]
        assert {r.id for r in manager.list()} == {"old", "new"}   # open mode sees everything
    finally:
        manager.stop()


class _BlockingPipeline:
    """A pipeline whose first odometry message blocks until ``release`` is set."""

    def __init__(self, release: threading.Event):
        self.release = release

    def add_odometry(self, *args):
        self.release.wait(10.0)

    def add_scan(self, *args):
        pass

    def snapshot(self, with_covariance=False):
        from cairn.graph.snapshot import Snapshot

        return Snapshot.empty((0.0, 0.0, 0.0))

    def status(self):
        return {}


def test_a_backlogged_session_answers_429_with_retry_after(tmp_path):
    release = threading.Event()
    manager = SessionManager(SqliteStore(tmp_path / "s.sqlite3"), lambda config: _BlockingPipeline(release),
                             max_pending_batches=2)
    manager.start()
    try:
        sid = manager.create("slow", None).id
        batch = lambda i: BatchIn.model_validate(  # noqa: E731
            {"batch_id": f"b{i}", "odometry": [{"stamp": float(i), "x": 0, "y": 0, "theta": 0}]})
        manager.append(sid, batch(1))
        manager.append(sid, batch(2))
        with pytest.raises(SessionBacklogged) as refused:
            manager.append(sid, batch(3))
        assert refused.value.status == 429 and refused.value.headers["Retry-After"] == "1"
        assert manager.metrics.value("batches_backlogged") == 1
        release.set()
        assert manager.worker(sid).flush(10.0)
        assert manager.append(sid, batch(3)).seq == 3    # room again once the worker caught up
    finally:
        release.set()
        manager.stop()


def test_a_body_slower_than_the_timeout_is_408():
    async def never_finishes():
        await asyncio.sleep(3600)

    async def app(scope, receive, send):   # pragma: no cover - must not be reached
        raise AssertionError("the app saw a body that never finished")

    sent = []

    async def send(message):
        sent.append(message)

    async def receive():
        if not sent and not hasattr(receive, "once"):
            receive.once = True
            return {"type": "http.request", "body": b'{"batch_id": ', "more_body": True}
        await never_finishes()

    limit = BodySizeLimit(app, max_body_bytes=1000, body_timeout_s=0.2)
    scope = {"type": "http", "method": "POST", "headers": [], "path": "/v1/sessions/x/batches"}
    asyncio.run(asyncio.wait_for(limit(scope, receive, send), timeout=5))
    assert sent[0]["status"] == 408
    assert b"body-timeout" in sent[1]["body"]


# -- stored maps and /localize across keys ---------------------------------------------------------
def _make_room(client: httpx.Client, keep: str | None = None) -> None:
    """Delete the key's sessions (but ``keep``): the tests above leave some, and the key may hold only MAX_SESSIONS."""
    for s in client.get("/v1/sessions").json()["sessions"]:
        if s["id"] != keep:
            assert client.delete(f"/v1/sessions/{s['id']}").status_code == 204


def test_another_keys_maps_and_localisation_sessions_are_404_like_unknown_ones(server):
    run = sim_run(10)
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    with as_key(server, KEY_A) as a, as_key(server, KEY_B) as b:
        _make_room(b)
        owned = b.post("/v1/sessions", json={"name": "b-mapping"}).json()["id"]
        assert b.post(f"/v1/sessions/{owned}/batches", json=sim_batches(run, per_batch=10)[0]).status_code == 202
        assert b.post(f"/v1/sessions/{owned}/flush", params={"timeout_s": 60}).status_code == 200
        made = b.post("/v1/maps", json={"name": "b-floor", "pgm_base64": base64.b64encode(pgm).decode(),
                                        "yaml": yaml})
        assert made.status_code == 201, made.text
        map_id = made.json()["id"]
        loc = b.post("/v1/sessions", json={"name": "b-loc", "map": {"map_id": map_id}})
        assert loc.status_code == 201, loc.text
        loc_id = loc.json()["id"]
        scan = scan_json(run.scans[0])
        # A cannot read B's map, localise in it or in B's session, or make a map of B's session
        unknown_map = "m" + "f" * 12
        theirs, nobody = a.get(f"/v1/maps/{map_id}"), a.get(f"/v1/maps/{unknown_map}")
        assert theirs.status_code == nobody.status_code == 404
        assert theirs.content.replace(map_id.encode(), b"ID") == nobody.content.replace(unknown_map.encode(), b"ID")
        assert b"b-floor" not in theirs.content
        in_their_map = a.post("/v1/sessions", json={"map": {"map_id": map_id}})
        assert in_their_map.status_code == 404, in_their_map.text
        assert in_their_map.json()["type"] == "/problems/unknown-map"
        of_their_session = a.post("/v1/sessions", json={"map": {"session_id": owned}})
        assert of_their_session.status_code == 404, of_their_session.text
        assert of_their_session.json()["type"] == "/problems/unknown-session"
        localize = a.post(f"/v1/sessions/{loc_id}/localize", json={"scan": scan, "pose": {"x": 2, "y": 1}})
        assert localize.status_code == 404 and localize.json()["type"] == "/problems/unknown-session"
        # while B may do all of it
        assert b.get(f"/v1/maps/{map_id}").json()["name"] == "b-floor"
        mine = b.post(f"/v1/sessions/{loc_id}/localize", json={"scan": scan, "pose": {"x": 2, "y": 1}})
        assert mine.status_code in (200, 422), mine.text
        assert b.delete(f"/v1/sessions/{loc_id}").status_code == 204
        own = b.post("/v1/sessions", json={"name": "b-own-map", "map": {"session_id": owned}})
        assert own.status_code == 201, own.text
        _make_room(b)


def test_idempotency_keys_belong_to_the_api_key(server, a_session):
    with as_key(server, KEY_A) as a, as_key(server, KEY_B) as b:
        _make_room(a, keep=a_session)
        _make_room(b)
        mine = a.post("/v1/sessions", json={"name": "same"}, headers={"Idempotency-Key": "shared-k1"})
        theirs = b.post("/v1/sessions", json={"name": "same"}, headers={"Idempotency-Key": "shared-k1"})
        assert mine.status_code == theirs.status_code == 201, (mine.text, theirs.text)
        assert mine.json()["id"] != theirs.json()["id"] and "idempotent-replayed" not in theirs.headers
        assert b.post("/v1/sessions", json={"name": "same"},
                      headers={"Idempotency-Key": "shared-k1"}).json()["id"] == theirs.json()["id"]
        _make_room(a, keep=a_session)
        _make_room(b)
