"""Replay a CARMEN log through a running Cairn service, as a robot would stream it.

Each batch holds consecutive scans, each with the odometry pose at its stamp.
With ``odometry_source=wheels`` the batches carry raw encoder ticks (40 Hz) and
IMU yaw rates (100 Hz) synthesised from the log's odometry poses instead
(:mod:`cairn.clients.wheel_synth`), and the session config states the wheel geometry
used: this is how the shared logs, which hold only poses, exercise the wheel
path. Each batch then carries the wheel and IMU messages up to one wheel period
past its last scan, so its scans are covered. Batch ids are deterministic (``{session}-{index:06d}``), so re-sending after a
server restart or a lost reply is safe: the server applies each batch once.

:func:`replay_streams` sends streams that come at their own rates (a ROS bag's scans and
odometry, :mod:`cairn.clients.rosbag`): each batch carries its scans and the odometry up to the first
message at or after its last scan, so every scan in it is covered.

On a terminal the progress bar follows the service's processing, not only the posting: scans
processed, keyframes, loops closed and rejected, and the rate, from the session's status
(polled every ``PROGRESS_POLL_S``) until everything posted is processed.
"""
from __future__ import annotations

import bisect
import logging
import math
import time
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import IO, Any, Mapping

from cairn.clients.carmen import CarmenLog, CarmenScan
from cairn.clients.client import CairnClient, FlushTimedOut
from cairn.clients.progress import ProgressBar, processing_detail
from cairn.clients.wheel_synth import WheelStreams, synthesize_wheel_streams
from cairn.frontends.errors import CairnError

log = logging.getLogger(__name__)

DEFAULT_FLUSH_TIMEOUT_S = 1800.0
# One flush request waits at most this long; replay asks again until done
_FLUSH_POLL_S = 60.0
PROGRESS_POLL_S = 0.5   # the progress bar reads the session's status at most this often


WHEEL_RATE_HZ = 40.0    # synthesised encoder messages (seed 002 §3.2's robot)
IMU_RATE_HZ = 100.0     # synthesised gyro messages


class ReplayError(CairnError):
    """A log cannot be replayed as given, or the service did not finish processing it."""


class OdometrySource(str, Enum):
    """What a replay sends as odometry."""

    poses = "poses"     # the log's odometry poses
    wheels = "wheels"   # encoder ticks and IMU yaw rates synthesised from those poses


@dataclass(frozen=True)
class ReplayResult:
    """What a replay sent and how long it took (wall clock, s)."""

    session_id: str
    session_name: str
    scans_sent: int
    batches: int
    duplicates: int
    post_s: float
    flush_s: float
    wall_s: float
    tum_path: Path | None = None
    map_path: Path | None = None
    status: dict = field(default_factory=dict, repr=False)  # the session status after the flush

    @property
    def scans_per_s(self) -> float:
        """Scans sent and processed per second of wall time."""
        return self.scans_sent / self.wall_s if self.wall_s > 0 else float("inf")

    def summary(self) -> str:
        return (f"replayed {self.scans_sent} scans in {self.batches} batches, "
                f"{self.wall_s:.1f} s wall ({self.scans_per_s:.1f} scans/s; "
                f"post {self.post_s:.1f} s, processing tail {self.flush_s:.1f} s), "
                f"session {self.session_id}")


def batch_id(session_name: str, index: int) -> str:
    """Deterministic id of batch ``index`` of a replay."""
    return f"{session_name}-{index:06d}"


def scan_message(scan: CarmenScan, carmen: CarmenLog) -> dict[str, Any]:
    """A scan as the API's sensor_msgs/LaserScan-like entry (SI units, rad)."""
    return {
        "stamp": scan.stamp,
        "angle_min": scan.angle_min,
        "angle_increment": scan.angle_increment,
        "range_min": carmen.range_min_m,
        "range_max": carmen.max_range_m,
        "ranges": scan.ranges.tolist(),
    }


def odometry_message(scan: CarmenScan) -> dict[str, Any]:
    """The odom2base pose the robot reported at the scan's stamp."""
    x, y, theta = (float(v) for v in scan.odom)
    return {"stamp": scan.stamp, "x": x, "y": y, "theta": theta}


