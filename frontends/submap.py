"""Local maps for scan matching: keyframe scans with normals, merged into one reference cloud."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from frontends.icp import ReferenceCloud, reference_from_oriented
from frontends.pose2d import transform_points
from frontends.scan import scan_normals, voxel_indices


@dataclass(frozen=True)
class OrientedScan:
    """Matching points of one scan in the base frame, with normals and a line-likeness mask.

    points (m, 2) m; normals (m, 2) unit; planar (m,) bool.
    """

    points: np.ndarray
    normals: np.ndarray
    planar: np.ndarray

    @property
    def size(self) -> int:
        return int(self.points.shape[0])


def orient_scan(points_laser: np.ndarray, angle_increment_rad: float, base2laser, voxel_m: float) -> OrientedScan:
    """Normals from beam order (laser frame), then both moved to the base frame and voxel-thinned."""
    normals_laser, planar = scan_normals(points_laser, angle_increment_rad)
    points = transform_points(base2laser, points_laser)
    c, s = np.cos(base2laser[2]), np.sin(base2laser[2])
    normals = normals_laser @ np.array([[c, s], [-s, c]])
    keep = voxel_indices(points, voxel_m)
    return OrientedScan(points[keep], normals[keep], planar[keep])


def assemble_reference(anchor2scans: np.ndarray, scans: list[OrientedScan], voxel_m: float) -> ReferenceCloud:
    """One reference cloud, in the anchor frame, from scans with poses anchor2scans (k, 3)."""
    poses = np.ascontiguousarray(anchor2scans, dtype=float).reshape(-1, 3)
    sizes = np.array([sc.size for sc in scans], dtype=np.int64)
    pts = np.concatenate([sc.points for sc in scans]) if scans else np.zeros((0, 2))
    nrm = np.concatenate([sc.normals for sc in scans]) if scans else np.zeros((0, 2))
    pla = np.concatenate([sc.planar for sc in scans]) if scans else np.zeros(0, bool)
    placed_pts, placed_nrm = np.empty_like(pts), np.empty_like(nrm)
    _place(pts, nrm, sizes, poses, placed_pts, placed_nrm)
    return merged_reference(placed_pts, placed_nrm, pla, voxel_m)


@njit(cache=True, nogil=True)
def _place(points, normals, sizes, poses, out_points, out_normals):
    """Points and normals of consecutive scans (``sizes`` rows each) moved by their poses (k, 3)."""
    row = 0
    for k in range(sizes.shape[0]):
        c, s = math.cos(poses[k, 2]), math.sin(poses[k, 2])
        tx, ty = poses[k, 0], poses[k, 1]
        for i in range(row, row + sizes[k]):
            px, py = points[i, 0], points[i, 1]
            out_points[i, 0], out_points[i, 1] = tx + c * px - s * py, ty + s * px + c * py
            nx, ny = normals[i, 0], normals[i, 1]
            out_normals[i, 0], out_normals[i, 1] = c * nx - s * ny, s * nx + c * ny
        row += sizes[k]


def merged_reference(points: np.ndarray, normals: np.ndarray, planar: np.ndarray, voxel_m: float) -> ReferenceCloud:
    """One reference cloud from oriented points already in one frame, thinned to a voxel each;
    line-like points win their voxel, and come first."""
    keep = voxel_indices(points, voxel_m, first=planar)
    keep = keep[np.argsort(~planar[keep], kind="stable")]
    return reference_from_oriented(points[keep], normals[keep], planar[keep])
