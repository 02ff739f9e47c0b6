"""``cairn bench load`` on a small scale: it drives robots concurrently, counts errors, reads the memory of
the server and of the processes under it."""
from __future__ import annotations

import json
import os
import subprocess

from conftest import LiveServer

from cairn.clients.cli import main
from cairn.bench.load import bench_load, peak_rss_mb, tree_pss_mb

KEY = "load-key-0123456789abcdef"


def test_robots_against_a_running_server_with_a_key(tmp_path):
    server = LiveServer(tmp_path / "cairn-data", env={"CAIRN_API_KEYS": KEY})
    server.start()
    try:
        report = bench_load(robots=3, scans=20, url=server.url, per_batch=5, speedup=20.0, map_every=2,
                            api_key=KEY, server_pid=server._proc.pid, n_beams=90)
    finally:
        server.stop()
    assert report["errors"] == 0
    assert (report["batch_posts"], report["map_gets"]) == (12, 6)
    assert report["scans_acknowledged"] == report["scans_processed"] == 60
    assert 0 < report["post_p50_ms"] <= report["post_p99_ms"] <= report["post_max_ms"]
    assert report["server_peak_rss_mb"] > 50
    # every session runs in the server's own process: no child processes under it
    assert report["peak_processes"] == 1
    assert report["total_peak_pss_mb"] > 50


def test_wrong_key_counts_as_errors(tmp_path):
    server = LiveServer(tmp_path / "cairn-data", env={"CAIRN_API_KEYS": KEY})
    server.start()
    try:
        report = bench_load(robots=2, scans=5, url=server.url, speedup=50.0, api_key="not-" + KEY)
    finally:
        server.stop()
    assert report["errors"] == 2 and report["batch_posts"] == 0


def test_the_command_starts_its_own_server_and_ends_with_json(capsys):
    assert main(["bench", "load", "--robots", "2", "--scans", "10", "--speedup", "20", "--map-every", "1",
                 "--beams", "60"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    report = json.loads(lines[-1])
    assert report["robots"] == 2 and report["errors"] == 0 and report["map_gets"] == 4
    assert report["server_peak_rss_mb"] > 50
    assert any(line.startswith("batch POST") for line in lines)


def test_peak_rss_of_an_unknown_process_is_none():
    assert peak_rss_mb(None) is None and peak_rss_mb(2 ** 22 + 12345) is None


def test_the_memory_of_a_process_tree_counts_every_process_under_it():
    alone = tree_pss_mb(os.getpid())
    assert alone is not None and alone[0] > 10
    child = subprocess.Popen(["sleep", "5"])
    try:
        with_child = tree_pss_mb(os.getpid())
        assert with_child[1] == alone[1] + 1
    finally:
        child.kill()
        child.wait()
    assert tree_pss_mb(None) is None and tree_pss_mb(2 ** 22 + 12345) is None
