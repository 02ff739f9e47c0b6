"""Localisation in a stored map (graph.localisation) on the simulator: tracking, X1SMSM, global, the store."""
from __future__ import annotations

import math
import sqlite3
import time

import numpy as np
import pytest

from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.frontends.pose2d import compose
from cairn.graph.config import SessionConfig
from cairn.graph.localisation import LocalisationPipeline, localise_globally, match_scan
from cairn.graph.localisation_map import LocalisationMap
from cairn.server.errors import UnknownMap
from cairn.server.map_store import get_map
from cairn.server.store import SCHEMA_VERSION, MapRecord, SqliteStore
from localisation_helpers import floor_grid, floor_map_files, panoramic_scans, position_rmse


def localisation_config(**loc) -> SessionConfig:
    return SessionConfig.model_validate({"localisation": {"map_id": "test", **loc}})


def test_tracks_a_drifting_run_far_better_than_odometry():
    plan = l_shaped_floor()
    run = simulate_run(plan, 150, np.random.default_rng(0), "high")
    lmap = LocalisationMap(floor_grid(plan.walls))
    x0 = run.true_poses[0]
    cfg = localisation_config(initial_pose={"x": x0[0], "y": x0[1], "theta": x0[2]})
    pipeline = LocalisationPipeline(cfg.model_copy(update={"base2laser": cfg.base2laser.model_copy(
        update=dict(zip("xy", run.base2laser[:2]), theta=run.base2laser[2]))}), lmap)
    for t, odom, scan in zip(run.stamps, run.odom_poses, run.scans):
        pipeline.add_odometry(t, odom)
        pipeline.add_scan(scan)
    snap = pipeline.snapshot()
    assert len(snap.stamps) == len(run.scans) and snap.covariances.shape == (150, 3, 3)
    est, odo = position_rmse(snap.poses, run.true_poses), position_rmse(run.odom_poses, run.true_poses)
    assert est < 0.05 and est < 0.2 * odo, (est, odo)
    assert pipeline.status()["localisation"]["matches_used"] >= 140


def test_panoramic_scans_are_matched_by_x1smsm():
    walls = l_shaped_floor().walls
    rng = np.random.default_rng(1)
    truth = np.array([3.0, 5.0, 0.4])
    scan = panoramic_scans(walls, [truth], [0.0], rng)[0]
    lmap = LocalisationMap(floor_grid(walls))
    t0 = time.perf_counter()
    m = match_scan(lmap, scan, np.zeros(3), truth + np.array([0.15, -0.1, 0.3]),
                   localisation_config(matcher="x1smsm").localisation)
    assert time.perf_counter() - t0 < 2.0
    assert m.matcher == "x1smsm" and m.usable, m.quality
    assert np.hypot(*(m.pose[:2] - truth[:2])) < 0.05 and abs(m.pose[2] - truth[2]) < math.radians(1.5), m.pose


def test_auto_matches_panoramic_scans_by_icp_and_by_x1smsm_where_icp_cannot():
    walls = l_shaped_floor().walls
    truth = np.array([3.0, 5.0, 0.4])
    scan = panoramic_scans(walls, [truth], [0.0], np.random.default_rng(1))[0]
    lmap = LocalisationMap(floor_grid(walls))
    auto = localisation_config().localisation
    near = match_scan(lmap, scan, np.zeros(3), truth + np.array([0.15, -0.1, 0.3]), auto)
    assert near.matcher == "icp" and near.usable, near.quality
    assert np.hypot(*(near.pose[:2] - truth[:2])) < 0.05 and abs(near.pose[2] - truth[2]) < math.radians(1.0)
    # ICP cannot be used when the scan is no longer what the map holds at the guess
    strict = localisation_config(min_inlier_ratio=0.999).localisation
    assert not match_scan(lmap, scan, np.zeros(3), truth, localisation_config(min_inlier_ratio=0.999, matcher="icp").localisation).usable
    far = match_scan(lmap, scan, np.zeros(3), truth + np.array([0.15, -0.1, 0.3]), strict)
    assert far.matcher == "x1smsm" and far.usable, far.quality
    assert np.hypot(*(far.pose[:2] - truth[:2])) < 0.05


def test_global_localisation_without_a_hypothesis():
    walls = l_shaped_floor().walls
    truth = np.array([9.0, 5.0, -1.0])                                    # room B
    scan = panoramic_scans(walls, [truth], [0.0], np.random.default_rng(2))[0]
    lmap = LocalisationMap(floor_grid(walls))
    m = localise_globally(lmap, scan, np.zeros(3), localisation_config(global_spacing_m=1.0,
                                                                        global_headings=1).localisation)
    assert np.hypot(*(m.pose[:2] - truth[:2])) < 0.1 and abs(m.pose[2] - truth[2]) < math.radians(2), m.pose


