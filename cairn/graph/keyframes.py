"""What a session keeps of its keyframes and scans, in arrays that grow without copying per append.

The pipeline reads these on every keyframe (the loop search reads every keyframe's path length,
chain pose and drift), so they are numpy arrays grown by doubling, read as views: a view taken
before an append keeps its rows, since rows are written once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cairn.frontends.odometry import PoseUncertainty
from cairn.frontends.pose2d import compose
from cairn.frontends.submap import OrientedScan


class GrowingArray:
    """Rows of one shape appended one at a time; ``view`` is the filled part (no copy)."""

    def __init__(self, row_shape: tuple[int, ...] = (), dtype=float, capacity: int = 64):
        self._data = np.zeros((capacity, *row_shape), dtype=dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, row) -> None:
        if self._n == self._data.shape[0]:
            grown = np.zeros((2 * self._n, *self._data.shape[1:]), dtype=self._data.dtype)
            grown[:self._n] = self._data
            self._data = grown
        self._data[self._n] = row
        self._n += 1

    @property
    def view(self) -> np.ndarray:
        return self._data[:self._n]

    @property
    def last(self):
        return self._data[self._n - 1]


@dataclass(frozen=True)
class Keyframe:
    """One keyframe: graph node, the scan it was made from, its odometry and points."""

    node: int
    scan_index: int
    stamp: float
    odom: np.ndarray            # odom2base at the stamp
    odom_cov: PoseUncertainty | None
    scan: OrientedScan          # matching points with normals, base frame
    points_laser: np.ndarray    # (m, 2) all returned beams, laser frame (for maps and lines)


class KeyframeTrack:
    """The keyframes in order, with the sequential chain and its drift, and every processed scan's anchor.

    chain     (k, 3) keyframe poses composed from sequential edges only (the local map's frame); a
                     keyframe's edge comes from its parent, the previous keyframe but after a revisit
    path_m    (k,)   distance travelled to each keyframe, m
    drift_var (k, 2) accumulated chain variance to each keyframe (m², rad²)
    Each processed scan hangs from a keyframe (``scan_keyframe``) at a relative pose (``scan_rel``).
    """

    def __init__(self):
        self.keyframes: list[Keyframe] = []
        self.scans: list[OrientedScan] = []
        self._chain = GrowingArray((3,))
        self._parent = GrowingArray(dtype=np.int64)
        self._segment = GrowingArray(dtype=np.int64)
        self._path = GrowingArray()
        self._drift = GrowingArray((2,))
        self._scan_stamps = GrowingArray()
        self._scan_keyframe = GrowingArray(dtype=np.int64)
        self._scan_rel = GrowingArray((3,))
        self._scan_odom = GrowingArray((3,))

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def last(self) -> Keyframe:
        return self.keyframes[-1]

    @property
    def chain(self) -> np.ndarray:
        return self._chain.view

    @property
    def parent(self) -> np.ndarray:
        """(k,) the keyframe each keyframe's sequential edge starts from (-1 for the first)."""
        return self._parent.view

    @property
    def segment(self) -> np.ndarray:
        """(k,) runs of keyframes each chained to the one before: a keyframe made off an old one
        (graph.revisit) starts a new run."""
        return self._segment.view

    def ancestors(self, k: int, n: int) -> list[int]:
        """Keyframe k and up to n - 1 keyframes its sequential edges come from, nearest first."""
        out = [k]
        parent = self._parent.view
        while len(out) < n and parent[out[-1]] >= 0:
            out.append(int(parent[out[-1]]))
        return out

    @property
    def path_m(self) -> np.ndarray:
        return self._path.view

    @property
    def drift_var(self) -> np.ndarray:
        return self._drift.view

    @property
    def scan_count(self) -> int:
        return len(self._scan_stamps)

    @property
    def scan_stamps(self) -> np.ndarray:
        return self._scan_stamps.view

    @property
    def scan_keyframe(self) -> np.ndarray:
        return self._scan_keyframe.view

    @property
    def scan_rel(self) -> np.ndarray:
        return self._scan_rel.view

    @property
    def scan_odom(self) -> np.ndarray:
        return self._scan_odom.view

    def add_scan(self, stamp: float, odom, keyframe: int, rel) -> None:
        """A processed scan, hanging from keyframe node ``keyframe`` at ``rel`` (3,)."""
        self._scan_stamps.append(stamp)
        self._scan_odom.append(odom)
        self._scan_keyframe.append(keyframe)
        self._scan_rel.append(rel)

    def add_keyframe(self, keyframe: Keyframe, delta=None, delta_cov=None, parent: int | None = None,
                     travelled_m: float | None = None) -> None:
        """A keyframe, ``delta`` (3,) with covariance (3, 3) after keyframe ``parent`` (default the previous
        one; None for the first). ``travelled_m``: the distance driven since the previous keyframe, when it
        is not the edge's (the keyframe is made off an old one)."""
        n = len(self.keyframes)
        self.keyframes.append(keyframe)
        self.scans.append(keyframe.scan)
        if delta is None:
            self._chain.append(keyframe.odom)
            self._parent.append(-1)
            self._segment.append(0)
            self._path.append(0.0)
            self._drift.append((0.0, 0.0))
            return
        parent = n - 1 if parent is None else parent
        self._chain.append(compose(self._chain.view[parent], delta))
        self._parent.append(parent)
        self._segment.append(self._segment.last if parent == n - 1 else self._segment.last + 1)
        step = float(np.hypot(delta[0], delta[1])) if travelled_m is None else travelled_m
        self._path.append(self._path.last + step)
        self._drift.append(self._drift.last + (delta_cov[0, 0] + delta_cov[1, 1], delta_cov[2, 2]))

    def scan_poses(self, keyframe_poses: np.ndarray) -> np.ndarray:
        """(n, 3) map-frame pose of every processed scan, from keyframe poses (k, 3)."""
        if not self.scan_count:
            return np.zeros((0, 3))
        return compose(keyframe_poses[self.scan_keyframe], self.scan_rel)
