"""Wire schemas of stored maps and of /localize (input and output models kept apart)."""
from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from cairn.graph.config import Pose2DConfig
from cairn.server.schemas import MapSourceIn, ScanIn  # noqa: F401  (MapSourceIn: used with SessionCreate)


MAX_SEGMENTS = 10_000   # wall segments of one map: each map-scan ray is cast against all of them


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class MapUpload(_In):
    """A ROS map_server pair: the PGM image (base64, P5 or P2) and its YAML text."""

    name: str | None = Field(None, max_length=200)
    pgm_base64: str = Field(description="the image file's bytes, base64 (standard alphabet)")
    yaml: str = Field(max_length=10_000, description="map_server YAML: resolution (m/pixel), origin [x, y, yaw], "
                                                     "optional negate, occupied_thresh, free_thresh, mode")
    segments: list[tuple[float, float, float, float]] | None = Field(
        None, max_length=MAX_SEGMENTS,
        description="optional wall segments [x0, y0, x1, y1], map frame, m (each end within 1e6 m of the origin): "
                    "map-scans are cast into them")


class MapPublic(BaseModel):
    id: str
    name: str
    created: float = Field(description="unix time, s")
    source: str = Field(description="upload | session:<id>")
    width: int = Field(description="cells along x")
    height: int = Field(description="cells along y")
    resolution_m: float
    origin: tuple[float, float, float] = Field(description="map-frame pose of the lower-left cell's corner")
    segments: int = Field(0, description="wall segments stored with the map")


class LocalizeIn(_In):
    """A scan to place in the session's map, from a pose hypothesis (none: global localisation)."""

    scan: ScanIn
    pose: Pose2DConfig | None = Field(None, description="base pose hypothesis, map frame; none: global (seed 004 §8)")
    matcher: str | None = Field(None, pattern="^(auto|x1smsm|icp)$", description="default: the session's")


class LocalizeOut(BaseModel):
    pose: Pose2DConfig = Field(description="corrected base pose, map frame")
    covariance: list[float] = Field(description="3x3 row-major over (x, y, theta)")
    matcher: str
    usable: bool = Field(description="the match passed the session's quality gates")
    quality: dict[str, Any] = Field(description="ICP: inlier_ratio, rmse_m, ...; X1SMSM: mean_abs_m (CAER/Ns), ...")
    map_id: str | None = None
