"""Observability against the real server: /metrics in Prometheus text, X-Request-ID, structured log lines."""
from __future__ import annotations

import json
import re

import pytest
from conftest import LiveServer
from server_helpers import sim_batches, sim_run

from cairn.server.logs import JsonFormatter, LogfmtFormatter
from cairn.server.metrics import Metrics

SAMPLE = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{(?:[a-zA-Z_]\w*="(?:[^"\\]|\\.)*",?)*\})? (-?[0-9.e+]+|NaN|\+Inf)$')


def parse_metrics(text: str) -> dict[str, float]:
    """'name{labels}' -> value; every line must be a comment or a well-formed sample."""
    samples = {}
    for line in text.splitlines():
        if line.startswith("# HELP ") or line.startswith("# TYPE "):
            continue
        m = SAMPLE.match(line)
        assert m, f"not Prometheus text: {line!r}"
        samples[m.group(1) + (m.group(2) or "")] = float(m.group(3))
    return samples


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("metrics") / "cairn-data")
    s.start()
    yield s
    s.stop()


def test_metrics_count_batches_scans_and_requests(server):
    run = sim_run(30, seed=2)
    batches = sim_batches(run, per_batch=10)
    with server.client() as c:
        before = parse_metrics(c.get("/metrics").text)
        sid = c.post("/v1/sessions").json()["id"]
        for batch in batches:
            assert c.post(f"/v1/sessions/{sid}/batches", json=batch).status_code == 202
        assert c.post(f"/v1/sessions/{sid}/batches", json=batches[0]).json()["duplicate"]
        assert c.post(f"/v1/sessions/{sid}/flush").status_code == 200
        reply = c.get("/metrics")
    assert reply.headers["content-type"].startswith("text/plain; version=0.0.4")
    after = parse_metrics(reply.text)

    def grew(name):
        return after[name] - before.get(name, 0.0)

    assert grew("cairn_batches_accepted_total") == 3 and grew("cairn_batches_duplicate_total") == 1
    assert grew("cairn_scans_accepted_total") == 30
    assert grew("cairn_batches_processed_total") == 3 and grew("cairn_scans_processed_total") == 30
    assert grew("cairn_optimisation_seconds_total") > 0 and grew("cairn_optimiser_updates_total") > 0
    assert "cairn_loop_closures_accepted_total" in after and after["cairn_queue_depth_batches"] == 0
    assert after["cairn_sessions"] >= 1 and after["cairn_process_peak_resident_memory_bytes"] > 10e6
    route = 'method="POST",route="/v1/sessions/{session_id}/batches"'
    assert after[f'cairn_http_requests_total{{{route},status="202"}}'] >= 4
    assert after[f'cairn_http_request_duration_seconds_count{{{route}}}'] >= 4
    assert after[f'cairn_http_request_duration_seconds_bucket{{{route},le="+Inf"}}'] >= 4
    # bounded labels: a route template, never a session id
    assert sid not in reply.text


def test_request_id_is_echoed_or_assigned_and_logged(server):
    with server.client() as c:
        sid = c.post("/v1/sessions", headers={"X-Request-ID": "robot-7.req-42"}).json()["id"]
        given = c.get(f"/v1/sessions/{sid}", headers={"X-Request-ID": "robot-7.req-43"})
        assigned = c.get(f"/v1/sessions/{sid}")
        insane = c.get("/healthz", headers={"X-Request-ID": "two words\"and quotes"})
    assert given.headers["x-request-id"] == "robot-7.req-43"
    assert re.fullmatch(r"[0-9a-f]{32}", assigned.headers["x-request-id"])
    assert re.fullmatch(r"[0-9a-f]{32}", insane.headers["x-request-id"])
    lines = [line for line in server.log().splitlines() if "request_id=robot-7.req-43" in line]
    assert len(lines) == 1, server.log()[-2000:]
    fields = dict(re.findall(r'(\w+)=("(?:[^"\\]|\\.)*"|\S+)', lines[0]))
    assert fields["session_id"] == sid and fields["status"] == "200" and fields["method"] == "GET"
    assert fields["route"] == "/v1/sessions/{session_id}" and float(fields["duration_ms"]) >= 0


def test_log_formatters_write_one_parsable_line():
    import logging

    record = logging.LogRecord("cairn.test", logging.INFO, __file__, 1, 'said "hi" to %s', ("you",), None)
    record.request_id, record.session_id, record.status = "r1", "s1", 202
    as_json = json.loads(JsonFormatter().format(record))
    assert as_json["msg"] == 'said "hi" to you' and as_json["status"] == 202 and as_json["session_id"] == "s1"
    logfmt = LogfmtFormatter().format(record)
    assert "\n" not in logfmt and 'msg="said \\"hi\\" to you"' in logfmt and "request_id=r1" in logfmt


def test_metrics_render_escapes_labels():
    m = Metrics()
    m.observe_request("GET", 'odd"route\\', 200, 0.003)
    text = m.render({"cairn_sessions": ("live sessions", 2)})
    parsed = parse_metrics(text)
    assert parsed['cairn_http_requests_total{method="GET",route="odd\\"route\\\\",status="200"}'] == 1
    assert parsed["cairn_sessions"] == 2


HTTP_METHODS = {"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT", "other"}


def test_made_up_methods_do_not_grow_the_metrics(server):
    with server.client() as c:
        c.request("BREW", "/healthz")
        before = len(c.get("/metrics").text)
        for k in range(300):
            assert c.request(f"M{k:04d}XYZ", "/healthz").status_code == 405
            c.request(f"Q{k:04d}", f"/nowhere/{k}")
        text = c.get("/metrics").text
    labels = set(re.findall(r'method="([^"]*)"', text))
    assert labels <= HTTP_METHODS, sorted(labels - HTTP_METHODS)[:5]
    assert len(text) < before + 2000, (before, len(text))   # a few new counts, no new series per method
    assert parse_metrics(text)['cairn_http_requests_total{method="other",route="/healthz",status="405"}'] >= 300
