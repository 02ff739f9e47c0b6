"""``cairn export``: a session's products written to files, what would otherwise take a curl per file.

TUM trajectory (evo reads it), g2o pose graph (with Cairn's stamps, edge kinds and robust
kernels as comment lines: cairn/server/graph_file.py), ROS map_server PGM + YAML (the YAML beside
the PGM, naming it), PNG map, and the line landmarks as GeoJSON.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from cairn.clients.client import CairnClient
from cairn.frontends.errors import CairnError


class ExportError(CairnError):
    """A session cannot be found or exported as asked."""


class Product(str, Enum):
    tum = "tum"
    g2o = "g2o"
    pgm = "pgm"
    png = "png"
    geojson = "geojson"


@dataclass(frozen=True)
class Exported:
    product: Product
    path: Path
    size_bytes: int


def find_session(client: CairnClient, session: str) -> dict:
    """The session with this id, or else the one with this name (several of that name: refused)."""
    sessions = client.list_sessions()
    for s in sessions:
        if s["id"] == session:
            return s
    named = [s for s in sessions if s.get("name") == session]
    if len(named) == 1:
        return named[0]
    if named:
        raise ExportError(f"{len(named)} sessions are named {session!r} ({', '.join(s['id'] for s in named)}): "
                          "give the id")
    known = ", ".join(f"{s['id']} ({s.get('name')})" for s in sessions) or "none"
    raise ExportError(f"no session with id or name {session!r}; sessions: {known}")


def export_session(client: CairnClient, session: str, paths: dict[Product, str | Path],
                   resolution_m: float | None = None) -> list[Exported]:
    """Write each product of ``paths`` ({Product: path}); ``resolution_m`` for the maps (default the session's).

    The PGM's YAML goes beside it (same name, ``.yaml``) with ``image:`` naming the PGM.
    """
    if not paths:
        raise ExportError("nothing to export: give at least one of --tum, --g2o, --pgm, --png, --geojson")
    sid = find_session(client, session)["id"]
    written: list[Exported] = []

    def write(product: Product, path: Path, body: bytes | str) -> None:
        data = body.encode() if isinstance(body, str) else body
        path.write_bytes(data)
        written.append(Exported(product, path, len(data)))

    for product, path in paths.items():
        product, path = Product(product), Path(path)
        if product is Product.tum:
            write(product, path, client.trajectory(sid, format="tum"))
        elif product is Product.g2o:
            write(product, path, client.graph_g2o(sid))
        elif product is Product.png:
            write(product, path, client.map_png(sid, resolution_m))
        elif product is Product.geojson:
            write(product, path, client.lines_geojson(sid))
        else:
            write(product, path, client.map_pgm(sid, resolution_m))
            yaml = re.sub(r"(?m)^image:.*$", f"image: {path.name}", client.map_yaml(sid, resolution_m))
            write(product, path.with_suffix(".yaml"), yaml)
    return written
