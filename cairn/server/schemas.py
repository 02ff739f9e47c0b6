"""Wire schemas: separate input (``*In``, ``*Create``) and output (``*Public``, ``*Out``) models.

Units are SI, angles in radians, stamps in float seconds; frames per REP-103.
NaN and infinity are refused everywhere. Limits that depend on the deployment
(beams per scan, scans per batch, ...) are checked by :func:`check_batch_limits`
against :class:`cairn.server.settings.Settings`.
"""
from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from cairn.frontends.spots import SpotError, SpotMeasurement, SpotRig
from cairn.graph.config import Pose2DConfig, SessionConfig
from cairn.server.errors import FieldError, LimitExceeded
from cairn.server.settings import Settings

# ROS pose covariance is 6x6 over (x, y, z, roll, pitch, yaw); the planar part is rows/cols 0, 1, 5.
_ROS_PLANAR = (0, 1, 5)
_PSD_TOLERANCE = 1e-9


Range = Annotated[float, Field(ge=0, description="m")]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# -- sessions -----------------------------------------------------------------
class MapSourceIn(_In):
    """Where a localisation session's map comes from: a stored map, or another session's current map."""

    map_id: str | None = Field(None, description="a map from POST /v1/maps (or made from a session earlier)")
    session_id: str | None = Field(None, description="another session of the caller: its occupancy grid now")
    resolution_m: float | None = Field(None, gt=0.005, le=2.0,
                                       description="with session_id: m per cell (default: that session's)")


class SessionCreate(_In):
    name: str | None = Field(None, max_length=200, description="free text; defaults to the id")
    config: SessionConfig | None = Field(None, description="per-session options; defaults for every field")
    map: MapSourceIn | None = Field(None, description="localise in this map instead of mapping (server.map_store)")
    initial_pose: Pose2DConfig | None = Field(None, description="with map: base pose in the map at the first scan")


class SessionStatus(BaseModel):
    """Counters of a session: what the store accepted and what the worker has processed."""

    state: str = Field(description="starting | processing | settling (computing covariances) | idle | failed | stopped")
    batches_accepted: int
    batches_processed: int
    odometry_accepted: int
    odometry_processed: int
    wheels_accepted: int = 0
    wheels_processed: int = 0
    imu_accepted: int = 0
    imu_processed: int = 0
    scans_accepted: int
    scans_processed: int = Field(description="scans the pipeline has placed (matched, or by odometry)")
    scans_handed: int = Field(0, description="scans handed to the pipeline: scans_processed + scans_pending")
    scans_pending: int = Field(0, description="scans the pipeline holds, waiting for odometry")
    waiting: str | None = Field(None, description="what the scans pending wait for, in words")
    keyframes: int = 0
    last_odometry_stamp: float | None = None
    last_scan_stamp: float | None = None
    last_wheels_stamp: float | None = None
    last_imu_stamp: float | None = None
    odometry_source: str | None = Field(
        None, description="odometry (poses) | wheels (raw ticks and IMU); set by the first batch carrying either")
    snapshot_version: int = 0
    errors: int = Field(0, description="measurements the pipeline refused (the worker went on), and the error that "
                                       "failed the session, if one did (state failed)")
    last_error: str | None = Field(None, description="the last of them; when the state is failed, why")
    pipeline: dict[str, Any] = Field(default_factory=dict, description="the pipeline's own counters and optimiser figures")


class SessionPublic(BaseModel):
    id: str
    name: str
    created: float = Field(description="unix time, s")
    config: SessionConfig
    status: SessionStatus | None = None


class SessionList(BaseModel):
    sessions: list[SessionPublic]