def replay_log(client: CairnClient, carmen: CarmenLog, session_name: str,
               config: Mapping[str, Any] | None = None, batch_size: int = 20,
               progress: bool = True, progress_stream: IO[str] | None = None,
               tum_path: str | Path | None = None, map_path: str | Path | None = None,
               flush_timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S,
               session_id: str | None = None,
               odometry_source: OdometrySource | str = OdometrySource.poses) -> ReplayResult:
    """Create a session (or resume ``session_id``), stream the log, wait until processed.

    Writes the TUM trajectory to ``tum_path`` and the map PNG to ``map_path`` when given.
    ``odometry_source=wheels`` sends synthesised wheel ticks and IMU yaw rates instead of poses,
    with the geometry of the config's ``wheels`` (the defaults where it is silent; a resumed
    session's own).
    """
    odometry_source = OdometrySource(odometry_source)
    if batch_size < 1:
        raise ReplayError(f"batch_size must be at least 1, got {batch_size}")
    if not carmen.stamps_increasing:
        raise ReplayError("the log's stamps are not strictly increasing; "
                          "replay log.with_steady_clock() instead")
    t0 = time.monotonic()
    streams = None
    if odometry_source is OdometrySource.wheels:
        if session_id is not None:
            config = client.get_session(session_id)["config"]
        config = with_wheel_geometry(config)
        streams = wheel_streams(carmen, config["wheels"])
    if session_id is None:
        session_id = client.create_session(session_name, dict(config) if config is not None else None)["id"]
    log.info("replaying %d scans into session %s", len(carmen), session_id)

    # Stream the scans in batches of consecutive stamps
    scans, batches, duplicates = carmen.scans, 0, 0
    with ProgressBar(len(scans), "scans processed", stream=progress_stream, quiet=not progress) as bar:
        watch = ProcessingWatch(client, session_id, bar)
        for index, start in enumerate(range(0, len(scans), batch_size)):
            chunk = scans[start:start + batch_size]
            if streams is None:
                ack = client.post_batch(session_id, batch_id(session_name, index),
                                        odometry=[odometry_message(s) for s in chunk],
                                        scans=[scan_message(s, carmen) for s in chunk])
            else:
                # Raw streams up to one wheel period past the batch's last scan (all of them at the end)
                lo = -1.0 if start == 0 else scans[start - 1].stamp + 1.0 / WHEEL_RATE_HZ
                last = start + batch_size >= len(scans)
                hi = float("inf") if last else chunk[-1].stamp + 1.0 / WHEEL_RATE_HZ
                ack = client.post_batch(session_id, batch_id(session_name, index),
                                        scans=[scan_message(s, carmen) for s in chunk],
                                        wheels=streams.wheel_messages(lo, hi), imu=streams.imu_messages(lo, hi))
            batches += 1
            duplicates += bool(ack.get("duplicate"))
            watch.posted(start + len(chunk))
        post_s = time.monotonic() - t0
        # Wait for the worker to process everything accepted
        status = watch.wait(flush_timeout_s)
    return _finish(client, session_id, session_name, len(scans), batches, duplicates, t0, post_s, status,
                   tum_path, map_path)


