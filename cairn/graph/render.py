"""Map products of an occupancy grid: PNG for people, PGM + YAML for ROS map_server.

Image conventions are map_server's: image row 0 is the highest y (north up),
column 0 the lowest x; the YAML ``origin`` is the map-frame position of the
lower-left pixel's corner. With ``negate: 0`` a pixel v means occupancy
p = (255 - v) / 255; trinary maps hold occupied 0, free 254, unknown 205.
"""
from __future__ import annotations

import io
import logging
import os
import re
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from cairn.graph.config import MapConfig
from cairn.graph.errors import GraphError
from cairn.graph.fileio import PathOrFile, opened
from cairn.graph.occupancy import OccupancyGrid

log = logging.getLogger(__name__)

OCCUPIED_THRESH = 0.65   # p above: occupied (map_server default)
FREE_THRESH = 0.196      # p below: free (map_server default)
PIXEL_OCCUPIED = 0
PIXEL_FREE = 254
PIXEL_UNKNOWN = 205


class MapFormatError(GraphError):
    """A map image or map YAML cannot be read."""


class RenderMode(str, Enum):
    """How probabilities become grey levels."""

    trinary = "trinary"  # occupied / free / unknown by the thresholds
    scale = "scale"      # continuous: v = 255 * (1 - p)


@dataclass(frozen=True)
class MapMetadata:
    """The fields of a map_server YAML file; resolution in m, origin (x m, y m, yaw rad)."""

    image: str
    resolution_m: float
    origin: tuple[float, float, float]
    negate: bool = False
    occupied_thresh: float = OCCUPIED_THRESH
    free_thresh: float = FREE_THRESH
    mode: RenderMode = RenderMode.trinary


def grid_to_pixels(grid: OccupancyGrid, mode: RenderMode | str = RenderMode.trinary) -> np.ndarray:
    """Grey levels (H, W) uint8 in image order (row 0 = highest y)."""
    p = grid.probability()
    if RenderMode(mode) is RenderMode.trinary:
        pixels = np.full(p.shape, PIXEL_UNKNOWN, np.uint8)
        pixels[p > OCCUPIED_THRESH] = PIXEL_OCCUPIED
        pixels[p < FREE_THRESH] = PIXEL_FREE
    else:
        pixels = np.rint(255.0 * (1.0 - p)).astype(np.uint8)
    return np.ascontiguousarray(pixels[::-1])


def render_png(grid: OccupancyGrid, overlay=None, mode: RenderMode | str = RenderMode.trinary,
               overlay_rgb: tuple[int, int, int] = (220, 30, 30), segments=None,
               segments_rgb: tuple[int, int, int] = (230, 0, 0), segments_width_px: int = 2) -> bytes:
    """PNG bytes of the grid, north up; grey (L) or, with an overlay or segments, RGB.

    overlay: optional (n, 2) or (n, 3) map-frame positions / poses (m), drawn as a polyline,
    e.g. the trajectory.
    segments: optional (n, 2, 2) map-frame start and end points (m), each drawn as its own line,
    e.g. wall landmarks.
    """
    image = Image.fromarray(grid_to_pixels(grid, mode), mode="L")
    if segments is not None:
        ends = np.asarray(segments, float)
        if ends.ndim != 3 or ends.shape[1:] != (2, 2):
            raise ValueError(f"segments must be (n, 2, 2), got shape {ends.shape}")
        image = image.convert("RGB")
        draw = ImageDraw.Draw(image)
        col, row = _to_pixels(grid, ends.reshape(-1, 2))
        for c0, r0, c1, r1 in np.column_stack([col, row]).reshape(-1, 4).tolist():
            draw.line([(c0, r0), (c1, r1)], fill=segments_rgb, width=segments_width_px)
    if overlay is not None:
        pts = np.asarray(overlay, float)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise ValueError(f"overlay must be (n, 2) or (n, 3), got shape {pts.shape}")
        image = image.convert("RGB")
        col, row = _to_pixels(grid, pts)
        xy = list(zip(col.tolist(), row.tolist()))
        if len(xy) >= 2:
            ImageDraw.Draw(image).line(xy, fill=overlay_rgb, width=1)
        elif xy:
            ImageDraw.Draw(image).point(xy, fill=overlay_rgb)
    out = io.BytesIO()
    image.save(out, format="PNG", optimize=False)
    return out.getvalue()


