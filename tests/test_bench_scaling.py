"""cairn bench scaling, shortened: a table per drive, verdicts, and a last JSON line with the windows."""
from __future__ import annotations

import json

from cairn.clients.cli import main


def test_a_shortened_scaling_run_prints_windows_verdicts_and_json(capsys):
    assert main(["bench", "scaling", "--scale", "0.02"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    report = json.loads(out[-1])
    hour, lidar = report["hour"], report["lidar"]
    assert hour["scans"] == 720 and lidar["scans"] == 288           # 2 % of 36,000 and of 14,400
    assert len(hour["windows"]) == 6 and sum(w["scans"] for w in hour["windows"]) == hour["scans"]
    assert all(w["keyframes"] > 0 and w["ms_per_scan"] > 0 for w in hour["windows"])
    assert not hour["verdict"]["after_lap"] and hour["verdict"]["time_ratio"] > 0
    assert 0 < lidar["verdict"]["core_share"] < 1
    assert any(line.startswith("verdict: ") and "time_ratio" in line for line in out)
    assert any(line.startswith("lidar: 288 scans at 40 Hz, 1081 beams") for line in out)
