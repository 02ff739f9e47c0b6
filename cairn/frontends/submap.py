"""Local maps for scan matching: keyframe scans with normals, merged into one reference cloud."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from cairn.frontends.icp import ReferenceCloud, reference_from_oriented
from cairn.frontends.pose2d import transform_points
from cairn.frontends.scan import first_in_voxel, scan_normals, voxel_indices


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
    if not scans or not sizes.sum():
        return reference_from_oriented(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool))
    pts = np.concatenate([sc.points for sc in scans])
    nrm = np.concatenate([sc.normals for sc in scans])
    pla = np.concatenate([sc.planar for sc in scans])
    return reference_from_oriented(*_merge(pts, nrm, pla, sizes, poses, float(voxel_m)))


@njit(cache=True, nogil=True)
def _merge(points, normals, planar, sizes, poses, voxel_m):
    """merged_reference of consecutive scans (``sizes`` rows each) placed by their poses (k, 3)."""
    placed_pts, placed_nrm = np.empty_like(points), np.empty_like(normals)
    row = 0
    for k in range(sizes.shape[0]):
        c, s = math.cos(poses[k, 2]), math.sin(poses[k, 2])
        tx, ty = poses[k, 0], poses[k, 1]
        for i in range(row, row + sizes[k]):
            px, py = points[i, 0], points[i, 1]
            placed_pts[i, 0], placed_pts[i, 1] = tx + c * px - s * py, ty + s * px + c * py
            nx, ny = normals[i, 0], normals[i, 1]
            placed_nrm[i, 0], placed_nrm[i, 1] = c * nx - s * ny, s * nx + c * ny
        row += sizes[k]
    return _thin(placed_pts, placed_nrm, planar, voxel_m)


@njit(cache=True, nogil=True)
def _thin(points, normals, planar, voxel_m):
    """One point per voxel, line-like points first (they win their voxel, and lead the output)."""
    keep = first_in_voxel(points, voxel_m, planar)
    if keep is None:
        keep = np.arange(points.shape[0])
    n = keep.shape[0]
    out_pts, out_nrm, out_pla = np.empty((n, 2)), np.empty((n, 2)), np.empty(n, np.bool_)
    k = 0
    for want in (True, False):
        for i in keep:
            if planar[i] == want:
                out_pts[k], out_nrm[k], out_pla[k] = points[i], normals[i], want
                k += 1
    return out_pts, out_nrm, out_pla


def merged_reference(points: np.ndarray, normals: np.ndarray, planar: np.ndarray, voxel_m: float) -> ReferenceCloud:
    """One reference cloud from oriented points already in one frame, thinned to a voxel each;
    line-like points win their voxel, and come first."""
    if not points.shape[0]:
        return reference_from_oriented(points, normals, planar)
    return reference_from_oriented(*_thin(np.ascontiguousarray(points, dtype=float),
                                          np.ascontiguousarray(normals, dtype=float),
                                          np.ascontiguousarray(planar, dtype=np.bool_), float(voxel_m)))
