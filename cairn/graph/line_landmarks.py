"""Walls as landmarks of the pose graph: segments per keyframe, associated, batched into factors.

Each keyframe's returns are cut into segments (frontends.lines) and associated in the map frame
through the keyframe's estimate (frontends.line_association). A wall's run of sightings goes into
the graph at once -- one landmark L(k) and a pose-line factor per sighting (graph.line_factors) --
when the wall stops being seen or its run reaches ``lines.max_span_keyframes``.
"""
from __future__ import annotations

import time

import numpy as np

from cairn.frontends.line_association import AssociationParams, LineMap
from cairn.frontends.pose2d import compose
from cairn.graph.backend import PoseGraph
from cairn.graph.config import LineLandmarks as LineConfig
from cairn.graph.line_factors import landmark_pose
from cairn.graph.line_map import associate_segments, scan_segments


class LineLandmarks:
    """Owns the association map and the sightings not yet in the graph; writes landmarks and factors."""

    def __init__(self, cfg: LineConfig, base2laser: np.ndarray, graph: PoseGraph):
        self.cfg = cfg
        self._base2laser = base2laser
        self._graph = graph
        self._map = LineMap(AssociationParams(match_map=cfg.match_map))
        # Sightings of each wall (association id) not yet in the graph: (node, base2map, (ρ, α), covariance)
        self._tracks: dict[int, list[tuple[int, np.ndarray, tuple[float, float], np.ndarray]]] = {}
        self.landmarks = 0
        self.seconds = 0.0

    def keyframe(self, node: int, base2map: np.ndarray, points_laser: np.ndarray, angle_increment: float) -> None:
        """Walls seen by keyframe ``node`` (estimated at base2map (3,)) in its returns (m, 2), laser frame:
        landmarks on first sight of a run, a pose-line factor per sighting.

        Segments (laser frame) are associated in the map frame through that estimate; the factors
        measure them in the laser frame.
        """
        t0 = time.perf_counter()
        cfg = self.cfg
        base2map = np.asarray(base2map, float)
        segments = scan_segments(points_laser, angle_increment, cfg.min_length_m)
        ids = associate_segments(self._map, segments, compose(base2map, self._base2laser))
        seen = set()
        for j, k in ids.items():
            track = self._tracks.setdefault(k, [])
            if track and node - track[0][0] >= cfg.max_span_keyframes:
                self._land(self._tracks.pop(k))
                track = self._tracks.setdefault(k, [])
            track.append((node, base2map, (segments[j].rho, segments[j].alpha), segments[j].covariance))
            seen.add(k)
        for k in [k for k in self._tracks if k not in seen]:
            self._land(self._tracks.pop(k))
        self.seconds += time.perf_counter() - t0

    def _land(self, track) -> None:
        """A wall's run of sightings into the graph at once: one landmark and a factor per sighting.

        Batched, so iSAM2 re-eliminates the keyframes a landmark ties together once, not at every
        sighting; bounded (``lines.max_span_keyframes``), so a corridor wall seen from a hundred
        keyframes does not tie them all into one dense clique -- it continues as a new landmark.
        A wall seen fewer than ``lines.min_sightings`` times constrains too little and is left out.
        """
        cfg = self.cfg
        if len(track) < cfg.min_sightings:
            return
        key = self.landmarks
        self.landmarks += 1
        _, base2map, measured, _ = track[0]
        self._graph.add_line_landmark(key, landmark_pose(base2map, self._base2laser, measured))
        for n, (node, base2map, measured, covariance) in enumerate(track):
            self._graph.add_line_observation(node, key, measured, covariance, self._base2laser, base2map,
                                             (cfg.floor_sigma_rho_m, cfg.floor_sigma_alpha_rad), cfg.huber_scale,
                                             anchors=n == 0)