# -- batches ------------------------------------------------------------------
class OdometryIn(_In):
    """The robot's cumulative base pose in its odom frame at ``stamp`` (as nav_msgs/Odometry gives it)."""

    stamp: float = Field(ge=0, description="s")
    x: float = Field(description="m, odom frame")
    y: float = Field(description="m, odom frame")
    theta: float = Field(description="rad, counter-clockwise")
    covariance: list[float] | None = Field(
        None,
        description="9 numbers (3x3 row-major over x, y, theta; m², rad²) or 36 "
                    "(ROS 6x6 pose covariance; the x, y, yaw rows and columns are taken); "
                    "symmetric positive semi-definite. Absent: the session's odometry noise model.",
    )

    @field_validator("covariance")
    @classmethod
    def _covariance_is_psd(cls, value: list[float] | None) -> list[float] | None:
        if value is None:
            return None
        cov = covariance_matrix(value)
        if not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12):
            raise ValueError("must be symmetric")
        scale = max(1.0, float(np.abs(cov).max()))
        if np.linalg.eigvalsh(cov).min() < -_PSD_TOLERANCE * scale:
            raise ValueError("must be positive semi-definite")
        return value


def covariance_matrix(values: list[float]) -> np.ndarray:
    """(3, 3) covariance over (x, y, theta) from 9 or 36 wire numbers; ValueError otherwise."""
    a = np.asarray(values, dtype=float)
    if a.size == 9:
        return a.reshape(3, 3)
    if a.size == 36:
        return a.reshape(6, 6)[np.ix_(_ROS_PLANAR, _ROS_PLANAR)]
    raise ValueError(f"must have 9 (3x3) or 36 (ROS 6x6) numbers, got {a.size}")


class ScanIn(_In):
    """One sweep, sensor_msgs/LaserScan semantics: beam i at ``angle_min + i * angle_increment``.

    A range below ``range_min`` or at/above ``range_max`` means "no return".
    """

    stamp: float = Field(ge=0, description="s")
    angle_min: float = Field(description="rad, laser frame")
    angle_increment: float = Field(description="rad between beams; non-zero")
    range_min: float = Field(ge=0, description="m")
    range_max: float = Field(gt=0, description="m")
    ranges: list[Range] = Field(min_length=2, description="m, each >= 0")
    intensities: list[float] | None = Field(None, description="same length as ranges if given")

    @field_validator("angle_increment")
    @classmethod
    def _nonzero_increment(cls, value: float) -> float:
        if value == 0:
            raise ValueError("must not be zero")
        return value

    def field_errors(self, prefix: str) -> list[FieldError]:
        """Cross-field rules the types cannot say; paths start with ``prefix`` (e.g. ``scans[3]``)."""
        errors = []
        if self.range_min >= self.range_max:
            errors.append(FieldError(f"{prefix}.range_min",
                                     f"{self.range_min!r} must be below range_max {self.range_max!r}"))
        if self.intensities is not None and len(self.intensities) != len(self.ranges):
            errors.append(FieldError(f"{prefix}.intensities",
                                     f"{len(self.intensities)} values but ranges has {len(self.ranges)}"))
        return errors


class WheelTicksIn(_In):
    """Cumulative wheel encoder counts at ``stamp`` (differential drive); geometry in the session's ``wheels`` config.

    Counts are monotone cumulative numbers (a driver whose counter wraps unwraps it); forward is positive.
    """

    stamp: float = Field(ge=0, description="s")
    left_ticks: float = Field(description="cumulative count of the left wheel since any fixed origin")
    right_ticks: float = Field(description="cumulative count of the right wheel")


class ImuIn(_In):
    """Gyro yaw rate about the base's z axis at ``stamp``."""

    stamp: float = Field(ge=0, description="s")
    yaw_rate: float = Field(description="rad/s, counter-clockwise positive")


class SpotIn(_In):
    """A laser spot imaged by the session's camera (seed 001 eq. 3.24): its pixel centre and the laser's range.

    The laser and its camera are in the session's ``spots`` config; pixels must lie inside that camera's image.
    """

    stamp: float = Field(ge=0, description="s")
    laser_id: str = Field(min_length=1, max_length=100, description="a laser of the session's spots.lasers")
    u: float = Field(description="pixel column of the spot centre, px")
    v: float = Field(description="pixel row of the spot centre, px")
    range: float = Field(gt=0, description="the spot laser's measured range l, m")
    sigma_px: float | None = Field(None, gt=0, description="pixel noise, px (default: spots.sigma_px)")
    sigma_range: float | None = Field(None, gt=0, description="range noise, m (default: spots.sigma_range_m)")


