"""The durable measurement log: sessions and their accepted batches, in arrival order.

The log is the truth (DESIGN principle 1): a batch is acknowledged only after
``append_batch`` returns, and by then it is committed to disk (SQLite in WAL mode
with ``synchronous=FULL``). Workers rebuild a session's graph by replaying its
batches in ``seq`` order. :class:`Store` is the interface, so a networked
database can replace :class:`SqliteStore` later.
"""
from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.errors import BatchConflict, FieldError, OdometrySourceConflict, StaleStamp, UnknownMap, UnknownSession

SCHEMA_VERSION = 4          # 2: wheel and IMU streams; 3: session owner (hashed API key); 4: stored maps
# Payload streams, each with its own "newer than the last accepted stamp" rule
STREAMS = ("odometry", "scans", "wheels", "imu")


@dataclass(frozen=True)
class SessionRecord:
    """A session as stored, with its running totals of accepted measurements."""

    id: str
    name: str
    config: dict[str, Any]
    created: float              # unix time, s
    batches: int = 0
    odometry: int = 0
    scans: int = 0
    last_odometry_stamp: float | None = None
    last_scan_stamp: float | None = None
    wheels: int = 0
    imu: int = 0
    last_wheels_stamp: float | None = None
    last_imu_stamp: float | None = None
    owner: str | None = None    # SHA-256 (hex) of the API key that created it; None in open mode

    @property
    def odometry_source(self) -> str | None:
        """"odometry" (poses) or "wheels" (ticks and IMU) once a batch decided it; else None."""
        if self.odometry:
            return "odometry"
        if self.wheels or self.imu:
            return "wheels"
        return None


@dataclass(frozen=True)
class MapRecord:
    """A stored map: the ROS map_server pair (PGM bytes, YAML text) and optional wall segments (s, 4), m."""

    id: str
    name: str
    created: float              # unix time, s
    pgm: bytes
    yaml: str
    segments: list | None = None
    source: str = "upload"      # "upload" or "session:<id>"
    owner: str | None = None


@dataclass(frozen=True)
class BatchRecord:
    """One accepted batch. ``payload`` holds ``{"odometry": [...], "scans": [...], "wheels": [...], "imu": [...]}``
    (older batches may lack ``wheels`` and ``imu``)."""

    session_id: str
    seq: int                    # 1, 2, ... per session, in acceptance order
    batch_id: str
    payload: dict[str, Any]
    digest: str
    received: float


@dataclass(frozen=True)
class AppendResult:
    seq: int
    duplicate: bool             # True: this batch_id was already accepted with this content
    odometry: int
    scans: int
    wheels: int = 0
    imu: int = 0


