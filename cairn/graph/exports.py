"""Trajectory and pose-graph files other tools read: TUM (evo), g2o, TORO.

Readers and writers come in named pairs; each accepts a path or an open text
file, so a round trip can go through ``io.StringIO``. Poses are (x m, y m,
θ rad); information matrices are (3, 3) in (x, y, θ) order.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from cairn.frontends.pose2d import wrap_angle
from cairn.graph.errors import GraphError
from cairn.graph.fileio import PathOrFile, opened
from cairn.graph.snapshot import Edge

log = logging.getLogger(__name__)

# Upper triangle of a 3x3 information matrix, as (row, col) pairs in file order
G2O_INFO_ORDER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))   # I11 I12 I13 I22 I23 I33
TORO_INFO_ORDER = ((0, 0), (0, 1), (1, 1), (2, 2), (0, 2), (1, 2))  # I11 I12 I22 I33 I13 I23


class ExportFormatError(GraphError):
    """A trajectory or graph file cannot be read, or the data to write is malformed."""


# TUM

def write_tum_trajectory(file: PathOrFile, stamps, poses) -> None:
    """Write "t x y z qx qy qz qw" lines: stamps (n,) s, poses (n, 3); z = 0, yaw-only quaternion."""
    stamps, poses = _check_trajectory(stamps, poses)
    half = poses[:, 2] / 2.0
    rows = np.column_stack([stamps, poses[:, 0], poses[:, 1], np.zeros(len(stamps)),
                            np.zeros(len(stamps)), np.zeros(len(stamps)), np.sin(half), np.cos(half)])
    with opened(file, "w") as f:
        f.write("# timestamp x y z qx qy qz qw\n")
        for r in rows:
            f.write(f"{r[0]:.6f} {r[1]:.6f} {r[2]:.6f} 0 0 0 {r[6]:.9f} {r[7]:.9f}\n")


def read_tum_trajectory(file: PathOrFile) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (n,) s and poses (n, 3) of a TUM file ("t x y z qx qy qz qw") or of "t x y theta" lines.

    The yaw of a full quaternion is kept; z, roll and pitch are dropped.
    """
    rows = _read_rows(file, (4, 8), "TUM trajectory")
    if not rows:
        return np.zeros(0), np.zeros((0, 3))
    widths = {len(r) for _, r in rows}
    if len(widths) > 1:
        raise ExportFormatError(f"TUM trajectory mixes lines of {sorted(widths)} columns")
    a = np.array([r for _, r in rows], dtype=float)
    if a.shape[1] == 4:
        return a[:, 0], np.column_stack([a[:, 1], a[:, 2], wrap_angle(a[:, 3])])
    qx, qy, qz, qw = a[:, 4], a[:, 5], a[:, 6], a[:, 7]
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return a[:, 0], np.column_stack([a[:, 1], a[:, 2], yaw])


# g2o

def write_g2o(file: PathOrFile, poses, edges: Sequence[Edge], fix_first: bool = True) -> None:
    """Write ``VERTEX_SE2 i x y θ`` for poses (k, 3) and ``EDGE_SE2 i j dx dy dθ I11 I12 I13 I22 I23 I33``.

    Vertex ids are indices into poses; ``fix_first`` adds ``FIX 0`` (the gauge) when k > 0.
    """
    poses = _check_poses(poses)
    with opened(file, "w") as f:
        for i, p in enumerate(poses):
            f.write(f"VERTEX_SE2 {i} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}\n")
        for e in edges:
            f.write(_edge_line("EDGE_SE2", e, G2O_INFO_ORDER, poses.shape[0]))
        if fix_first and poses.shape[0]:
            f.write("FIX 0\n")


def read_g2o(file: PathOrFile) -> tuple[dict[int, np.ndarray], list[Edge]]:
    """Poses {id: (3,)} and edges of a g2o SE2 file; other tags (FIX, landmarks) are skipped.

    Edge kind is "odometry" between consecutive ids, else "loop".
    """
    return _read_graph(file, "VERTEX_SE2", "EDGE_SE2", G2O_INFO_ORDER, "g2o")


# TORO

