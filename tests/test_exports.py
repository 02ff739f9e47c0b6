"""TUM, g2o and TORO files round-trip and read what other tools write."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from cairn.graph.exports import (ExportFormatError, read_g2o, read_toro_graph, read_tum_trajectory, write_g2o,
                           write_toro_graph, write_tum_trajectory)
from cairn.graph.snapshot import Edge

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
INTEL_GRAPH = SHARED / "data" / "posegraph" / "intel.graph"


def trajectory(n: int = 20):
    rng = np.random.default_rng(0)
    stamps = 1_200_000_000.0 + np.cumsum(rng.uniform(0.05, 0.2, n))
    poses = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(-np.pi, np.pi, n)])
    return stamps, poses


def graph():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.1, 0.2], [1.5, 1.2, 1.4]])
    info = np.array([[100.0, 2.0, 3.0], [2.0, 90.0, 4.0], [3.0, 4.0, 400.0]])
    edges = [Edge(0, 1, np.array([1.0, 0.1, 0.2]), info, "odometry"),
             Edge(1, 2, np.array([0.7, 1.0, 1.2]), 2 * info, "odometry"),
             Edge(0, 2, np.array([1.5, 1.2, 1.4]), 3 * info, "loop")]
    return poses, edges


def test_tum_round_trip_through_stringio():
    stamps, poses = trajectory()
    buf = io.StringIO()
    write_tum_trajectory(buf, stamps, poses)
    buf.seek(0)
    back_stamps, back_poses = read_tum_trajectory(buf)
    np.testing.assert_allclose(back_stamps, stamps, atol=1e-6)
    np.testing.assert_allclose(back_poses[:, :2], poses[:, :2], atol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back_poses[:, 2] - poses[:, 2]))), 0, atol=1e-8)


def test_tum_lines_are_t_xyz_quaternion():
    write = io.StringIO()
    write_tum_trajectory(write, [12.5], [[1.0, 2.0, np.pi / 2]])
    line = [ln for ln in write.getvalue().splitlines() if not ln.startswith("#")][0]
    values = line.split()
    assert len(values) == 8 and values[0] == "12.500000"
    np.testing.assert_allclose([float(v) for v in values[1:]],
                               [1.0, 2.0, 0.0, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])


def test_tum_reads_four_columns_and_paths(tmp_path):
    stamps, poses = read_tum_trajectory(io.StringIO("# t x y theta\n0.5 1 2 0.3\n1.5 2 3 -0.4\n"))
    np.testing.assert_allclose(stamps, [0.5, 1.5])
    np.testing.assert_allclose(poses, [[1, 2, 0.3], [2, 3, -0.4]])
    path = tmp_path / "traj.tum"
    write_tum_trajectory(path, stamps, poses)
    np.testing.assert_allclose(read_tum_trajectory(str(path))[1], poses, atol=1e-6)


def test_tum_refuses_bad_lines():
    with pytest.raises(ExportFormatError, match="line 2"):
        read_tum_trajectory(io.StringIO("0 1 2 3\n0 1 2\n"))
    with pytest.raises(ExportFormatError, match="3 stamps but 2 poses"):
        write_tum_trajectory(io.StringIO(), [0, 1, 2], np.zeros((2, 3)))


def test_g2o_round_trip_through_stringio():
    poses, edges = graph()
    buf = io.StringIO()
    write_g2o(buf, poses, edges)
    text = buf.getvalue()
    assert text.count("VERTEX_SE2") == 3 and text.count("EDGE_SE2") == 3 and "FIX 0" in text
    back_poses, back_edges = read_g2o(io.StringIO(text))
    assert sorted(back_poses) == [0, 1, 2]
    np.testing.assert_allclose(np.stack([back_poses[i] for i in range(3)]), poses)
    for e, b in zip(edges, back_edges):
        assert (b.i, b.j, b.kind) == (e.i, e.j, e.kind)
        np.testing.assert_allclose(b.measurement, e.measurement)
        np.testing.assert_allclose(b.information, e.information)


def test_g2o_information_is_upper_triangle_row_major():
    poses, edges = graph()
    buf = io.StringIO()
    write_g2o(buf, poses, edges[:1], fix_first=False)
    edge = [ln for ln in buf.getvalue().splitlines() if ln.startswith("EDGE_SE2")][0].split()
    assert [float(v) for v in edge[6:]] == [100.0, 2.0, 3.0, 90.0, 4.0, 400.0]


def test_toro_information_order():
    poses, edges = read_toro_graph(io.StringIO(
        "VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 11 12 22 33 13 23\n"))
    np.testing.assert_array_equal(edges[0].information, [[11, 12, 13], [12, 22, 23], [13, 23, 33]])
    buf = io.StringIO()
    write_toro_graph(buf, np.stack([poses[0], poses[1]]), edges)
    assert buf.getvalue().splitlines()[-1].split()[6:] == ["11", "12", "22", "33", "13", "23"]


@pytest.mark.skipif(not INTEL_GRAPH.exists(), reason=f"shared data absent: {INTEL_GRAPH} not found")
def test_toro_reads_the_intel_graph():
    poses, edges = read_toro_graph(INTEL_GRAPH)
    assert len(poses) == 1228 and len(edges) == 1505
    assert sorted(poses) == list(range(1228))
    # TORO's ordering makes every information matrix positive definite
    assert min(np.linalg.eigvalsh(e.information).min() for e in edges) > 0
    assert sum(e.kind == "loop" for e in edges) > 100
    np.testing.assert_allclose(poses[4], [0.641008, -0.0112, -0.007444])


def test_graph_readers_refuse_short_lines():
    with pytest.raises(ExportFormatError, match="line 2"):
        read_g2o(io.StringIO("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0\n"))