def replay_streams(client: CairnClient, scans: list[dict[str, Any]], session_name: str,
                   odometry: list[dict[str, Any]] = (), wheels: list[dict[str, Any]] = (),
                   imu: list[dict[str, Any]] = (), config: Mapping[str, Any] | None = None, batch_size: int = 20,
                   progress: bool = True, progress_stream: IO[str] | None = None,
                   tum_path: str | Path | None = None, map_path: str | Path | None = None,
                   flush_timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S, session_id: str | None = None) -> ReplayResult:
    """Create a session (or resume ``session_id``), stream wire ``scans`` with odometry poses, or with
    raw ``wheels`` and ``imu``, and wait until everything is processed.

    Every list in strictly increasing stamp order, each at its own rate (a ROS bag's topics).
    Batch k carries ``batch_size`` scans and the odometry (or wheel) messages after batch k-1's up
    to the first one at or after its last scan, so each of its scans is covered; the IMU up to the
    same stamp. The last batch carries all that is left.
    """
    if batch_size < 1:
        raise ReplayError(f"batch_size must be at least 1, got {batch_size}")
    streams = {"odometry": list(odometry), "wheels": list(wheels), "imu": list(imu)}
    for what, items in (("scans", scans), *streams.items()):
        stamps = [m["stamp"] for m in items]
        if any(b <= a for a, b in zip(stamps, stamps[1:])):
            raise ReplayError(f"{what}: stamps are not strictly increasing")
    if not scans:
        raise ReplayError("no scans to replay")
    primary = streams["odometry"] or streams["wheels"]
    if not primary:
        raise ReplayError("no odometry (poses or wheel ticks) to place the scans with")
    stamps_of = {name: [m["stamp"] for m in items] for name, items in streams.items()}
    primary_stamps = [m["stamp"] for m in primary]
    t0 = time.monotonic()
    if session_id is None:
        session_id = client.create_session(session_name, dict(config) if config is not None else None)["id"]
    log.info("replaying %d scans into session %s", len(scans), session_id)
    batches = duplicates = 0
    sent = dict.fromkeys(streams, 0)                 # per stream: messages sent so far
    with ProgressBar(len(scans), "scans processed", stream=progress_stream, quiet=not progress) as bar:
        watch = ProcessingWatch(client, session_id, bar)
        for index, start in enumerate(range(0, len(scans), batch_size)):
            chunk = scans[start:start + batch_size]
            if start + batch_size >= len(scans):
                upto = float("inf")
            else:   # the first primary message at or after the chunk's last scan covers it
                cover = bisect.bisect_left(primary_stamps, chunk[-1]["stamp"])
                upto = primary_stamps[min(cover, len(primary_stamps) - 1)]
            parts = {}
            for name, items in streams.items():
                end = bisect.bisect_right(stamps_of[name], upto)
                parts[name], sent[name] = items[sent[name]:max(end, sent[name])], max(end, sent[name])
            ack = client.post_batch(session_id, batch_id(session_name, index), scans=chunk, **parts)
            batches += 1
            duplicates += bool(ack.get("duplicate"))
            watch.posted(start + len(chunk))
        post_s = time.monotonic() - t0
        status = watch.wait(flush_timeout_s)
    return _finish(client, session_id, session_name, len(scans), batches, duplicates, t0, post_s, status,
                   tum_path, map_path)


def _finish(client: CairnClient, session_id: str, session_name: str, scans_sent: int, batches: int,
            duplicates: int, t0: float, post_s: float, status: dict, tum_path, map_path) -> ReplayResult:
    """Report pipeline errors, write the TUM trajectory and the map when asked, sum up."""
    if status.get("errors"):
        log.warning("session %s: the pipeline reported %s errors, last: %s",
                    session_id, status["errors"], status.get("last_error"))
    wall_s = time.monotonic() - t0
    if tum_path is not None:
        tum_path = Path(tum_path)
        tum_path.write_text(client.trajectory(session_id, format="tum"))
    if map_path is not None:
        map_path = Path(map_path)
        map_path.write_bytes(client.map_png(session_id))
    return ReplayResult(session_id=session_id, session_name=session_name, scans_sent=scans_sent,
                        batches=batches, duplicates=duplicates, post_s=post_s,
                        flush_s=wall_s - post_s, wall_s=wall_s, tum_path=tum_path, map_path=map_path,
                        status=status)


