"""An immutable picture of a session's estimate, published by the worker.

Readers (HTTP GETs, map rendering, exports) only ever see a Snapshot, so they
never wait for, or race with, the optimiser.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Edge:
    """A relative-pose constraint between keyframes ``i`` and ``j`` (indices into keyframes)."""

    i: int
    j: int
    measurement: np.ndarray   # (3,) pose of j in i: x, y (m), theta (rad)
    information: np.ndarray   # (3, 3) inverse covariance in (x, y, theta)
    kind: str                 # "odometry" | "scan" | "fused" | "loop" | "refinement"


@dataclass(frozen=True)
class Snapshot:
    """The estimate after the pipeline consumed some prefix of the measurement log.

    stamps        (n,)      s, one per processed scan, strictly increasing
    poses         (n, 3)    base pose in the map frame, (x m, y m, theta rad)
    covariances   (n, 3, 3) marginal covariance of each pose, or None if not computed
    keyframe_index (k,)     index into stamps/poses of each keyframe
    keyframe_points tuple of k arrays (m_i, 2): returned beams, laser frame, m
    base2laser    (3,)      laser pose in the base frame
    edges         tuple of Edge between keyframes (for g2o export)
    spots         tuple of dicts, one per processed camera spot, map frame (graph.spot_map.SpotRecord.to_map)
    status        JSON-able counters and optimiser figures
    """

    version: int
    stamps: np.ndarray
    poses: np.ndarray
    covariances: np.ndarray | None
    keyframe_index: np.ndarray
    keyframe_points: tuple
    base2laser: np.ndarray
    edges: tuple = ()
    spots: tuple = ()
    status: dict[str, Any] = field(default_factory=dict)

    @property
    def keyframe_poses(self) -> np.ndarray:
        """(k, 3) base poses of the keyframes in the map frame."""
        return self.poses[self.keyframe_index]

    @staticmethod
    def empty(base2laser=(0.0, 0.0, 0.0)) -> "Snapshot":
        return Snapshot(
            version=0,
            stamps=np.zeros(0),
            poses=np.zeros((0, 3)),
            covariances=None,
            keyframe_index=np.zeros(0, dtype=int),
            keyframe_points=(),
            base2laser=np.asarray(base2laser, float),
        )
