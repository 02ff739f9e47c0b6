"""Schemathesis against the service's own OpenAPI, served by the real server on loopback.

Each operation gets requests generated from the spec — valid ones (positive) and
ones that break it (negative) — half of them aimed at a real session holding
real measurements, so the handlers behind the 404 are reached too. Checks: no
5xx, every status is documented, and every reply matches its documented media
type and schema. Budget: ``EXAMPLES`` per operation and mode (the whole module
runs in well under a minute); ``derandomize`` keeps it deterministic. A second, lighter pass
runs against a server with API keys on (its spec documents 401 and the Bearer scheme), with the
key and without it (then everything but /healthz and /metrics must be a 401).
"""
from __future__ import annotations

import pytest
import schemathesis
from conftest import LiveServer
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from schemathesis.generation import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from server_helpers import sim_batches, sim_run

from cairn.server.app import create_app
from cairn.server.settings import Settings

EXAMPLES = 40
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]

# Operations and modes, read from the app's own spec at collection time (no server needed for that);
# negative data needs something to break: a body or a typed query parameter (any string is a valid session id)
_SPEC = create_app(Settings()).openapi()["paths"]


def _breakable(op: dict) -> bool:
    return "requestBody" in op or any(p["in"] != "path" for p in op.get("parameters", []))


def _streams(op: dict) -> bool:
    """An event stream never ends, so no reply to validate: tests/test_events.py covers it."""
    return "text/event-stream" in op.get("responses", {}).get("200", {}).get("content", {})


CASES = sorted((path, method.upper(), mode) for path, item in _SPEC.items() for method, op in item.items()
               for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)
               if (mode is GenerationMode.POSITIVE or _breakable(op)) and not _streams(op))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("fuzz") / "cairn-data",
                   env={"CAIRN_MAX_SESSIONS_PER_KEY": "10000", "CAIRN_MAX_SESSIONS": "10000"})
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def schema(server):
    return schemathesis.openapi.from_url(f"{server.url}/openapi.json")


@pytest.fixture(scope="module")
def real_session(server):
    """A session holding two processed batches: maps, trajectory and graph have content."""
    with server.client() as c:
        sid = c.post("/v1/sessions", json={"name": "fuzz-target"}).json()["id"]
        for batch in sim_batches(sim_run(20, seed=6), per_batch=10):
            assert c.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
        assert c.post(f"/v1/sessions/{sid}/flush").status_code == 200
    return sid


@pytest.mark.parametrize("path, method, mode", CASES, ids=[f"{m} {p} {g}" for p, m, g in CASES])
def test_no_server_errors_and_replies_match_the_spec(server, schema, real_session, path, method, mode):
    operation = schema[path][method]
    strategies = [operation.as_strategy(generation_mode=mode)]
    if "{session_id}" in path and method != "DELETE":
        strategies.append(operation.as_strategy(generation_mode=mode, path_parameters={"session_id": real_session}))

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=st.one_of(strategies))
    def fuzz(case):
        case.call_and_validate(base_url=server.url, checks=CHECKS, timeout=30)

    fuzz()
    assert server.running, f"the server died:\n{server.log()[-3000:]}"


def test_the_server_survived_and_its_session_is_intact(server, real_session):
    with server.client() as c:
        assert c.get("/healthz").status_code == 200
        status = c.get(f"/v1/sessions/{real_session}").json()["status"]
    # every fuzzed batch aimed at the real session was either refused or stamped after its log
    assert status["scans_processed"] >= 20


KEY = "fuzz-key-0123456789abcdef"


@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("fuzz-keys") / "cairn-data",
                   env={"CAIRN_API_KEYS": KEY, "CAIRN_MAX_SESSIONS_PER_KEY": "10000",
                        "CAIRN_MAX_SESSIONS": "10000"})
    s.start()
    yield s
    s.stop()


@pytest.mark.parametrize("with_key", [True, False], ids=["with-key", "without-key"])
def test_with_api_keys_on_too(keyed_server, with_key):
    """The keyed service's own spec (401 documented, Bearer scheme): valid requests with and without the key."""
    schema = schemathesis.openapi.from_url(f"{keyed_server.url}/openapi.json")
    headers = {"Authorization": f"Bearer {KEY}"} if with_key else {}
    statuses = []
    for path, method, mode in CASES:
        if mode is not GenerationMode.POSITIVE:
            continue
        operation = schema[path][method]

        @settings(max_examples=6, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy())
        def fuzz(case):
            response = case.call(base_url=keyed_server.url, headers=headers, timeout=30)
            case.validate_response(response, checks=CHECKS, headers=headers)
            statuses.append(response.status_code)
            if not with_key and path not in ("/healthz", "/metrics"):
                assert response.status_code == 401, (method, path, response.status_code)

        fuzz()
    assert keyed_server.running, keyed_server.log()[-3000:]
    if with_key:   # the key let requests through: sessions were created, some read
        assert 201 in statuses and statuses.count(401) == 0