def write_toro_graph(file: PathOrFile, poses, edges: Sequence[Edge]) -> None:
    """Write ``VERTEX2 id x y θ`` and ``EDGE2 id1 id2 dx dy dθ I11 I12 I22 I33 I13 I23`` (TORO order)."""
    poses = _check_poses(poses)
    with opened(file, "w") as f:
        for i, p in enumerate(poses):
            f.write(f"VERTEX2 {i} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}\n")
        for e in edges:
            f.write(_edge_line("EDGE2", e, TORO_INFO_ORDER, poses.shape[0]))


def read_toro_graph(file: PathOrFile) -> tuple[dict[int, np.ndarray], list[Edge]]:
    """Poses {id: (3,)} and edges of a TORO 2D graph; information reordered to (x, y, θ).

    Edge kind is "odometry" between consecutive ids, else "loop".
    """
    return _read_graph(file, "VERTEX2", "EDGE2", TORO_INFO_ORDER, "TORO")


# Shared parsing

def _read_graph(file, vertex_tag: str, edge_tag: str, info_order, what: str):
    widths = {vertex_tag: 5, edge_tag: 12}
    poses: dict[int, np.ndarray] = {}
    edges: list[Edge] = []
    skipped: dict[str, int] = {}
    with opened(file, "r") as f:
        for line_no, line in enumerate(f, 1):
            fields = line.split()
            if not fields or fields[0].startswith("#"):
                continue
            tag = fields[0]
            if tag not in widths:
                skipped[tag] = skipped.get(tag, 0) + 1
                continue
            if len(fields) != widths[tag]:
                raise ExportFormatError(f"{what} line {line_no}: {tag} needs {widths[tag] - 1} values, "
                                        f"got {len(fields) - 1}: {line.strip()!r}")
            try:
                ids = (int(fields[1]),) if tag == vertex_tag else (int(fields[1]), int(fields[2]))
                values = np.array(fields[1 + len(ids):], dtype=float)
            except ValueError as exc:
                raise ExportFormatError(f"{what} line {line_no}: {exc}") from exc
            if tag == vertex_tag:
                poses[ids[0]] = values
            else:
                info = np.zeros((3, 3))
                for (r, c), v in zip(info_order, values[3:]):
                    info[r, c] = info[c, r] = v
                i, j = ids
                edges.append(Edge(i, j, values[:3], info, "odometry" if j == i + 1 else "loop"))
    if skipped:
        log.debug("%s: skipped lines %s", what, skipped)
    return poses, edges


def _edge_line(tag: str, e: Edge, info_order, n_poses: int) -> str:
    z = np.asarray(e.measurement, float).reshape(-1)
    info = np.asarray(e.information, float)
    if z.shape != (3,) or info.shape != (3, 3):
        raise ExportFormatError(f"edge {e.i}-{e.j}: measurement (3,) and information (3, 3) expected, "
                                f"got {z.shape} and {info.shape}")
    if not (0 <= e.i < n_poses and 0 <= e.j < n_poses):
        raise ExportFormatError(f"edge {e.i}-{e.j} refers to a pose outside 0..{n_poses - 1}")
    values = " ".join(f"{info[r, c]:.9g}" for r, c in info_order)
    return f"{tag} {e.i} {e.j} {z[0]:.9g} {z[1]:.9g} {z[2]:.9g} {values}\n"


def _read_rows(file, widths: tuple[int, ...], what: str):
    rows = []
    with opened(file, "r") as f:
        for line_no, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            fields = line.replace(",", " ").split()
            if len(fields) not in widths:
                raise ExportFormatError(f"{what} line {line_no}: expected {' or '.join(map(str, widths))} "
                                        f"columns, got {len(fields)}: {line!r}")
            try:
                rows.append((line_no, [float(v) for v in fields]))
            except ValueError as exc:
                raise ExportFormatError(f"{what} line {line_no}: {exc}") from exc
    return rows


def _check_poses(poses) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ExportFormatError(f"poses must be (n, 3) x, y, theta, got shape {poses.shape}")
    return poses


def _check_trajectory(stamps, poses) -> tuple[np.ndarray, np.ndarray]:
    stamps, poses = np.asarray(stamps, dtype=float).reshape(-1), _check_poses(poses)
    if stamps.shape[0] != poses.shape[0]:
        raise ExportFormatError(f"{stamps.shape[0]} stamps but {poses.shape[0]} poses")
    return stamps, poses
