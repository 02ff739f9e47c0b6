"""2D laser scans (sensor_msgs/LaserScan semantics) and their preprocessing."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from frontends.errors import FrontendError


@dataclass(frozen=True)
class LaserScan:
    """One sweep. ``ranges`` (n,) in m; beam i at ``angle_min + i * angle_increment`` rad.

    Ranges outside [range_min, range_max) or not finite mean "no return".
    """

    stamp: float
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray = field(repr=False)

    def __post_init__(self):
        r = np.asarray(self.ranges, dtype=float)
        if r.ndim != 1 or r.size < 2:
            raise FrontendError(f"ranges must be a 1-D array of at least 2 beams, got shape {r.shape}")
        object.__setattr__(self, "ranges", r)

    @property
    def angles(self) -> np.ndarray:
        """Beam angles (n,), laser frame, rad."""
        return self.angle_min + self.angle_increment * np.arange(self.ranges.size)

    @property
    def valid(self) -> np.ndarray:
        """Mask (n,) of beams that returned."""
        r = self.ranges
        return np.isfinite(r) & (r >= self.range_min) & (r < self.range_max)

    @property
    def field_of_view(self) -> float:
        """Angular span, rad."""
        return abs(self.angle_increment) * (self.ranges.size - 1)

    def points(self, max_range_m: float | None = None) -> np.ndarray:
        """Returned beams as points (m, 2), laser frame, m."""
        mask = self.valid
        if max_range_m is not None:
            mask &= self.ranges <= max_range_m
        r, a = self.ranges[mask], self.angles[mask]
        return np.column_stack([r * np.cos(a), r * np.sin(a)])


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel (the first one met), order preserved. points (n, 2), m."""
    if points.shape[0] == 0 or voxel_m <= 0:
        return points
    cells = np.floor(points / voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    keys = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    _, first = np.unique(keys, return_index=True)
    return points[np.sort(first)]