def _to_pixels(grid: OccupancyGrid, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image (column, row) coordinates, float, of map-frame points xy (n, 2+) m; row 0 is north."""
    col = (xy[:, 0] - grid.origin_xy[0]) / grid.resolution_m - 0.5
    row = grid.shape[0] - 0.5 - (xy[:, 1] - grid.origin_xy[1]) / grid.resolution_m
    return col, row


def render_pgm(grid: OccupancyGrid, mode: RenderMode | str = RenderMode.trinary) -> bytes:
    """Binary (P5) PGM bytes, 8 bit, north up, as map_server's map_saver writes them."""
    pixels = grid_to_pixels(grid, mode)
    h, w = pixels.shape
    header = (f"P5\n# CREATOR: cairn {grid.resolution_m:.3f} m/pix\n{w} {h}\n255\n").encode("ascii")
    return header + pixels.tobytes()


def render_map_yaml(grid: OccupancyGrid, image_name: str, mode: RenderMode | str = RenderMode.trinary) -> str:
    """map_server YAML text for ``image_name`` (the PGM written next to it)."""
    x, y = (float(v) for v in grid.origin_xy)
    return (f"image: {image_name}\n"
            f"mode: {RenderMode(mode).value}\n"
            f"resolution: {grid.resolution_m!r}\n"
            f"origin: [{x!r}, {y!r}, 0.0]\n"
            f"negate: 0\n"
            f"occupied_thresh: {OCCUPIED_THRESH}\n"
            f"free_thresh: {FREE_THRESH}\n")


def read_pgm(file: PathOrFile | bytes) -> np.ndarray:
    """Grey levels (H, W) uint8, image order, of a P5 (binary) or P2 (ASCII) PGM.

    16-bit images are scaled to 8 bit.
    """
    data = file if isinstance(file, (bytes, bytearray)) else _read_bytes(file)
    # Header: magic, width, height, maxval, separated by whitespace and # comments
    tokens, pos = [], 0
    token_re = re.compile(rb"\s*(?:#[^\n]*\n\s*)*(\S+)")
    while len(tokens) < 4:
        m = token_re.match(data, pos)
        if m is None:
            raise MapFormatError(f"truncated PGM header after {tokens!r}")
        tokens.append(m.group(1))
        pos = m.end()
    magic = tokens[0]
    try:
        w, h, maxval = (int(t) for t in tokens[1:])
    except ValueError as exc:
        raise MapFormatError(f"bad PGM header {tokens!r}") from exc
    if magic not in (b"P5", b"P2") or w < 1 or h < 1 or not 0 < maxval < 65536:
        raise MapFormatError(f"not a PGM image: header {tokens!r}")
    if magic == b"P2":
        values = np.array(data[pos:].split()[: w * h], dtype=np.int64)
    else:
        dtype = np.dtype(">u2" if maxval > 255 else "u1")
        body = data[pos + 1: pos + 1 + w * h * dtype.itemsize]   # one whitespace byte after maxval
        values = np.frombuffer(body, dtype=dtype)
    if values.size != w * h:
        raise MapFormatError(f"PGM of {w}x{h} pixels holds only {values.size} values")
    if maxval != 255:
        values = np.rint(values.astype(float) * 255.0 / maxval)
    return values.astype(np.uint8).reshape(h, w)


def parse_map_yaml(text: str) -> MapMetadata:
    """The fields of a map_server YAML document (flat ``key: value`` lines)."""
    fields = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise MapFormatError(f"map YAML line is not 'key: value': {line!r}")
        fields[key.strip()] = value.strip().strip("'\"")
    missing = {"image", "resolution", "origin"} - fields.keys()
    if missing:
        raise MapFormatError(f"map YAML lacks {sorted(missing)}; has {sorted(fields)}")
    try:
        origin = tuple(float(v) for v in fields["origin"].strip("[]").split(","))
        meta = MapMetadata(
            image=fields["image"],
            resolution_m=float(fields["resolution"]),
            origin=origin,
            negate=bool(int(fields.get("negate", "0"))),
            occupied_thresh=float(fields.get("occupied_thresh", OCCUPIED_THRESH)),
            free_thresh=float(fields.get("free_thresh", FREE_THRESH)),
            mode=RenderMode(fields.get("mode", "trinary")),
        )
    except ValueError as exc:
        raise MapFormatError(f"bad map YAML value: {exc}") from exc
    if len(meta.origin) != 3 or meta.resolution_m <= 0:
        raise MapFormatError(f"map YAML origin must be [x, y, yaw] and resolution > 0, got {fields}")
    if abs(meta.origin[2]) > 1e-9:
        raise MapFormatError(f"rotated maps (origin yaw {meta.origin[2]} rad) are not supported")
    return meta


def read_map_yaml(file: PathOrFile, image: PathOrFile | bytes | None = None,
                  cfg: MapConfig | None = None) -> OccupancyGrid:
    """Occupancy grid of a map_server YAML and its image.

    ``image`` (path, open binary file or bytes) defaults to the YAML's ``image``
    field, relative to the YAML's directory. Trinary maps load with occupied
    cells at ``cfg.log_odds_max``, free at ``cfg.log_odds_min``, unknown at 0;
    scale maps with log-odds logit(p).
    """
    cfg = cfg or MapConfig()
    with opened(file, "r") as f:
        meta = parse_map_yaml(f.read())
    if image is None:
        image_path = Path(meta.image)
        if not image_path.is_absolute() and isinstance(file, (str, os.PathLike)):
            image_path = Path(file).parent / image_path
        image = image_path
    pixels = _read_image(image)
    p = pixels.astype(np.float32) / 255.0
    if not meta.negate:
        p = 1.0 - p
    if meta.mode is RenderMode.trinary:
        log_odds = np.zeros(p.shape, np.float32)
        log_odds[p > meta.occupied_thresh] = cfg.log_odds_max
        log_odds[p < meta.free_thresh] = cfg.log_odds_min
    else:
        p = np.clip(p, 1e-3, 1 - 1e-3)
        log_odds = np.log(p / (1.0 - p))
    log.debug("read map %s: %dx%d at %g m", meta.image, *pixels.shape, meta.resolution_m)
    return OccupancyGrid(log_odds[::-1].copy(), np.array(meta.origin[:2]), meta.resolution_m)


def _read_bytes(file: PathOrFile) -> bytes:
    with opened(file, "rb") as f:
        return f.read()


def _read_image(image: PathOrFile | bytes) -> np.ndarray:
    """Grey levels (H, W) uint8 of a PGM, or of any image Pillow reads (converted to grey)."""
    data = image if isinstance(image, (bytes, bytearray)) else _read_bytes(image)
    if data[:2] in (b"P5", b"P2"):
        return read_pgm(data)
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("L"), dtype=np.uint8)
    except OSError as exc:
        raise MapFormatError(f"cannot read map image: {exc}") from exc
