"""Map consistency without ground truth: do the walls seen on different passes coincide?

A robot's own logs come with no reference trajectory. What they do carry is redundancy:
a place driven through twice is seen twice, and a correct trajectory puts both sightings
of a wall on top of each other. This module measures that, for any trajectory of a log's
scans:

1. every scan's returns (up to ``max_range_m``) go into the map frame at the scan's pose;
2. each return looks for the nearest return of *another pass*: a scan at least
   ``min_path_m`` away along the trajectory's own path (the neighbouring scans of the
   same pass agree by construction, whatever the drift);
3. the distances within ``radius_m`` are summarised: how many returns found one, and
   their mean, median and 90th percentile.

Smaller is more consistent: doubled walls, a corridor mapped twice side by side, a room
rotated on its second visit all raise it. What it cannot see: places seen on one pass
only, so a map bent where the robot went once scores no worse than a straight one. It
says how well a trajectory agrees with its own scans, not how true it is; comparing
two trajectories of the same log (an estimate and a reference, or two estimates) is
what it is for.

    result = trajectory_consistency(stamps, poses, carmen_log)
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from cairn.clients.carmen import CarmenLog
from cairn.clients.evaluate import MAX_DT_S, nearest_in_time
from cairn.frontends.errors import CairnError
from cairn.frontends.pose2d import transform_points

MIN_PATH_M = 5.0       # returns of scans closer than this along the path are the same pass
RADIUS_M = 0.3         # farther than this, two returns are not the same wall
MAX_RANGE_M = 15.0     # far returns are sparse and carry the heading error the most


class ConsistencyError(CairnError):
    """The scans and the trajectory have nothing to compare."""


@dataclass(frozen=True)
class Consistency:
    """Cross-pass distances of one trajectory's map; lengths in m (None when nothing compared)."""

    scans: int             # scans placed (those with a pose within MAX_DT_S)
    returns: int           # their returns within max range
    compared: int          # returns with another pass's return within the radius
    mean_m: float | None
    median_m: float | None
    p90_m: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def map_consistency(poses, points, min_path_m: float = MIN_PATH_M, radius_m: float = RADIUS_M) -> Consistency:
    """Consistency of scans placed at poses.

    poses  (n, 3) sensor poses in the map frame (x m, y m, θ rad), in the order driven
    points n arrays (m_i, 2) of returns in each sensor frame, m
    """
    poses = np.asarray(poses, float).reshape(-1, 3)
    if len(points) != len(poses):
        raise ConsistencyError(f"{len(poses)} poses but {len(points)} scans")
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T) if len(poses) > 1 else np.zeros(0)
    path = np.concatenate([[0.0], np.cumsum(steps)])
    world, owner = [], []
    for i, (pose, pts) in enumerate(zip(poses, points)):
        pts = np.asarray(pts, float).reshape(-1, 2)
        world.append(transform_points(pose, pts))
        owner.append(np.full(len(pts), i))
    xy = np.concatenate(world) if world else np.zeros((0, 2))
    owner = np.concatenate(owner) if owner else np.zeros(0, int)
    nearest = _nearest_other_pass(xy, path[owner], min_path_m, radius_m)
    found = nearest[np.isfinite(nearest)]
    if not found.size:
        return Consistency(len(poses), len(xy), 0, None, None, None)
    return Consistency(len(poses), len(xy), int(found.size), float(found.mean()), float(np.median(found)),
                       float(np.percentile(found, 90)))


def _nearest_other_pass(xy: np.ndarray, path_m: np.ndarray, min_path_m: float, radius_m: float) -> np.ndarray:
    """Per point, the distance to the nearest point whose path position differs by > min_path_m (inf: none
    within radius). The k nearest are asked, k growing for the points whose k all belong to their own pass."""
    best = np.full(len(xy), np.inf)
    if len(xy) < 2:
        return best
    tree = cKDTree(xy)
    todo, k = np.arange(len(xy)), 32
    while todo.size:
        k = min(k, len(xy))
        dist, idx = tree.query(xy[todo], k=k, distance_upper_bound=radius_m)
        hit = np.isfinite(dist)
        other = hit & (np.abs(path_m[np.where(hit, idx, 0)] - path_m[todo, None]) > min_path_m)
        best[todo] = np.where(other, dist, np.inf).min(axis=1)
        # All k within the radius and none from another pass: a farther one may still be
        saturated = hit[:, -1] & ~other.any(axis=1)
        if k == len(xy):
            break
        todo, k = todo[saturated], 4 * k
    return best


def trajectory_consistency(stamps, poses, carmen: CarmenLog, max_range_m: float = MAX_RANGE_M,
                           min_path_m: float = MIN_PATH_M, radius_m: float = RADIUS_M) -> Consistency:
    """Consistency of a log's scans placed by a trajectory (stamps (n,) s, poses (n, 3) of the laser).

    Each scan takes the pose nearest in time within ``cairn.clients.evaluate.MAX_DT_S`` (as the
    evaluation pairs poses); scans without one are left out.
    """
    stamps, poses = np.asarray(stamps, float), np.asarray(poses, float).reshape(-1, 3)
    order = np.argsort(stamps, kind="stable")
    stamps, poses = stamps[order], poses[order]
    if not len(stamps) or not len(carmen):
        raise ConsistencyError("nothing to compare: the trajectory or the log is empty")
    scan_stamps = np.array([s.stamp for s in carmen])
    paired, nearest = nearest_in_time(stamps, scan_stamps)
    if not paired.size:
        raise ConsistencyError(f"no scan of the log ({scan_stamps[0]:.3f}-{scan_stamps[-1]:.3f} s) has a "
                               f"trajectory pose within {MAX_DT_S * 1000:g} ms")
    points = [carmen.laser_scan(int(i)).points(max_range_m=max_range_m) for i in paired]
    return map_consistency(poses[nearest], points, min_path_m, radius_m)
