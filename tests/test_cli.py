"""The cairn command: argument handling, error reporting, and ``cairn serve`` answering on loopback."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from cairn.clients.cli import UsageError, build_parser, default_session_name, main, parse_config

REPO_ROOT = Path(__file__).resolve().parents[1]


def repo_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    env.update(extra)
    return env


def test_default_session_names():
    assert default_session_name("/data/intel-corrected.log.gz") == "intel-corrected"
    assert default_session_name("sim.log") == "sim"


def test_parse_config_inline_file_and_errors(tmp_path):
    assert parse_config(None) is None
    assert parse_config('{"fusion": "icp"}') == {"fusion": "icp"}
    path = tmp_path / "c.json"
    path.write_text('{"map": {"resolution_m": 0.1}}')
    assert parse_config(str(path)) == {"map": {"resolution_m": 0.1}}
    with pytest.raises(UsageError, match="neither inline JSON"):
        parse_config(str(tmp_path / "absent.json"))
    with pytest.raises(UsageError, match="not valid JSON"):
        parse_config("{nope")


def test_cli_reports_errors_without_a_traceback(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "absent.log"), "--url", "http://127.0.0.1:9"]) == 1
    assert "no such CARMEN log" in capsys.readouterr().err


def test_replay_flags_parse():
    args = build_parser().parse_args(["replay", "in.log", "--url", "http://h:1", "--max-range", "50",
                                      "--batch-size", "40", "--tum", "o.tum", "--map", "o.png", "--quiet"])
    assert (args.log, args.url, args.max_range, args.batch_size, args.tum, args.map, args.quiet) == \
        ("in.log", "http://h:1", 50.0, 40, "o.tum", "o.png", True)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["replay", "in.log", "--url", "http://h:1", "--batch-size", "0"])


def test_replay_and_export_find_the_local_service_or_cairn_url(monkeypatch):
    monkeypatch.delenv("CAIRN_URL", raising=False)
    assert build_parser().parse_args(["replay", "in.log"]).url == "http://127.0.0.1:8000"
    monkeypatch.setenv("CAIRN_URL", "http://robot-gw:9000")
    assert build_parser().parse_args(["replay", "in.log"]).url == "http://robot-gw:9000"
    assert build_parser().parse_args(["export", "lab", "--tum", "t.tum"]).url == "http://robot-gw:9000"


@pytest.mark.parametrize("module", ["cairn.clients.client", "cairn.clients.cli"])
def test_importing_the_client_or_the_cli_loads_no_server_and_no_gtsam(module):
    code = (f"import sys, {module}; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('fastapi', 'uvicorn', 'gtsam') "
            "or m.startswith('cairn.server')); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=repo_env(), check=True)


def test_cairn_serve_answers_healthz(tmp_path):
    from conftest import free_port

    port = free_port()
    # the port comes from CAIRN_PORT, the data dir from the flag
    proc = subprocess.Popen([sys.executable, "-m", "cairn.clients.cli", "serve", "--data-dir", str(tmp_path / "data")],
                            cwd=REPO_ROOT, env=repo_env(CAIRN_PORT=str(port)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, "cairn serve exited"
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "cairn serve not healthy after 60 s"
            time.sleep(0.1)
        assert (tmp_path / "data").is_dir()
    finally:
        proc.terminate()
        proc.wait(timeout=15)
