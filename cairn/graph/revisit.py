"""Revisits: in a place already mapped, scans hang off the old keyframes instead of new ones.

A robot that drives the same corridors again would otherwise add a keyframe every quarter metre
for ever, and the graph, its loops and the session's memory would grow with the time driven, not
with the building. So when a scan would make a keyframe, it first looks for an old keyframe (not
one of the local map's) within ``keyframes.reuse_distance_m`` / ``reuse_rotation_rad`` of its
estimate. If the estimate is certain enough relative to that keyframe for ICP alone to find the
match (3 relative sigmas within the loop search's ICP basin, ``loop_closure.icp_basin_m`` / ``_rad``)
and the scan matches the local map of the old keyframe's neighbourhood as well as a loop closure
must (``loop_closure.min_inlier_ratio``, ``max_rmse_m``; not a corridor), the scan is *anchored* to
that keyframe: it and the scans after it are matched against that local map, each the CI fusion
of the match and the odometry since the anchoring, and hang off the old keyframe. When a scan has
moved a keyframe's distance from where it anchored, it anchors to the old keyframe nearest to it,
or -- none near, or the match lost -- becomes a keyframe again, its edge from the old one: the
revisit ends where the map ends, and the new keyframe continues the map from the old.

The local map of an old keyframe holds the keyframes near it by the optimised estimate (every pass
through the place), placed relative to it by that estimate.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numpy as np

from cairn.frontends.icp import IcpResult
from cairn.frontends.odometry import PoseUncertainty, compound
from cairn.frontends.pose2d import between, wrap_angle
from cairn.frontends.submap import assemble_reference
from cairn.graph.config import SessionConfig
from cairn.graph.keyframes import KeyframeTrack
from cairn.graph.local_matching import SubmapMatcher, inverse_psd


@dataclass
class Anchor:
    """The old keyframe the scans hang off, and the scan that anchored to it.

    rel (3,) that scan's pose in the keyframe's frame, with covariance (3, 3) in the keyframe's frame;
    odom, odom_cov its odometry (odom2base) and uncertainty."""

    node: int
    rel: np.ndarray
    covariance: np.ndarray
    odom: np.ndarray
    odom_cov: PoseUncertainty | None
    stamp: float


class Revisits:
    """Owns the anchor and the local maps of old keyframes."""

    MAX_CACHED_MAPS = 4

    def __init__(self, config: SessionConfig, icp, track: KeyframeTrack):
        self.config = config
        self._icp = icp
        self._track = track
        self.anchor: Anchor | None = None
        self._maps: OrderedDict[int, SubmapMatcher | None] = OrderedDict()
        self.counters = {"anchored_scans": 0, "anchorings": 0, "reanchorings": 0, "left": 0, "refused": 0}

    def candidates(self, poses: np.ndarray, estimate: np.ndarray) -> np.ndarray:
        """Old keyframes within the reuse distance and rotation of ``estimate`` (3,), nearest first.

        poses (n, 3) the keyframes' estimates; keyframes of the current local map are not old."""
        k = self.config.keyframes
        n_old = poses.shape[0] - self.config.scan_matching.submap_keyframes - 2
        if not k.reuse or n_old <= 0:
            return np.zeros(0, dtype=np.int64)
        old = poses[:n_old]
        d = np.hypot(old[:, 0] - estimate[0], old[:, 1] - estimate[1])
        turn = np.abs(wrap_angle(old[:, 2] - estimate[2]))
        near = np.flatnonzero((d <= k.reuse_distance_m) & (turn <= k.reuse_rotation_rad))
        score = d[near] / k.reuse_distance_m + turn[near] / k.reuse_rotation_rad
        return near[np.argsort(score, kind="stable")]

    def certain_enough(self, sigma_xy_m, sigma_theta_rad):
        """The estimate's relative 3 sigmas are within the basin the loop search trusts ICP alone to
        converge in (``loop_closure.icp_basin_m`` / ``_rad``); elementwise on arrays."""
        lc = self.config.loop_closure
        return (3.0 * np.asarray(sigma_xy_m) <= lc.icp_basin_m) & (3.0 * np.asarray(sigma_theta_rad) <= lc.icp_basin_rad)

    def matcher(self, node: int, poses: Callable[[], np.ndarray]) -> SubmapMatcher | None:
        """A matcher on the local map of old keyframe ``node`` (its neighbours by the estimate, in its frame);
        ``poses()`` gives the keyframes' estimates (n, 3) when the map must be made."""
        if node in self._maps:
            self._maps.move_to_end(node)
            return self._maps[node]
        poses = poses()
        k = self.config.keyframes
        d = np.hypot(poses[:, 0] - poses[node, 0], poses[:, 1] - poses[node, 1])
        near = np.flatnonzero(d <= k.reuse_map_radius_m)
        near = near[np.argsort(d[near], kind="stable")][:k.reuse_map_keyframes]
        near = np.sort(near)
        reference = assemble_reference(between(poses[node], poses[near]), [self._track.scans[i] for i in near],
                                       0.5 * self.config.scan_matching.voxel_m)
        matcher = None
        if reference.size >= 3 * self._icp.min_inliers:
            matcher = SubmapMatcher(self.config.scan_matching, self._icp)
            matcher.set_reference(reference)
        self._maps[node] = matcher
        if len(self._maps) > self.MAX_CACHED_MAPS:
            self._maps.popitem(last=False)
        return matcher

    def forget_maps(self) -> None:
        """The estimate moved (a loop, a batch): old keyframes' local maps are made again when needed."""
        self._maps.clear()

    def good_enough(self, result: IcpResult | None, guess: np.ndarray, prior_cov: np.ndarray) -> bool:
        """A match that may tie a scan to an old keyframe: as good as a loop closure's, not a corridor's,
        and within the estimate's uncertainty of the guess."""
        lc = self.config.loop_closure
        if result is None or result.degenerate or result.inlier_ratio < lc.min_inlier_ratio or result.rmse_m > lc.max_rmse_m:
            return False
        err = result.pose - guess
        err[2] = float(wrap_angle(err[2]))
        cov = prior_cov + result.covariance * self.config.scan_matching.covariance_inflation
        return float(err @ inverse_psd(cov) @ err) <= lc.gate_chi2

    def guess(self, delta_odom: np.ndarray, cov_odom: np.ndarray):
        """The scan's pose in the anchor's frame (3,) and its covariance: the anchoring scan's pose,
        then the odometry since it (delta_odom, cov_odom, its frame)."""
        a = self.anchor
        return compound(a.rel, a.covariance, delta_odom, cov_odom)

    def anchor_at(self, node: int, rel: np.ndarray, covariance: np.ndarray, odom, odom_cov, stamp: float,
                  switch: bool) -> None:
        self.anchor = Anchor(node, np.asarray(rel, float), 0.5 * (covariance + covariance.T), np.asarray(odom, float),
                             odom_cov, stamp)
        self.counters["reanchorings" if switch else "anchorings"] += 1

    def release(self) -> None:
        """The scans leave the anchor: a new keyframe continues the map."""
        self.anchor = None
        self.counters["left"] += 1

    def moved_from_anchoring(self, rel: np.ndarray) -> np.ndarray:
        """The scan's pose (3,) relative to the scan that anchored."""
        return between(self.anchor.rel, rel)


def transfer(rel: np.ndarray, covariance: np.ndarray, old2new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose in keyframe a's frame and its covariance, expressed in keyframe b's frame, b's pose in a
    being ``old2new`` (3,): the pose is between(old2new, rel); the covariance rotates by -θ."""
    pose = between(old2new, rel)
    c, s = np.cos(old2new[2]), np.sin(old2new[2])
    r = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return pose, r @ covariance @ r.T


__all__ = ["Anchor", "Revisits", "transfer"]
