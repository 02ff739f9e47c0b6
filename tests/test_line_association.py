"""Line association (seed 000 §3.2): ids persist across nearby poses, new walls get new ids, the LUT chains."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cairn.bench.sim import drive_route, l_shaped_floor
from cairn.frontends.line_association import AssociationParams, LineMap, segment_distance
from cairn.frontends.lines import LineSegment, transform_segment
from test_lines import ROOMS, line_error, polygon_walls, scan_segments, wall_line

POSE_COV = np.diag([0.02 ** 2, 0.02 ** 2, math.radians(1.0) ** 2])


def frame_in_map(walls, pose, rng, **scan_options) -> list[LineSegment]:
    """One scan's segments carried into the map frame at the (true) pose."""
    return [transform_segment(s, pose) for s in scan_segments(walls, pose, rng, **scan_options)]


def wall_of(seg: LineSegment, walls: np.ndarray) -> int:
    """Index of the wall the map-frame segment lies on: on its line, overlapping it most."""
    def score(wall):
        d_rho, d_alpha = line_error(seg, *wall_line(wall))
        t = seg.direction
        s_wall, s_seg = np.sort(wall.reshape(2, 2) @ t), np.sort(seg.endpoints @ t)
        overlap = min(s_wall[1], s_seg[1]) - max(s_wall[0], s_seg[0])
        return (d_rho > 0.1 or d_alpha > math.radians(2.0), -overlap)
    return min(range(len(walls)), key=lambda i: score(walls[i]))


def test_the_same_walls_from_two_nearby_poses_get_the_same_ids():
    vertices, pose = ROOMS["hexagon"]
    walls = polygon_walls(vertices)
    rng = np.random.default_rng(0)
    line_map = LineMap()
    first = frame_in_map(walls, pose, rng)
    ids0 = line_map.observe(first, POSE_COV, pose)
    moved = np.asarray(pose) + (0.3, -0.2, math.radians(5.0))
    second = frame_in_map(walls, moved, rng)
    ids1 = line_map.observe(second, POSE_COV, moved)
    assert len(line_map) == len(walls) == len(ids0)
    by_wall0 = {wall_of(first[j], walls): i for j, i in ids0.items()}
    by_wall1 = {wall_of(second[j], walls): i for j, i in ids1.items()}
    assert by_wall0 == by_wall1
    assert all(lm.n_observations == 2 for lm in line_map.landmarks)


def test_a_new_wall_gets_a_new_id_and_the_others_keep_theirs():
    vertices, pose = ROOMS["rectangle"]
    walls = polygon_walls(vertices)
    rng = np.random.default_rng(1)
    line_map = LineMap()
    ids0 = line_map.observe(frame_in_map(walls, pose, rng), POSE_COV, pose)
    # A cabinet's front appears in the room's middle, 1.5 m wide
    cabinet = np.array([[4.0, 2.5, 4.0, 1.0]])
    with_cabinet = np.vstack([walls, cabinet])
    frame = frame_in_map(with_cabinet, pose, rng)
    ids1 = line_map.observe(frame, POSE_COV, pose)
    new = [j for j, i in ids1.items() if i not in ids0.values()]
    assert len(new) == 1 and wall_of(frame[new[0]], with_cabinet) == len(walls)
    assert ids1[new[0]] == len(walls)   # ids are handed out in order
    assert len(line_map) == len(walls) + 1


def physical_walls(walls: np.ndarray) -> np.ndarray:
    """Walls with collinear pieces that touch end to end joined (a floor plan may list one wall in parts)."""
    out = [w.copy() for w in np.asarray(walls, float)]
    joined = True
    while joined:
        joined = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i].reshape(2, 2), out[j].reshape(2, 2)
                d = a[1] - a[0]
                collinear = all(abs(d[0] * (p - a[0])[1] - d[1] * (p - a[0])[0]) < 1e-9 for p in b)
                touching = min(np.hypot(*(p - q)) for p in a for q in b) < 1e-9
                if collinear and touching:
                    pts = np.vstack([a, b])
                    s = (pts - a[0]) @ d
                    out[i] = np.concatenate([pts[s.argmin()], pts[s.argmax()]])
                    del out[j]
                    joined = True
                    break
            if joined:
                break
    return np.array(out)


def _overlap_m(a: LineSegment, b: LineSegment) -> float:
    t = a.direction
    sa, sb = np.sort(a.endpoints @ t), np.sort(b.endpoints @ t)
    return min(sa[1], sb[1]) - max(sa[0], sb[0])