class BatchIn(_In):
    """Measurements to append to a session. Inside a batch each stream's stamps strictly increase,
    and each stream's first stamp must be newer than the last one the session accepted.

    Odometry comes either as poses (``odometry``) or raw (``wheels``, optionally with ``imu``):
    one source per session, so a batch never carries both and a session that accepted one
    refuses the other (422)."""

    batch_id: str = Field(min_length=1, max_length=200, description="client-chosen; a retry with the same id is not applied twice")
    odometry: list[OdometryIn] = Field(default_factory=list)
    scans: list[ScanIn] = Field(default_factory=list)
    wheels: list[WheelTicksIn] = Field(default_factory=list, description="raw encoder counts, instead of odometry")
    imu: list[ImuIn] = Field(default_factory=list, description="yaw rates, with wheels")
    spots: list[SpotIn] = Field(default_factory=list, description="camera-imaged laser spots")

    def field_errors(self) -> list[FieldError]:
        """Every rule the types cannot say: stamp order per stream, one odometry source, range limits,
        intensities length."""
        errors = []
        for stream in ("wheels", "imu"):
            if self.odometry and getattr(self, stream):
                errors.append(FieldError(stream, "a batch carries odometry poses or raw wheels/imu, not both"
                                                 " (one odometry source per session)"))
        for stream in ("odometry", "scans", "wheels", "imu"):
            items = getattr(self, stream)
            for k in range(1, len(items)):
                if items[k].stamp <= items[k - 1].stamp:
                    errors.append(FieldError(
                        f"{stream}[{k}].stamp",
                        f"{items[k].stamp!r} is not after {stream}[{k - 1}].stamp {items[k - 1].stamp!r};"
                        " stamps must strictly increase within a stream"))
        for i, scan in enumerate(self.scans):
            errors.extend(scan.field_errors(f"scans[{i}]"))
        # Several lasers may be imaged in one frame: spot stamps strictly increase per laser
        last: dict[str, tuple[int, float]] = {}
        for k, spot in enumerate(self.spots):
            if spot.laser_id in last and spot.stamp <= last[spot.laser_id][1]:
                j, stamp = last[spot.laser_id]
                errors.append(FieldError(f"spots[{k}].stamp", f"{spot.stamp!r} is not after spots[{j}].stamp "
                                                              f"{stamp!r} of the same laser {spot.laser_id!r}"))
            last[spot.laser_id] = (k, spot.stamp)
        return errors

    def payload(self) -> dict[str, Any]:
        """What the store keeps: the measurements, without the batch id."""
        payload = self.model_dump(mode="json", include={"odometry", "scans", "wheels", "imu", "spots"})
        # Absent raw streams stay absent, so pose batches keep the digest they always had
        return {k: v for k, v in payload.items() if v or k in ("odometry", "scans")}


# frontends.spots field names -> the wire's
_SPOT_FIELDS = {"u_px": "u", "v_px": "v", "range_m": "range", "laser_id": "laser_id"}


def spot_errors(batch: BatchIn, rig: SpotRig) -> list[FieldError]:
    """The session-specific rules of a batch's spots: a known laser, a pixel inside its camera's image."""
    errors = []
    for k, spot in enumerate(batch.spots):
        try:
            SpotMeasurement(spot.laser_id, spot.u, spot.v, spot.range).check(rig)
        except SpotError as exc:
            errors.append(FieldError(f"spots[{k}].{_SPOT_FIELDS.get(exc.field, exc.field)}", exc.reason))
    return errors


