"""Local maps for scan matching: keyframe scans with normals, merged into one reference cloud."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    pts, nrm, pla = [], [], []
    for pose, sc in zip(anchor2scans, scans):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pts.append(transform_points(pose, sc.points))
        nrm.append(sc.normals @ np.array([[c, s], [-s, c]]))
        pla.append(sc.planar)
    return merged_reference(np.vstack(pts), np.vstack(nrm), np.concatenate(pla), voxel_m)


def merged_reference(points: np.ndarray, normals: np.ndarray, planar: np.ndarray, voxel_m: float) -> ReferenceCloud:
    """One reference cloud from oriented points already in one frame, thinned to a voxel each."""
    # prefer line-like points when thinning: sort them first, so they win their voxel
    order = np.argsort(~planar, kind="stable")
    points, normals, planar = points[order], normals[order], planar[order]
    keep = voxel_indices(points, voxel_m)
    return reference_from_oriented(points[keep], normals[keep], planar[keep])