class ProcessingWatch:
    """What the progress bar shows during a replay: the service's processing, read from the session's status.

    Off a terminal (the bar disabled) it reads nothing and :meth:`wait` is a plain flush.
    """

    def __init__(self, client: CairnClient, session_id: str, bar: ProgressBar, poll_s: float = PROGRESS_POLL_S):
        self.client, self.session_id, self.bar, self.poll_s = client, session_id, bar, poll_s
        self._posted = 0
        self._polled_at = -float("inf")

    def posted(self, scans: int) -> None:
        """``scans`` of the replay are posted: redraw, with the status if one is due."""
        self._posted = scans
        if self.bar.enabled and time.monotonic() - self._polled_at >= self.poll_s:
            self._draw(self._status())

    def wait(self, timeout_s: float) -> dict:
        """Until everything accepted is processed (drawing the status meanwhile); the flush's status."""
        if self.bar.enabled:
            deadline = time.monotonic() + timeout_s
            while True:
                status = self._status()
                self._draw(status)
                if status.get("batches_processed", 0) >= status.get("batches_accepted", 0) \
                        or time.monotonic() >= deadline:
                    break
                time.sleep(self.poll_s)
            timeout_s = max(deadline - time.monotonic(), 1.0)
        status = wait_for_processing(self.client, self.session_id, timeout_s).get("status") or {}
        if self.bar.enabled:
            self._draw(status)
            self.bar.close(f"processed {status.get('scans_processed', 0)} scans in {self.bar.elapsed_s:.1f} s: "
                           f"{processing_detail(status)}")
            self.bar.enabled = False
        return status

    def _status(self) -> dict:
        self._polled_at = time.monotonic()
        return self.client.get_session(self.session_id).get("status") or {}

    def _draw(self, status: dict) -> None:
        self.bar.update(int(status.get("scans_processed", 0)), processing_detail(status, posted=self._posted))


SYNTHETIC_YAW_RATE_SIGMA = 0.05   # rad/s/sqrt(Hz): odometry-grade heading, as the log's poses are


def with_wheel_geometry(config: Mapping[str, Any] | None) -> dict[str, Any]:
    """The config with its ``wheels`` section complete (defaults filled in), so the session states it.

    The synthesised streams carry the log's odometry error, not an encoder's or a gyro's, so
    unless the caller says otherwise they are declared as that error is:

    * each wheel's distance with the session's ``odometry_noise`` translation sigma per metre
      (``alpha1``, along x and y alike) as the two wheels' mean: sqrt(2) times it per wheel;
    * the yaw rate odometry-grade (``SYNTHETIC_YAW_RATE_SIGMA``).

    (Heading from the ticks instead, ``use_imu_yaw`` false, would declare it far vaguer than
    it is: with these wheels' noise and track width, 0.4 rad per metre driven straight. Every
    scan match would then start with a correlative search over up to ±1 rad, four times the
    time for about the same map.)
    """
    from cairn.graph.config import OdometryNoise, WheelConfig  # pydantic only; kept off the poses replay's imports

    config = dict(config or {})
    alpha1 = OdometryNoise.model_validate(config.get("odometry_noise") or {}).alpha1
    wheels = {"sigma_wheel_frac": math.sqrt(2.0) * alpha1, "sigma_yaw_rate_rad_s": SYNTHETIC_YAW_RATE_SIGMA,
              **(config.get("wheels") or {})}
    config["wheels"] = WheelConfig.model_validate(wheels).model_dump(mode="json")
    return config


def wheel_streams(carmen: CarmenLog, wheels: Mapping[str, Any]) -> WheelStreams:
    """Encoder ticks and yaw rates along the log's odometry, for the given wheel geometry."""
    return synthesize_wheel_streams(carmen.stamps, carmen.odometry, wheels["wheel_diameter_m"],
                                    wheels["ticks_per_revolution"], wheels["track_width_m"],
                                    wheel_rate_hz=WHEEL_RATE_HZ, imu_rate_hz=IMU_RATE_HZ)


def wait_for_processing(client: CairnClient, session_id: str,
                        timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S) -> dict:
    """Flush repeatedly until the service has processed everything accepted; the flush reply."""
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        try:
            return client.flush(session_id, timeout_s=max(min(_FLUSH_POLL_S, remaining), 0.1))
        except FlushTimedOut as e:
            if time.monotonic() >= deadline:
                raise ReplayError(f"session {session_id} not processed after {timeout_s:.0f} s: {e}") from e
            log.info("session %s still processing; flushing again", session_id)