def test_without_a_fix_global_localisation_is_tried_again_and_the_robot_found_later():
    """A robot started blind (its first scans see almost nothing: a door, a person in front of the
    laser) is not left at the best guess of a bad scan: it searches again until a scan fixes it."""
    walls = l_shaped_floor().walls
    truth = np.array([[9.0, 5.0, -1.0]] * 12)                       # room B, standing still
    rng = np.random.default_rng(4)
    scans = panoramic_scans(walls, truth, np.arange(12.0), rng)
    for k in range(6):                                               # the first six blinded
        ranges = np.full_like(scans[k].ranges, scans[k].range_max)
        ranges[:12] = 0.4
        scans[k] = type(scans[k])(**{**scans[k].__dict__, "ranges": ranges})
    lmap = LocalisationMap(floor_grid(walls))
    pipeline = LocalisationPipeline(localisation_config(global_spacing_m=1.0, global_headings=4,
                                                        global_retry_scans=3), lmap)
    for k, scan in enumerate(scans):
        pipeline.add_odometry(float(k), np.zeros(3))
        pipeline.add_scan(scan)
    status = pipeline.status()["localisation"]
    assert status["searching"] is False and status["global_fix_scan"] in (6, 7, 8), status
    assert status["global_localisations"] == 1 + status["global_fix_scan"] // 3, status
    pose = pipeline.snapshot().poses[-1]
    assert np.hypot(*(pose[:2] - truth[0, :2])) < 0.1 and abs(pose[2] - truth[0, 2]) < math.radians(2), pose


def test_a_kidnapped_robot_is_taken_as_lost_and_found_again():
    """Carried from room A to room B with the odometry standing still: its scans stop matching the
    map where it believes it is, and after ``lost_after_scans`` of them it is searched for again."""
    walls = l_shaped_floor().walls
    truth = np.array([[3.0, 5.0, 0.4]] * 5 + [[9.0, 5.0, -1.0]] * 20)
    scans = panoramic_scans(walls, truth, np.arange(25.0), np.random.default_rng(5))
    lmap = LocalisationMap(floor_grid(walls))
    pipeline = LocalisationPipeline(localisation_config(initial_pose={"x": 3.0, "y": 5.0, "theta": 0.4},
                                                        lost_after_scans=6, global_spacing_m=1.0,
                                                        global_headings=4), lmap)
    for k, scan in enumerate(scans):
        pipeline.add_odometry(float(k), np.zeros(3))
        pipeline.add_scan(scan)
    status = pipeline.status()["localisation"]
    assert status["relocalisations"] == 1 and status["global_localisations"] == 1, status
    assert status["global_fix_scan"] == 11 and not status["searching"], status     # 5 + 6 scans unmatched
    pose = pipeline.snapshot().poses[-1]
    assert np.hypot(*(pose[:2] - truth[-1, :2])) < 0.1 and abs(pose[2] - truth[-1, 2]) < math.radians(2), pose


def test_icp_match_of_a_180_degree_scan_has_a_covariance():
    plan = l_shaped_floor()
    run = simulate_run(plan, 3, np.random.default_rng(3), "none")
    lmap = LocalisationMap(floor_grid(plan.walls))
    truth = run.true_poses[1]
    m = match_scan(lmap, run.scans[1], run.base2laser, compose(truth, [0.1, -0.08, 0.05]),
                   localisation_config().localisation)
    assert m.matcher == "icp" and m.usable
    assert np.hypot(*(m.pose[:2] - truth[:2])) < 0.05
    assert np.all(np.linalg.eigvalsh(m.covariance) > 0)


