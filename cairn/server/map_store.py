"""Stored maps and localisation sessions: the glue between the wire, the store and graph.localisation.

A map is stored as the ROS map_server pair (PGM bytes + YAML text) it was uploaded as,
or rendered from another session's published estimate (trinary, at that session's
map resolution unless asked), with that session's line landmarks as wall segments
when it had lines on. A localisation session's config names its map
(``localisation.map_id``); its worker runs :class:`cairn.graph.localisation.LocalisationPipeline`.
Maps are owned like sessions: another key's map is a 404.

An upload's YAML numbers are bounded (:func:`yaml_field_errors`): a resolution of
(0.005, 2] m per pixel like every other map of the service, an origin within
``MAX_COORDINATE_M`` of the frame's origin, thresholds in [0, 1], free below occupied;
each refusal is a 422 naming ``yaml.<key>``. A /localize scan is held to the beam limit,
and its estimated map-scan rays to a budget (server.localize_limits).
"""
from __future__ import annotations

import base64
import binascii
import hmac
import io
import math
import threading
import time
import uuid
from collections import OrderedDict

import numpy as np

from cairn.graph.config import LocalisationConfig, SessionConfig
from cairn.graph.errors import GraphError
from cairn.server.errors import FieldError, InvalidMap, LimitExceeded, ServiceError, UnknownMap, UnknownSession
from cairn.server.localize_limits import (
    REGISTRATION_MAP_SCANS,
    GlobalLocalizeSlots,
    check_rays,
    global_rays,
    panoramic_beams,
)
from cairn.server.map_schemas import LocalizeIn, LocalizeOut, MapPublic, MapSourceIn, MapUpload
from cairn.server.schemas import angular_step_error
from cairn.server.settings import Settings
from cairn.server.store import MapRecord, Store

MAP_ID_HEX = 12
_CACHE_MAPS = 4
RESOLUTION_BOUNDS_M = (0.005, 2.0)   # (exclusive, inclusive), as MapConfig.resolution_m
MAX_COORDINATE_M = 1e6               # an origin or segment end further from the map frame's origin is refused


class ScanNotLocalised(ServiceError):
    """/localize: the scan could not be matched against the map from the hypothesis."""

    status, title, slug = 422, "Scan not localised", "scan-not-localised"


def new_map_id() -> str:
    return "m" + uuid.uuid4().hex[:MAP_ID_HEX]


def _visible(record: MapRecord, owner: str | None) -> bool:
    return owner is None or (record.owner is not None and hmac.compare_digest(record.owner, owner))


def get_map(store: Store, map_id: str, owner: str | None) -> MapRecord:
    """The caller's map; another key's is reported as unknown."""
    record = store.get_map(map_id)
    if not _visible(record, owner):
        raise UnknownMap(map_id)
    return record


def yaml_field_errors(text: str) -> list[FieldError]:
    """The map_server YAML's numbers out of bounds, each naming ``yaml.<key>``; what does not parse as a number
    is left to graph.render.parse_map_yaml (which names ``yaml``)."""
    fields = {}
    for line in text.splitlines():
        key, sep, value = line.split("#", 1)[0].partition(":")
        if sep:
            fields[key.strip()] = value.strip().strip("'\"")
    errors = []

    def numbers(key: str) -> list[float] | None:
        try:
            return [float(v) for v in fields[key].strip("[]").split(",")] if key in fields else None
        except ValueError:
            return None

    if (res := numbers("resolution")) is not None and len(res) == 1:
        lo, hi = RESOLUTION_BOUNDS_M
        if not (math.isfinite(res[0]) and lo < res[0] <= hi):
            errors.append(FieldError("yaml.resolution", f"{res[0]!r} m per pixel; must be above {lo} and at most {hi}"))
    if (origin := numbers("origin")) is not None:
        if not all(math.isfinite(v) for v in origin):
            errors.append(FieldError("yaml.origin", f"{origin!r}: every number must be finite"))
        elif any(abs(v) > MAX_COORDINATE_M for v in origin[:2]):
            errors.append(FieldError("yaml.origin", f"{origin[:2]!r} m: x and y must be within "
                                                    f"{MAX_COORDINATE_M:g} m of the map frame's origin"))
    thresholds = {}
    for key in ("occupied_thresh", "free_thresh"):
        if (v := numbers(key)) is not None and len(v) == 1:
            if not (math.isfinite(v[0]) and 0.0 <= v[0] <= 1.0):
                errors.append(FieldError(f"yaml.{key}", f"{v[0]!r}: a probability, from 0 to 1"))
            else:
                thresholds[key] = v[0]
    if len(thresholds) == 2 and thresholds["free_thresh"] >= thresholds["occupied_thresh"]:
        errors.append(FieldError("yaml.free_thresh", f"{thresholds['free_thresh']!r} must be below occupied_thresh "
                                                     f"{thresholds['occupied_thresh']!r}"))
    return errors


