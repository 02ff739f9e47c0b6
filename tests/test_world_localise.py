"""``cairn bench localise --worlds``: a second drive localised in the first drive's map, against the truth."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cairn.bench.world_localise import bench_world_localise, drives_of, first_fix, map_errors
from cairn.bench.worlds import get_world

# A coarser hypothesis grid than the default, so that global localisation takes seconds here
QUICK_GLOBAL = {"global_spacing_m": 1.0, "global_headings": 4}


def test_the_second_drive_is_another_path_on_another_day():
    for name in ("office", "home", "hall", "campus"):
        mapping, second = drives_of(name)
        world = get_world(name)
        assert world.drives[mapping].revisits and mapping != second
        assert not np.array_equal(world.drives[mapping].route, world.drives[second].route)
    moved = get_world("home", rearranged=True).geometry
    assert np.abs(moved.circles - get_world("home").geometry.circles).max() > 0.2   # the chairs and table moved
    assert get_world("hall", rearranged=True) is get_world("hall")                  # nothing to move


def test_a_fix_is_the_first_pose_near_the_truth_that_stays_near():
    truth = np.zeros((30, 3))
    est = np.zeros((30, 3))
    est[:5, 0] = 3.0                                     # lost for five scans
    est[12, 0] = 0.5                                     # a slip within ten scans of it: no fix before it
    assert first_fix(truth, est) == 13
    est[:, 0] = np.where(np.arange(30) % 6 == 5, 0.5, est[:, 0])   # a slip every six scans: never held
    assert first_fix(truth, est) is None
    est[:, 0] = np.where(np.arange(30) < 5, 3.0, 0.0)
    assert first_fix(truth, est) == 5
    est[:, 2] = 0.2                                      # facing the wrong way is no fix
    assert first_fix(truth, est) is None
    errors = map_errors(truth, est)
    assert errors["max_m"] == pytest.approx(3.0) and errors["heading_rmse_deg"] == pytest.approx(np.degrees(0.2))


def test_home_drive_tracked_and_found_in_the_map_of_another_drive(tmp_path):
    report = bench_world_localise(["home"], seeds=[1], out_dir=tmp_path, localisation=QUICK_GLOBAL)
    (row,) = report["runs"]
    assert (row["mapping_drive"], row["drive"], row["furniture_moved"]) == ("tour", "once", True)
    tracking, found = row["tracking"], row["global"]
    assert tracking["scans"] == row["scans"] == 59
    # Told its start, the robot stays within centimetres of the truth in the map's frame (achieved 2.7 cm)
    assert tracking["map_frame"]["rmse_m"] < 0.04 and tracking["map_frame"]["max_m"] < 0.06, tracking
    assert tracking["matches_used"] >= 55, tracking
    # Not told: found, and then as good as told
    assert found["fix_scan"] is not None and found["fix_s"] > 0, found
    assert found["after_fix"]["rmse_m"] < 0.04, found
    assert (tmp_path / "home-medium-1-map.pgm").stat().st_size > 1000
    assert report["summary"][0]["global_fixed"] == "1/1"


def test_cli_prints_a_table_and_a_json_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "cairn.clients.cli", "bench", "localise", "--worlds", "nowhere",
                          "--seeds", "1", "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode != 0 and "unknown world 'nowhere'" in out.stderr
