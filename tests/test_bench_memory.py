"""``cairn bench memory``: a server of its own, warmed up, and what a session's replay adds to it."""
from __future__ import annotations

import json
import math

import numpy as np

from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.clients.carmen import CarmenScan, write_carmen_log
from cairn.clients.cli import main


def test_a_session_adds_only_its_own_memory_to_the_warmed_up_server(tmp_path, capsys):
    run = simulate_run(l_shaped_floor(), 300, np.random.default_rng(3), "medium", n_beams=180, fov_rad=math.pi)
    log = tmp_path / "l-floor.log"
    write_carmen_log(log, [CarmenScan(stamp=float(t), ranges=s.ranges, odom=o, reference=r)
                           for t, s, o, r in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)])
    assert main(["bench", "memory", str(log)]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["sessions"] == 1
    assert "replayed 300 scans" in report["replays"][0]
    assert report["idle_mb"] > 100                      # the interpreter, numpy, GTSAM, the kernels
    # what the session wrote (heap): 5.6 MiB on this log. Its PSS is not the figure to hold here: it
    # moves with what other processes on the machine map of the same libraries (under the parallel
    # suite it went from 14.2 MiB added to 0.1 MiB less than idle)
    assert 0 < report["added_written_mb"] < 8.0