def segment_errors(segments) -> list[FieldError]:
    """Wall segments with an end further than MAX_COORDINATE_M from the map frame's origin."""
    return [FieldError(f"segments[{i}]", f"an end lies further than {MAX_COORDINATE_M:g} m from the origin")
            for i, seg in enumerate(segments or []) if any(abs(v) > MAX_COORDINATE_M for v in seg)]


def _grid(record_pgm: bytes, yaml: str):
    """The occupancy grid of a PGM + YAML pair; InvalidMap naming the field at fault."""
    from cairn.graph.render import MapFormatError, parse_map_yaml, read_map_yaml, read_pgm

    if errors := yaml_field_errors(yaml):
        raise InvalidMap(f"map YAML: {errors[0].field.removeprefix('yaml.')} is out of bounds", errors)
    try:
        parse_map_yaml(yaml)
    except MapFormatError as exc:
        raise InvalidMap(f"map YAML: {exc}", [FieldError("yaml", str(exc))]) from None
    try:
        read_pgm(record_pgm)
    except MapFormatError as exc:
        raise InvalidMap(f"map image: {exc}", [FieldError("pgm_base64", str(exc))]) from None
    return read_map_yaml(io.StringIO(yaml), record_pgm)


def _check_usable(grid, segments) -> None:
    from cairn.graph.localisation_map import LocalisationMap

    try:
        LocalisationMap(grid, None if segments is None else np.asarray(segments, float).reshape(-1, 2, 2))
    except GraphError as exc:
        raise InvalidMap(f"map cannot localise: {exc}", [FieldError("pgm_base64", str(exc))]) from None


