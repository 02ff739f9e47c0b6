"""Map products rendered from a published snapshot, cached per (snapshot, resolution, format, overlay).

The line map (wall landmarks) is cached per snapshot too: /lines serves it as GeoJSON and
map.png?overlay=lines draws it.

Rendering runs in the request's thread (plain ``def`` handlers), never in the
worker; the map modules are imported on first use.
"""
from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from enum import Enum

from cairn.graph.config import MapConfig
from cairn.server.worker import Published


class MapFormat(str, Enum):
    png = "png"
    pgm = "pgm"
    yaml = "yaml"


class MapOverlay(str, Enum):
    """What map.png draws over the grid."""

    lines = "lines"   # the line landmarks, red


GEOJSON_MEDIA_TYPE = "application/geo+json"

MEDIA_TYPES = {MapFormat.png: "image/png", MapFormat.pgm: "image/x-portable-graymap",
               MapFormat.yaml: "application/yaml"}


@dataclass(frozen=True)
class MapProduct:
    body: bytes
    origin_xy: tuple[float, float]   # map-frame position of the grid's lower-left corner, m
    resolution_m: float

    def headers(self) -> dict[str, str]:
        return {"X-Map-Origin-X": repr(self.origin_xy[0]), "X-Map-Origin-Y": repr(self.origin_xy[1]),
                "X-Map-Resolution": repr(self.resolution_m)}


class MapProducts:
    """A small LRU of rendered maps; a new snapshot makes new keys, old ones age out."""

    def __init__(self, max_entries: int = 32):
        self._max = max_entries
        self._lock = threading.Lock()
        self._cache: OrderedDict[tuple, object] = OrderedDict()

    def render(self, session_id: str, published: Published, cfg: MapConfig, resolution_m: float,
               fmt: MapFormat, overlay: MapOverlay | None = None) -> MapProduct:
        key = (session_id, published.seq, published.snapshot.version, resolution_m)
        product = self._cached(key + (fmt, overlay))
        if product is None:
            grid = self._grid(key, published, cfg, resolution_m)
            segments = None
            if overlay is MapOverlay.lines:
                from cairn.graph.line_map import landmark_endpoints

                segments = landmark_endpoints(self._landmarks(session_id, published))
            product = MapProduct(_render(grid, fmt, segments),
                                 (float(grid.origin_xy[0]), float(grid.origin_xy[1])), float(grid.resolution_m))
            self._store(key + (fmt, overlay), product)
        return product

    def lines_geojson(self, session_id: str, published: Published) -> bytes:
        """The line landmarks as a GeoJSON FeatureCollection (UTF-8 JSON), map frame, m."""
        key = (session_id, published.seq, published.snapshot.version, "lines.geojson")
        body = self._cached(key)
        if body is None:
            from cairn.graph.line_map import to_geojson

            body = json.dumps(to_geojson(self._landmarks(session_id, published))).encode()
            self._store(key, body)
        return body

    def _landmarks(self, session_id: str, published: Published):
        key = (session_id, published.seq, published.snapshot.version, "landmarks")
        landmarks = self._cached(key)
        if landmarks is None:
            from cairn.graph.line_map import line_map_from_snapshot

            landmarks = line_map_from_snapshot(published.snapshot)
            self._store(key, landmarks)
        return landmarks

    def _grid(self, key: tuple, published: Published, cfg: MapConfig, resolution_m: float):
        grid = self._cached(key)
        if grid is None:
            from cairn.graph.occupancy import occupancy_from_snapshot

            grid = occupancy_from_snapshot(published.snapshot, resolution_m, cfg)
            self._store(key, grid)
        return grid

    def _cached(self, key: tuple):
        with self._lock:
            value = self._cache.get(key)
            if value is not None:
                self._cache.move_to_end(key)
            return value

    def _store(self, key: tuple, value) -> None:
        with self._lock:
            self._cache[key] = value
            while len(self._cache) > self._max:
                self._cache.popitem(last=False)


def _render(grid, fmt: MapFormat, segments=None) -> bytes:
    from cairn.graph.render import render_map_yaml, render_pgm, render_png

    if fmt is MapFormat.png:
        return render_png(grid, segments=segments)
    if fmt is MapFormat.pgm:
        return render_pgm(grid)
    return render_map_yaml(grid, "map.pgm").encode()