def batch_digest(payload: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a payload; equal content gives an equal digest."""
    return hashlib.sha256(_canonical_json(payload).encode()).hexdigest()


def _canonical_json(payload: dict[str, Any]) -> str:
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)


class Store(ABC):
    """What the service needs from a durable measurement log. Implementations are thread-safe."""

    @abstractmethod
    def create_session(self, session_id: str, name: str, config: dict[str, Any],
                       owner: str | None = None) -> SessionRecord:
        """A new session; ``owner`` is the hashed API key it belongs to (None in open mode)."""

    @abstractmethod
    def get_session(self, session_id: str) -> SessionRecord:
        """The live session; raises UnknownSession if absent or deleted."""

    @abstractmethod
    def list_sessions(self) -> list[SessionRecord]:
        """Every live session, oldest first."""

    @abstractmethod
    def delete_session(self, session_id: str) -> None:
        """Forget a session and its batches; raises UnknownSession."""

    @abstractmethod
    def append_batch(self, session_id: str, batch_id: str, payload: dict[str, Any]) -> AppendResult:
        """Durably append a batch, atomically and idempotently.

        Same batch_id and content as an accepted batch -> its AppendResult with
        duplicate=True and nothing written; same batch_id, other content ->
        BatchConflict; a first stamp not newer than the session's last accepted
        stamp of that stream -> StaleStamp; ``odometry`` in a session that has
        accepted ``wheels`` or ``imu``, or the other way round ->
        OdometrySourceConflict (one odometry source per session). Stamps inside
        a payload must already be strictly increasing per stream (the schema
        checks that).
        """

    @abstractmethod
    def batches_after(self, session_id: str, after_seq: int, limit: int = 64) -> list[BatchRecord]:
        """Accepted batches with seq > after_seq, in seq order, at most ``limit``."""

    def create_map(self, record: MapRecord) -> MapRecord:
        """Durably store a map (schema 4)."""
        raise NotImplementedError(f"{type(self).__name__} stores no maps")

    def get_map(self, map_id: str) -> MapRecord:
        """The stored map; raises UnknownMap."""
        raise UnknownMap(map_id)

    @abstractmethod
    def close(self) -> None: ...


_DDL = """
CREATE TABLE IF NOT EXISTS sessions (
    id                  TEXT PRIMARY KEY,
    name                TEXT NOT NULL,
    config              TEXT NOT NULL,
    created             REAL NOT NULL,
    deleted             INTEGER NOT NULL DEFAULT 0,
    batches             INTEGER NOT NULL DEFAULT 0,
    odometry            INTEGER NOT NULL DEFAULT 0,
    scans               INTEGER NOT NULL DEFAULT 0,
    last_odometry_stamp REAL,
    last_scan_stamp     REAL,
    wheels              INTEGER NOT NULL DEFAULT 0,
    imu                 INTEGER NOT NULL DEFAULT 0,
    last_wheels_stamp   REAL,
    last_imu_stamp      REAL,
    owner               TEXT
);
CREATE TABLE IF NOT EXISTS batches (
    session_id  TEXT NOT NULL REFERENCES sessions(id),
    seq         INTEGER NOT NULL,
    batch_id    TEXT NOT NULL,
    payload     TEXT NOT NULL,
    digest      TEXT NOT NULL,
    received    REAL NOT NULL,
    n_odometry  INTEGER NOT NULL,
    n_scans     INTEGER NOT NULL,
    PRIMARY KEY (session_id, seq),
    UNIQUE (session_id, batch_id)
);
CREATE TABLE IF NOT EXISTS maps (
    id       TEXT PRIMARY KEY,
    name     TEXT NOT NULL,
    created  REAL NOT NULL,
    pgm      BLOB NOT NULL,
    yaml     TEXT NOT NULL,
    segments TEXT,
    source   TEXT NOT NULL,
    owner    TEXT
);
"""

_SESSION_COLUMNS = ("id, name, config, created, batches, odometry, scans, "
                    "last_odometry_stamp, last_scan_stamp, wheels, imu, last_wheels_stamp, last_imu_stamp, owner")
# Columns schema 2 added; a version-1 file gets them on open
_V2_COLUMNS = (("wheels", "INTEGER NOT NULL DEFAULT 0"), ("imu", "INTEGER NOT NULL DEFAULT 0"),
               ("last_wheels_stamp", "REAL"), ("last_imu_stamp", "REAL"))
# Column schema 3 added: sessions of older files have no owner (open mode's sessions)
_V3_COLUMNS = (("owner", "TEXT"),)


class SqliteStore(Store):
    """The embedded default: one SQLite file, WAL journal, fsync on every commit.

    One connection guarded by a lock; writes are short transactions
    (``BEGIN IMMEDIATE``), so concurrent sessions serialise only on the commit.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=30.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        with self._lock:
            self._db.executescript(_DDL)
            present = {row[1] for row in self._db.execute("PRAGMA table_info(sessions)")}
            for name, decl in _V2_COLUMNS + _V3_COLUMNS:
                if name not in present:
                    self._db.execute(f"ALTER TABLE sessions ADD COLUMN {name} {decl}")
            self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    # -- sessions -------------------------------------------------------------
    def create_session(self, session_id: str, name: str, config: dict[str, Any],
                       owner: str | None = None) -> SessionRecord:
        created = time.time()
        with self._lock:
            self._db.execute(
                "INSERT INTO sessions (id, name, config, created, owner) VALUES (?, ?, ?, ?, ?)",
                (session_id, name, _canonical_json(config), created, owner),
            )
        return SessionRecord(id=session_id, name=name, config=config, created=created, owner=owner)

    def get_session(self, session_id: str) -> SessionRecord:
        with self._lock:
            row = self._db.execute(
                f"SELECT {_SESSION_COLUMNS} FROM sessions WHERE id = ? AND deleted = 0", (session_id,)
            ).fetchone()
        if row is None:
            raise UnknownSession(session_id)
        return _session_from_row(row)

    def list_sessions(self) -> list[SessionRecord]:
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_SESSION_COLUMNS} FROM sessions WHERE deleted = 0 ORDER BY created, id"
            ).fetchall()
        return [_session_from_row(r) for r in rows]

    def delete_session(self, session_id: str) -> None:
        with self._lock, self._transaction():
            cur = self._db.execute("UPDATE sessions SET deleted = 1 WHERE id = ? AND deleted = 0", (session_id,))
            if cur.rowcount == 0:
                raise UnknownSession(session_id)
            self._db.execute("DELETE FROM batches WHERE session_id = ?", (session_id,))

    # -- batches --------------------------------------------------------------
    def append_batch(self, session_id: str, batch_id: str, payload: dict[str, Any]) -> AppendResult:
        text = _canonical_json(payload)
        digest = hashlib.sha256(text.encode()).hexdigest()
        odometry, scans = payload.get("odometry", []), payload.get("scans", [])
        wheels, imu = payload.get("wheels", []), payload.get("imu", [])
        with self._lock, self._transaction():
            session = self._db.execute(
                "SELECT last_odometry_stamp, last_scan_stamp, last_wheels_stamp, last_imu_stamp,"
                " odometry, wheels + imu FROM sessions WHERE id = ? AND deleted = 0",
                (session_id,),
            ).fetchone()
            if session is None:
                raise UnknownSession(session_id)
            # Idempotence first: a retry is acknowledged even though its stamps are now old.
            prior = self._db.execute(
                "SELECT seq, digest, n_odometry, n_scans FROM batches WHERE session_id = ? AND batch_id = ?",
                (session_id, batch_id),
            ).fetchone()
            if prior is not None:
                if prior[1] != digest:
                    raise BatchConflict(
                        f"batch_id {batch_id!r} was accepted as seq {prior[0]} with different content",
                        [FieldError("batch_id", "already used for a batch with different content")],
                    )
                return AppendResult(seq=prior[0], duplicate=True, odometry=prior[2], scans=prior[3],
                                    wheels=len(wheels), imu=len(imu))
            _check_one_odometry_source(payload, has_poses=session[4] > 0, has_wheels=session[5] > 0)
            for stream, last in zip(STREAMS, session[:4]):
                _check_newer(payload.get(stream, []), last, stream)
            seq = self._db.execute(
                "SELECT COALESCE(MAX(seq), 0) + 1 FROM batches WHERE session_id = ?", (session_id,)
            ).fetchone()[0]
            self._db.execute(
                "INSERT INTO batches (session_id, seq, batch_id, payload, digest, received, n_odometry, n_scans)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (session_id, seq, batch_id, text, digest, time.time(), len(odometry), len(scans)),
            )
            self._db.execute(
                "UPDATE sessions SET batches = batches + 1, odometry = odometry + ?, scans = scans + ?,"
                " wheels = wheels + ?, imu = imu + ?,"
                " last_odometry_stamp = COALESCE(?, last_odometry_stamp),"
                " last_scan_stamp = COALESCE(?, last_scan_stamp),"
                " last_wheels_stamp = COALESCE(?, last_wheels_stamp),"
                " last_imu_stamp = COALESCE(?, last_imu_stamp) WHERE id = ?",
                (len(odometry), len(scans), len(wheels), len(imu),
                 *(items[-1]["stamp"] if items else None for items in (odometry, scans, wheels, imu)),
                 session_id),
            )
        return AppendResult(seq=seq, duplicate=False, odometry=len(odometry), scans=len(scans),
                            wheels=len(wheels), imu=len(imu))

    def batches_after(self, session_id: str, after_seq: int, limit: int = 64) -> list[BatchRecord]:
        with self._lock:
            rows = self._db.execute(
                "SELECT session_id, seq, batch_id, payload, digest, received FROM batches"
                " WHERE session_id = ? AND seq > ? ORDER BY seq LIMIT ?",
                (session_id, after_seq, limit),
            ).fetchall()
        return [BatchRecord(r[0], r[1], r[2], json.loads(r[3]), r[4], r[5]) for r in rows]

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- maps (schema 4; older files gain the table on open) ---------------------
    def create_map(self, record: MapRecord) -> MapRecord:
        with self._lock:
            self._db.execute(
                "INSERT INTO maps (id, name, created, pgm, yaml, segments, source, owner) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (record.id, record.name, record.created, record.pgm, record.yaml,
                 None if record.segments is None else json.dumps(record.segments), record.source, record.owner))
        return record

    def get_map(self, map_id: str) -> MapRecord:
        with self._lock:
            row = self._db.execute("SELECT id, name, created, pgm, yaml, segments, source, owner FROM maps"
                                   " WHERE id = ?", (map_id,)).fetchone()
        if row is None:
            raise UnknownMap(map_id)
        return MapRecord(row[0], row[1], row[2], bytes(row[3]), row[4],
                         None if row[5] is None else json.loads(row[5]), row[6], row[7])

    # -- helpers --------------------------------------------------------------
    def _transaction(self):
        return _Transaction(self._db)


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT, rolled back if the block raises."""

    def __init__(self, db: sqlite3.Connection):
        self._db = db

    def __enter__(self):
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb):
        self._db.execute("ROLLBACK" if exc_type else "COMMIT")
        return False


def _check_newer(items: list[dict], last_stamp: float | None, stream: str) -> None:
    if items and last_stamp is not None and items[0]["stamp"] <= last_stamp:
        raise StaleStamp(
            f"{stream} must be newer than the session's last accepted {stream} stamp {last_stamp!r}",
            [FieldError(f"{stream}[0].stamp",
                        f"{items[0]['stamp']!r} is not newer than the last accepted stamp {last_stamp!r}")],
        )


def _check_one_odometry_source(payload: dict[str, Any], has_poses: bool, has_wheels: bool) -> None:
    """Odometry poses and raw wheels/IMU are two sources of the same thing: a session takes one."""
    if payload.get("odometry") and has_wheels:
        raise OdometrySourceConflict(
            "this session's odometry source is raw wheels/IMU; it cannot also take odometry poses",
            [FieldError("odometry", "the session has accepted wheels or imu messages; send those, not poses")])
    for stream in ("wheels", "imu"):
        if payload.get(stream) and has_poses:
            raise OdometrySourceConflict(
                f"this session's odometry source is odometry poses; it cannot also take {stream}",
                [FieldError(stream, "the session has accepted odometry poses; one odometry source per session")])


def _session_from_row(row) -> SessionRecord:
    return SessionRecord(
        id=row[0], name=row[1], config=json.loads(row[2]), created=row[3], batches=row[4],
        odometry=row[5], scans=row[6], last_odometry_stamp=row[7], last_scan_stamp=row[8],
        wheels=row[9], imu=row[10], last_wheels_stamp=row[11], last_imu_stamp=row[12], owner=row[13],
    )