def angular_step_error(scan: ScanIn, prefix: str, max_beams: int) -> FieldError | None:
    """An ``angle_increment`` finer than 2π / ``max_beams``: a full turn at that step would be more beams than a
    scan may have, and a matcher that lays a scan on its panoramic grid (X1SMSM) would make that many."""
    finest_rad = 2 * math.pi / max_beams
    if abs(scan.angle_increment) < finest_rad:
        return FieldError(f"{prefix}.angle_increment",
                          f"{scan.angle_increment!r} rad is finer than 2π / {max_beams} = {finest_rad:.4g} rad "
                          "(a full turn at most CAIRN_MAX_BEAMS_PER_SCAN beams)")
    return None


def check_batch_limits(batch: BatchIn, settings: Settings) -> None:
    """Raise LimitExceeded naming every field over a documented limit."""
    errors = []
    if len(batch.scans) > settings.max_scans_per_batch:
        errors.append(FieldError("scans", f"{len(batch.scans)} scans, at most {settings.max_scans_per_batch} per batch"))
    if len(batch.odometry) > settings.max_odometry_per_batch:
        errors.append(FieldError(
            "odometry", f"{len(batch.odometry)} messages, at most {settings.max_odometry_per_batch} per batch"))
    for stream in ("wheels", "imu"):
        if len(getattr(batch, stream)) > settings.max_odometry_per_batch:
            errors.append(FieldError(stream, f"{len(getattr(batch, stream))} messages, at most "
                                             f"{settings.max_odometry_per_batch} per batch (the odometry limit)"))
    for i, scan in enumerate(batch.scans):
        if len(scan.ranges) > settings.max_beams_per_scan:
            errors.append(FieldError(
                f"scans[{i}].ranges", f"{len(scan.ranges)} beams, at most {settings.max_beams_per_scan} per scan"))
    if errors:
        raise LimitExceeded("the batch is over a documented size limit", errors)


class BatchAccepted(BaseModel):
    batch_id: str
    seq: int = Field(description="position of the batch in the session's log, from 1")
    duplicate: bool = Field(description="true: this batch_id had already been accepted; nothing was applied again")
    odometry: int = Field(description="odometry messages accepted in this batch")
    scans: int = Field(description="scans accepted in this batch")
    wheels: int = Field(0, description="wheel messages accepted in this batch")
    imu: int = Field(0, description="imu messages accepted in this batch")
    spots: int = Field(0, description="camera spots accepted in this batch")


class SpotOut(BaseModel):
    """A processed camera spot, triangulated and carried into the map frame at the current estimate."""

    stamp: float = Field(description="s")
    laser_id: str
    u: float = Field(description="px")
    v: float = Field(description="px")
    range: float = Field(description="m")
    point: list[float] = Field(description="(x, y, z) of the spot, map frame, m")
    covariance: list[list[float]] = Field(description="3x3 covariance of the point from pixel and range noise, m^2")
    wall: int | None = Field(description="index of the session's spots.walls it lies on, if any")
    landmark: int | None = Field(description="line landmark id it lies on, if any")
    factor: bool = Field(description="true: the spot constrains the trajectory (it has a wall)")


class SpotsOut(BaseModel):
    session_id: str
    seq: int = Field(description="the batch seq the estimate reflects")
    spots: list[SpotOut]


class FlushResult(BaseModel):
    processed_seq: int = Field(description="every batch up to this seq is processed and published")
    status: SessionStatus


# -- products -----------------------------------------------------------------
class TrajectoryPose(BaseModel):
    stamp: float = Field(description="s")
    x: float = Field(description="m, map frame")
    y: float = Field(description="m, map frame")
    theta: float = Field(description="rad")
    covariance: list[float] | None = Field(None, description="3x3 row-major over x, y, theta when asked for and available")


class TrajectoryOut(BaseModel):
    session_id: str
    frame: str = "map"
    snapshot_version: int
    covariance_available: bool
    poses: list[TrajectoryPose]


class Problem(BaseModel):
    """RFC 9457 problem details, with the offending fields."""

    class Error(BaseModel):
        field: str = Field(description="human-readable path, e.g. scans[3].ranges[17]")
        reason: str

    type: str
    title: str
    status: int
    detail: str
    errors: list[Error] = Field(default_factory=list)