def test_the_lookup_table_chains_ids_through_frames_along_a_corridor():
    """Table 1: a wall seen in two adjacent frames keeps its id; no landmark mixes two walls."""
    plan = l_shaped_floor()
    walls = physical_walls(plan.walls)
    rng = np.random.default_rng(2)
    line_map = LineMap()
    poses = drive_route(plan.route, plan.closed, 40, period_s=0.6)
    frames, walls_of = [], []
    for pose in poses:
        frame = frame_in_map(plan.walls, pose, rng, n_beams=360, max_range_m=6.0)
        line_map.observe(frame, POSE_COV, pose)
        frames.append(frame)
        walls_of.append([wall_of(seg, walls) for seg in frame])
    table = line_map.lookup_table
    assert len(table) == len(poses)
    chained = 0
    for k in range(1, len(frames)):
        for j, seg in enumerate(frames[k]):
            for i, prev in enumerate(frames[k - 1]):
                if walls_of[k][j] == walls_of[k - 1][i] and _overlap_m(prev, seg) > 0.3:
                    assert table[k][j] == table[k - 1][i], (k, j, i)
                    chained += 1
    assert chained > 100
    walls_of_landmark: dict[int, set[int]] = {}
    for k, frame_table in enumerate(table):
        for j, lm_id in frame_table.items():
            walls_of_landmark.setdefault(lm_id, set()).add(walls_of[k][j])
    mixed = {lm_id: w for lm_id, w in walls_of_landmark.items() if len(w) > 1}
    assert not mixed, mixed
    # Long-lived landmarks sit on their wall
    for lm in line_map.landmarks:
        if lm.n_observations >= 5:
            d_rho, d_alpha = line_error(lm.as_segment(), *wall_line(walls[wall_of(lm.as_segment(), walls)]))
            assert d_rho < 0.02 and d_alpha < math.radians(0.5)


def test_the_mahalanobis_gate_uses_the_pose_uncertainty():
    wall = LineSegment(2.0, 0.0, np.array([[2.0, -1.0], [2.0, 1.0]]), np.diag([1e-6, 1e-6]), 100)
    shifted = LineSegment(2.15, 0.0, np.array([[2.15, -1.0], [2.15, 1.0]]), np.diag([1e-6, 1e-6]), 100)
    tight = LineMap(AssociationParams(floor_sigma_rho_m=0.01))
    tight.observe([wall], None)
    assert tight.observe([shifted], np.diag([1e-4, 1e-4, 1e-6]))[0] == 1         # 15 cm at σ 1 cm: new
    loose = LineMap(AssociationParams(floor_sigma_rho_m=0.01))
    loose.observe([wall], None)
    assert loose.observe([shifted], np.diag([0.1 ** 2, 0.1 ** 2, 1e-6]))[0] == 0  # σ 10 cm: same wall


def test_segments_extend_a_landmarks_extent():
    cov = np.diag([1e-4, 1e-4])
    line_map = LineMap()
    line_map.observe([LineSegment(2.0, math.pi / 2, np.array([[0.0, 2.0], [2.0, 2.0]]), cov, 50)], None)
    line_map.observe([LineSegment(2.0, math.pi / 2, np.array([[1.5, 2.0], [4.0, 2.0]]), cov, 50)], None)
    (lm,) = line_map.landmarks
    assert lm.n_observations == 2
    np.testing.assert_allclose(np.sort(lm.endpoints[:, 0]), [0.0, 4.0], atol=1e-9)
    assert np.all(np.diag(lm.covariance) < np.diag(cov))   # two views know the line better than one


def test_segment_distance_is_eq15s_criterion():
    ref = LineSegment(2.0, 0.0, np.array([[2.0, -1.0], [2.0, 1.0]]), np.eye(2), 10)
    near = LineSegment(2.1, 0.0, np.array([[2.1, 0.5], [2.1, 2.0]]), np.eye(2), 10)
    beyond = LineSegment(2.0, 0.0, np.array([[2.0, 3.0], [2.0, 4.0]]), np.eye(2), 10)
    assert segment_distance(ref, near) == pytest.approx(0.1)
    assert segment_distance(ref, beyond, max_gap_m=0.5) == math.inf
    assert segment_distance(ref, beyond, max_gap_m=2.5) == pytest.approx(0.0)


def test_association_is_deterministic():
    plan = l_shaped_floor()
    poses = drive_route(plan.route, plan.closed, 15, period_s=0.6)

    def run():
        rng = np.random.default_rng(5)
        line_map = LineMap()
        for pose in poses:
            line_map.observe(frame_in_map(plan.walls, pose, rng, n_beams=360, max_range_m=6.0), POSE_COV, pose)
        return line_map.lookup_table, [(lm.id, lm.rho, lm.alpha) for lm in line_map.landmarks]

    assert run() == run()