def map_from_upload(store: Store, body: MapUpload, owner: str | None) -> MapRecord:
    """Check and store an uploaded map_server pair."""
    try:
        pgm = base64.b64decode(body.pgm_base64, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidMap("pgm_base64 is not base64", [FieldError("pgm_base64", f"not base64: {exc}")]) from None
    if errors := segment_errors(body.segments):
        raise InvalidMap("a wall segment is out of bounds", errors)
    grid = _grid(pgm, body.yaml)
    _check_usable(grid, body.segments)
    map_id = new_map_id()
    return store.create_map(MapRecord(map_id, body.name or map_id, time.time(), pgm, body.yaml,
                                      None if body.segments is None else [list(s) for s in body.segments],
                                      "upload", owner))


def map_from_session(manager, source: MapSourceIn, owner: str | None) -> MapRecord:
    """Store the current occupancy grid (and line landmarks, if it has them on) of one of the caller's sessions."""
    from cairn.graph.line_map import landmark_endpoints, line_map_from_snapshot
    from cairn.graph.occupancy import occupancy_from_snapshot
    from cairn.graph.render import render_map_yaml, render_pgm

    session_id = source.session_id
    if owner is not None and not manager.owned_by(session_id, owner):
        raise UnknownSession(session_id)
    record = manager.get(session_id)
    cfg = SessionConfig.model_validate(record.config)
    snapshot = manager.worker(session_id).published.snapshot
    if len(snapshot.keyframe_index) == 0:
        raise InvalidMap(f"session {session_id!r} has no map yet (no processed scan)",
                         [FieldError("map.session_id", "no processed scan yet")])
    grid = occupancy_from_snapshot(snapshot, source.resolution_m or cfg.map.resolution_m, cfg.map)
    segments = None
    if cfg.lines.enabled:
        ends = landmark_endpoints(line_map_from_snapshot(snapshot))
        segments = ends.reshape(-1, 4).tolist() if len(ends) else None
    _check_usable(grid, segments)
    map_id = new_map_id()
    return manager.store.create_map(MapRecord(map_id, f"{record.name} map", time.time(), render_pgm(grid),
                                              render_map_yaml(grid, "map.pgm"), segments,
                                              f"session:{session_id}", owner))


def map_public(record: MapRecord) -> MapPublic:
    from cairn.graph.render import parse_map_yaml, read_pgm

    meta = parse_map_yaml(record.yaml)
    h, w = read_pgm(record.pgm).shape
    return MapPublic(id=record.id, name=record.name, created=record.created, source=record.source, width=w,
                     height=h, resolution_m=meta.resolution_m, origin=meta.origin,
                     segments=len(record.segments or []))


def session_config_for(manager, config: SessionConfig | None, source: MapSourceIn | None, initial_pose,
                       owner: str | None) -> SessionConfig | None:
    """The config of a new session: with a map source, a localisation session in that map."""
    if source is None:
        return config
    if (source.map_id is None) == (source.session_id is None):
        raise InvalidMap("name exactly one of map.map_id and map.session_id",
                         [FieldError("map", "exactly one of map_id, session_id")])
    map_id = source.map_id
    if map_id is None:
        map_id = map_from_session(manager, source, owner).id
    else:
        get_map(manager.store, map_id, owner)
    config = config or SessionConfig()
    loc = config.localisation or LocalisationConfig()
    loc = loc.model_copy(update={"map_id": map_id, **({"initial_pose": initial_pose} if initial_pose else {})})
    return config.model_copy(update={"localisation": loc})


class LocalisationMaps:
    """LocalisationMaps built from stored maps, a few kept (building one takes a kd-tree and a distance transform)."""

    def __init__(self, store: Store):
        self._store = store
        self._lock = threading.Lock()
        self._cache: OrderedDict[tuple, object] = OrderedDict()

    def get(self, map_id: str, occupied_threshold: float):
        from cairn.graph.localisation_map import LocalisationMap

        key = (map_id, occupied_threshold)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        record = self._store.get_map(map_id)
        segs = None if record.segments is None else np.asarray(record.segments, float).reshape(-1, 2, 2)
        lmap = LocalisationMap(_grid(record.pgm, record.yaml), segs, occupied_threshold)
        with self._lock:
            self._cache[key] = lmap
            while len(self._cache) > _CACHE_MAPS:
                self._cache.popitem(last=False)
        return lmap


def localisation_factory(maps: LocalisationMaps, fallback):
    """A pipeline factory: LocalisationPipeline for configs with a localisation section, else ``fallback``."""
    def build(config: SessionConfig):
        if config.localisation is None or config.localisation.map_id is None:
            return fallback(config)
        from cairn.graph.localisation import LocalisationPipeline

        return LocalisationPipeline(config, maps.get(config.localisation.map_id,
                                                     config.localisation.occupied_threshold))
    return build


def localize(manager, maps: LocalisationMaps, session_id: str, body: LocalizeIn, settings: Settings,
             slots: GlobalLocalizeSlots) -> LocalizeOut:
    """Correct a pose hypothesis (or find the pose, none given) of one scan in a localisation session's map.

    The scan is held to CAIRN_MAX_BEAMS_PER_SCAN (413) and its map-scan rays to CAIRN_MAX_GLOBAL_LOCALIZE_RAYS
    (422); a global localisation takes one of ``slots`` (503 when none is free)."""
    from cairn.frontends.errors import CairnError
    from cairn.frontends.scan import LaserScan
    from cairn.graph.config import LocalisationMatcher
    from cairn.graph.localisation import is_panoramic, localise_globally, match_scan

    cfg = SessionConfig.model_validate(manager.get(session_id).config)
    if cfg.localisation is None or cfg.localisation.map_id is None:
        raise InvalidMap("this is a mapping session; /localize needs a session created with a map",
                         [FieldError("session_id", "not a localisation session")])
    loc = cfg.localisation if body.matcher is None else cfg.localisation.model_copy(
        update={"matcher": LocalisationMatcher(body.matcher)})
    s = body.scan
    if len(s.ranges) > settings.max_beams_per_scan:
        raise LimitExceeded("the scan is over a documented size limit", [FieldError(
            "scan.ranges", f"{len(s.ranges)} beams, at most {settings.max_beams_per_scan} per scan")])
    errors = body.scan.field_errors("scan")
    if step := angular_step_error(s, "scan", settings.max_beams_per_scan):
        errors.append(step)
    if errors:
        raise InvalidMap("the scan is inconsistent", errors)
    scan = LaserScan(stamp=s.stamp, angle_min=s.angle_min, angle_increment=s.angle_increment,
                     range_min=s.range_min, range_max=s.range_max, ranges=np.array(s.ranges, float))
    lmap = maps.get(loc.map_id, loc.occupied_threshold)
    base2laser = np.array([cfg.base2laser.x, cfg.base2laser.y, cfg.base2laser.theta])
    n_beams = panoramic_beams(len(s.ranges), s.angle_increment)
    try:
        if body.pose is None:
            hypotheses = len(lmap.hypotheses(loc.global_spacing_m, loc.global_headings))
            check_rays(global_rays(n_beams, hypotheses, loc.global_top), settings.max_global_localize_rays,
                       f"global localisation of a {n_beams}-beam scan over {hypotheses} hypotheses",
                       "send a scan of fewer beams, a pose hypothesis, or use a session with a coarser "
                       "localisation.global_spacing_m (or fewer global_headings, a smaller global_top)")
            with slots:
                m = localise_globally(lmap, scan, base2laser, loc)
        else:
            if loc.matcher is LocalisationMatcher.x1smsm or (loc.matcher is LocalisationMatcher.auto
                                                             and is_panoramic(scan)):
                check_rays(float(n_beams) * REGISTRATION_MAP_SCANS, settings.max_global_localize_rays,
                           f"an X1SMSM match of a {n_beams}-beam scan", "send fewer beams, or ask for matcher icp")
            m = match_scan(lmap, scan, base2laser, np.array([body.pose.x, body.pose.y, body.pose.theta]), loc)
    except ServiceError:   # a limit refused it before matching (the ray budget, the slots)
        raise
    except CairnError as exc:
        raise ScanNotLocalised(f"the scan could not be matched: {exc}", [FieldError("scan", str(exc))]) from None
    return LocalizeOut(pose={"x": float(m.pose[0]), "y": float(m.pose[1]), "theta": float(m.pose[2])},
                       covariance=np.asarray(m.covariance, float).ravel().tolist(), matcher=m.matcher,
                       usable=m.usable, quality=m.quality, map_id=loc.map_id)
