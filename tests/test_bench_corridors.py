"""``cairn bench corridors``: the simulator's bare ring corridor, scored against its truth."""
from __future__ import annotations

import json

import pytest

from cairn.clients.cli import main


def test_cairn_bench_corridors_prints_a_row_per_run_and_ends_with_a_json_line(capsys):
    # 1.2 laps: back in the first corridor without reaching a corner again, so every loop closed
    # there is a heading-only loop from a wide search
    assert main(["bench", "corridors", "--drives", "1.2", "--levels", "medium", "--seeds", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    header, row = lines[0].split(), lines[1].split()
    assert header[:4] == ["drive", "level", "seed", "ate"] and row[:3] == ["1.2", "medium", "1"]
    ate, odometry, loops, searches = float(row[3]), float(row[5]), int(row[6]), int(row[7])
    assert odometry > 3.0 and ate < 0.25 and loops > 0 and searches > 0, row
    summary = json.loads(lines[-1])
    assert summary["1.2/medium"]["mean_ate_m"] == pytest.approx(ate, abs=5e-4)


def test_an_unknown_drive_is_refused_by_name():
    with pytest.raises(SystemExit, match="--drives: 2.0 not one of 1.3, 1.2, narrow-1.3, narrow-2.2, dead-end"):
        main(["bench", "corridors", "--drives", "2.0"])