def test_store_migration_keeps_old_files_and_adds_maps(tmp_path):
    path = tmp_path / "old.sqlite3"
    db = sqlite3.connect(path)   # a schema-3 file: sessions and batches, no maps table
    db.executescript("""
        CREATE TABLE sessions (id TEXT PRIMARY KEY, name TEXT NOT NULL, config TEXT NOT NULL, created REAL NOT NULL,
            deleted INTEGER NOT NULL DEFAULT 0, batches INTEGER NOT NULL DEFAULT 0, odometry INTEGER NOT NULL DEFAULT 0,
            scans INTEGER NOT NULL DEFAULT 0, last_odometry_stamp REAL, last_scan_stamp REAL,
            wheels INTEGER NOT NULL DEFAULT 0, imu INTEGER NOT NULL DEFAULT 0, last_wheels_stamp REAL,
            last_imu_stamp REAL, owner TEXT);
        CREATE TABLE batches (session_id TEXT NOT NULL REFERENCES sessions(id), seq INTEGER NOT NULL,
            batch_id TEXT NOT NULL, payload TEXT NOT NULL, digest TEXT NOT NULL, received REAL NOT NULL,
            n_odometry INTEGER NOT NULL, n_scans INTEGER NOT NULL, PRIMARY KEY (session_id, seq),
            UNIQUE (session_id, batch_id));
        INSERT INTO sessions (id, name, config, created) VALUES ('s1', 'old', '{}', 1.0);
        PRAGMA user_version=3;""")
    db.close()
    store = SqliteStore(path)
    assert [s.id for s in store.list_sessions()] == ["s1"]
    pgm, yaml = floor_map_files(l_shaped_floor().walls)
    store.create_map(MapRecord("m1", "floor", 2.0, pgm, yaml, [[0, 0, 1, 0]], "upload", owner="key-a"))
    store.close()
    reopened = SqliteStore(path)
    record = reopened.get_map("m1")
    assert record.pgm == pgm and record.yaml == yaml and record.segments == [[0, 0, 1, 0]]
    assert get_map(reopened, "m1", "key-a").id == "m1"
    with pytest.raises(UnknownMap):
        get_map(reopened, "m1", "key-b")                 # another key's map is unknown to it
    with pytest.raises(UnknownMap):
        reopened.get_map("absent")
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    reopened.close()


def test_a_wheel_slip_is_caught_by_matching_the_scan_against_the_previous_one():
    # The wheels report 0.3 m of forward motion the robot did not make, halfway along the corridor
    plan = l_shaped_floor()
    run = simulate_run(plan, 120, np.random.default_rng(5), "low")
    slip = 60
    odom = run.odom_poses.copy()
    odom[slip:, :2] += 0.3 * np.column_stack([np.cos(odom[slip - 1, 2]), np.sin(odom[slip - 1, 2])])
    lmap = LocalisationMap(floor_grid(plan.walls))
    x0 = run.true_poses[0]
    errors, counters = {}, {}
    for scan_to_scan in (True, False):
        cfg = localisation_config(initial_pose={"x": x0[0], "y": x0[1], "theta": x0[2]}, scan_to_scan=scan_to_scan)
        pipeline = LocalisationPipeline(cfg, lmap)
        for t, o, scan in zip(run.stamps, odom, run.scans):
            pipeline.add_odometry(t, o)
            pipeline.add_scan(scan)
        poses = pipeline.snapshot().poses
        errors[scan_to_scan] = float(np.hypot(*(poses[slip, :2] - run.true_poses[slip, :2])))
        counters[scan_to_scan] = pipeline.status()["localisation"]["scan_matches"]
    # Odometry alone puts the prediction 0.3 m off, and the map match does not pull it back here
    assert errors[True] < 0.06 and errors[False] > 0.15, errors
    assert counters[True] >= 110 and counters[False] == 0


def test_global_localisation_keeps_to_its_ray_budget(monkeypatch):
    """A hypothesis grid far too fine for the budget is coarsened until it fits, and still localises."""
    import cairn.graph.localisation as loc

    walls = l_shaped_floor().walls
    truth = np.array([9.0, 5.0, -1.0])
    scan = panoramic_scans(walls, [truth], [0.0], np.random.default_rng(2))[0]
    lmap = LocalisationMap(floor_grid(walls))
    counted = []
    real = LocalisationMap.hypotheses
    monkeypatch.setattr(LocalisationMap, "hypotheses",
                        lambda self, spacing, headings: counted.append(len(h := real(self, spacing, headings))) or h)
    m = localise_globally(lmap, scan, np.zeros(3), localisation_config(global_spacing_m=0.05, global_headings=1,
                                                                        max_global_rays=2.0e7).localisation)
    n_beams = 358
    assert n_beams * (2 * counted[-1] + loc.REGISTRATION_MAP_SCANS * 5) <= 2.0e7 < n_beams * 2 * counted[0]
    assert np.hypot(*(m.pose[:2] - truth[:2])) < 0.2, m.pose


def test_a_scan_too_fine_for_any_panoramic_grid_is_refused():
    from cairn.frontends.errors import FrontendError
    from cairn.frontends.x1smsm import close_scan

    with pytest.raises(FrontendError, match="beams on the circle"):
        close_scan(np.ones(10), 0.0, 1e-7, 30.0)
