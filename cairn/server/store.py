"""The durable measurement log: sessions and their accepted batches, in arrival order.

The log is the truth (DESIGN principle 1): a batch is acknowledged only after
``append_batch`` returns, and by then it is committed to disk (SQLite in WAL mode
with ``synchronous=FULL``). Workers rebuild a session's graph by replaying its
batches in ``seq`` order. :class:`Store` is the interface, so a networked
database can replace :class:`SqliteStore` later.

A write the disk cannot take is refused whole (:class:`StorageFull`, 507, when the
disk or ``max_bytes`` is full; :class:`StorageUnavailable`, 503, on an I/O error), so
nothing is acknowledged that is not stored. A file that is damaged (not SQLite,
truncated, failing SQLite's ``quick_check``) is refused at open (:class:`StoreCorrupt`)
and left as it is: the service must not start afresh over sessions it cannot read.
"""
from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import time
from abc import ABC, abstractmethod
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cairn.frontends.errors import CairnError
from cairn.server.errors import (
    BatchConflict,
    FieldError,
    IdempotencyKeyInUse,
    OdometrySourceConflict,
    StaleStamp,
    StorageFull,
    StorageUnavailable,
    UnknownMap,
    UnknownSession,
)

SCHEMA_VERSION = 5          # 2: wheel and IMU streams; 3: session owner (hashed API key); 4: stored maps;
#                             5: sessions' idempotency keys
# SQLite's primary result codes (the low byte of an extended code) that mean the write did not happen
_SQLITE_IOERR, _SQLITE_FULL = 10, 13


class StoreError(CairnError):
    """The store cannot be opened or used."""


class StoreCorrupt(StoreError):
    """The store's file is not a readable SQLite database of the service (damaged, truncated, foreign)."""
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
    idempotency_key: str | None = None   # the client's Idempotency-Key of the request that created it
    request_digest: str | None = None    # sha256 of that request's body, to tell a retry from a reuse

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
                       owner: str | None = None, idempotency_key: str | None = None,
                       request_digest: str | None = None) -> SessionRecord:
        """A new session; ``owner`` is the hashed API key it belongs to (None in open mode).

        ``idempotency_key`` (with the ``request_digest`` of the request) names the request that
        created it: one live session per owner and key (see :meth:`session_by_idempotency_key`)."""

    @abstractmethod
    def session_by_idempotency_key(self, owner: str | None, idempotency_key: str) -> SessionRecord | None:
        """The live session ``owner`` created with ``idempotency_key``, or None."""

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
    def stored_batch(self, session_id: str, batch_id: str, payload: dict[str, Any]) -> AppendResult | None:
        """What ``append_batch`` would answer for a batch already stored (duplicate=True), without writing;
        None if ``batch_id`` is not stored; BatchConflict if it is, with other content."""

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
    owner               TEXT,
    idempotency_key     TEXT,
    request_digest      TEXT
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

_SESSION_COLUMNS = ("id, name, config, created, batches, odometry, scans, last_odometry_stamp, last_scan_stamp, "
                    "wheels, imu, last_wheels_stamp, last_imu_stamp, owner, idempotency_key, request_digest")
# Columns schema 2 added; a version-1 file gets them on open
_V2_COLUMNS = (("wheels", "INTEGER NOT NULL DEFAULT 0"), ("imu", "INTEGER NOT NULL DEFAULT 0"),
               ("last_wheels_stamp", "REAL"), ("last_imu_stamp", "REAL"))
# Column schema 3 added: sessions of older files have no owner (open mode's sessions)
_V3_COLUMNS = (("owner", "TEXT"),)
# Columns schema 5 added, and the index that makes a key name one live session per owner
_V5_COLUMNS = (("idempotency_key", "TEXT"), ("request_digest", "TEXT"))
_V5_INDEX = ("CREATE UNIQUE INDEX IF NOT EXISTS sessions_by_idempotency_key ON sessions "
             "(COALESCE(owner, ''), idempotency_key) WHERE idempotency_key IS NOT NULL AND deleted = 0")


class SqliteStore(Store):
    """The embedded default: one SQLite file, WAL journal, fsync on every commit.

    One connection guarded by a lock; writes are short transactions
    (``BEGIN IMMEDIATE``), so concurrent sessions serialise only on the commit.
    ``max_bytes`` caps the file (SQLite's ``max_page_count``): beyond it writes are
    refused as on a full disk. A new file is made complete beside its final name and
    renamed into place, so a file at ``path`` is always one the store wrote in full.
    """

    def __init__(self, path: str | Path, max_bytes: int | None = None):
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        if not self.path.exists():
            _create_file(self.path)
        self._db = _open_checked(self.path)
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        if max_bytes is not None:
            page_bytes = self._db.execute("PRAGMA page_size").fetchone()[0]
            self._db.execute(f"PRAGMA max_page_count={max(int(max_bytes) // page_bytes, 1)}")
        with self._lock, self._writing("the store's schema"):
            _migrate(self._db)

    def durability(self) -> dict[str, str]:
        """The journal mode and sync level SQLite reports for this store's connection (wal, full)."""
        with self._lock:
            journal = self._db.execute("PRAGMA journal_mode").fetchone()[0]
            sync = self._db.execute("PRAGMA synchronous").fetchone()[0]
        return {"journal_mode": str(journal).lower(),
                "synchronous": {0: "off", 1: "normal", 2: "full", 3: "extra"}.get(sync, str(sync))}

    # -- sessions -------------------------------------------------------------
    def create_session(self, session_id: str, name: str, config: dict[str, Any],
                       owner: str | None = None, idempotency_key: str | None = None,
                       request_digest: str | None = None) -> SessionRecord:
        created = time.time()
        with self._lock, self._writing("the session"):
            try:
                self._db.execute(
                    "INSERT INTO sessions (id, name, config, created, owner, idempotency_key, request_digest)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (session_id, name, _canonical_json(config), created, owner, idempotency_key, request_digest),
                )
            except sqlite3.IntegrityError:
                if idempotency_key is None:
                    raise
                raise IdempotencyKeyInUse(
                    f"the session Idempotency-Key {idempotency_key!r} created is being deleted; retry",
                    [FieldError("Idempotency-Key", "its session is being deleted")], headers={"Retry-After": "1"},
                ) from None
        return SessionRecord(id=session_id, name=name, config=config, created=created, owner=owner,
                             idempotency_key=idempotency_key, request_digest=request_digest)

    def session_by_idempotency_key(self, owner: str | None, idempotency_key: str) -> SessionRecord | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {_SESSION_COLUMNS} FROM sessions WHERE COALESCE(owner, '') = ? AND idempotency_key = ?"
                " AND deleted = 0", (owner or "", idempotency_key)).fetchone()
        return None if row is None else _session_from_row(row)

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
        with self._lock, self._writing("the deletion"), self._transaction():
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
        with self._lock, self._writing("the batch"), self._transaction():
            session = self._db.execute(
                "SELECT last_odometry_stamp, last_scan_stamp, last_wheels_stamp, last_imu_stamp,"
                " odometry, wheels + imu FROM sessions WHERE id = ? AND deleted = 0",
                (session_id,),
            ).fetchone()
            if session is None:
                raise UnknownSession(session_id)
            # Idempotence first: a retry is acknowledged even though its stamps are now old.
            prior = self._prior(session_id, batch_id, digest, payload)
            if prior is not None:
                return prior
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

    def stored_batch(self, session_id: str, batch_id: str, payload: dict[str, Any]) -> AppendResult | None:
        with self._lock:
            return self._prior(session_id, batch_id, batch_digest(payload), payload)

    def _prior(self, session_id: str, batch_id: str, digest: str, payload: dict[str, Any]) -> AppendResult | None:
        """The stored batch ``batch_id`` as a duplicate's AppendResult; BatchConflict if its digest differs."""
        prior = self._db.execute(
            "SELECT seq, digest, n_odometry, n_scans FROM batches WHERE session_id = ? AND batch_id = ?",
            (session_id, batch_id),
        ).fetchone()
        if prior is None:
            return None
        if prior[1] != digest:
            raise BatchConflict(
                f"batch_id {batch_id!r} was accepted as seq {prior[0]} with different content",
                [FieldError("batch_id", "already used for a batch with different content")],
            )
        return AppendResult(seq=prior[0], duplicate=True, odometry=prior[2], scans=prior[3],
                            wheels=len(payload.get("wheels", [])), imu=len(payload.get("imu", [])))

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
        with self._lock, self._writing("the map"):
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

    @contextmanager
    def _writing(self, what: str):
        """Turn SQLite's "disk full" and I/O errors of a write into the service's 507 / 503 problems."""
        try:
            yield
        except sqlite3.OperationalError as exc:
            code = (getattr(exc, "sqlite_errorcode", 0) or 0) & 0xFF
            if code == _SQLITE_FULL:
                cap = (f"the store is at its cap of {self.max_bytes} bytes (CAIRN_MAX_STORE_BYTES)"
                       if self.max_bytes is not None else "the disk is full")
                raise StorageFull(f"{what} was not stored: {cap}; nothing was written. Retry once space is "
                                  "freed (deleting sessions frees it)", [FieldError("body", "not stored")]) from exc
            if code == _SQLITE_IOERR:
                raise StorageUnavailable(f"{what} was not stored: the store's disk failed ({exc}); nothing was "
                                         "written, retry later", [FieldError("body", "not stored")],
                                         headers={"Retry-After": "1"}) from exc
            raise


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT, rolled back if the block raises (unless SQLite already rolled it back,
    as it does on a full disk)."""

    def __init__(self, db: sqlite3.Connection):
        self._db = db

    def __enter__(self):
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self._db.execute("COMMIT")
        elif self._db.in_transaction:
            self._db.execute("ROLLBACK")
        return False


def _create_file(path: Path) -> None:
    """A new, empty store at ``path``: written beside it, fsynced, renamed into place (so never half made)."""
    part = path.with_name(path.name + ".new")
    for leftover in (part, part.with_name(part.name + "-wal"), part.with_name(part.name + "-shm")):
        leftover.unlink(missing_ok=True)
    db = sqlite3.connect(part, isolation_level=None)
    try:
        db.execute("PRAGMA journal_mode=WAL")
        _migrate(db)
    finally:
        db.close()   # the last connection: its write-ahead log is checkpointed into the file and removed
    _fsync(part)
    os.replace(part, path)
    _fsync(path.parent)   # the rename itself


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _open_checked(path: Path) -> sqlite3.Connection:
    """A connection in WAL mode to the store at ``path``, after SQLite's quick_check; StoreCorrupt if damaged."""
    def damaged(detail: str) -> StoreCorrupt:
        return StoreCorrupt(
            f"the store {path} is damaged ({detail}); it was left as it is. Restore it from a backup "
            "(docs/operations.md, Durability), or move it away to start with an empty store")

    if path.stat().st_size == 0:
        raise damaged("the file is empty")
    # mode=rw: never create a file SQLite cannot find (the store makes new files itself, see _create_file)
    db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=rw", uri=True, isolation_level=None,
                         check_same_thread=False, timeout=30.0)
    try:
        problems = [row[0] for row in db.execute("PRAGMA quick_check").fetchall()]
        if problems != ["ok"]:
            raise damaged("; ".join(map(str, problems[:3])))
        db.execute("PRAGMA journal_mode=WAL")
    except sqlite3.DatabaseError as exc:
        db.close()
        if isinstance(exc, sqlite3.OperationalError) and "locked" in str(exc):
            raise StoreError(f"the store {path} is in use by another process ({exc})") from exc
        raise damaged(str(exc)) from exc
    except StoreCorrupt:
        db.close()
        raise
    return db


def _migrate(db: sqlite3.Connection) -> None:
    """Create what is missing: the tables of a new file, the columns and index later schemas added."""
    db.executescript(_DDL)
    present = {row[1] for row in db.execute("PRAGMA table_info(sessions)")}
    for name, decl in _V2_COLUMNS + _V3_COLUMNS + _V5_COLUMNS:
        if name not in present:
            db.execute(f"ALTER TABLE sessions ADD COLUMN {name} {decl}")
    db.execute(_V5_INDEX)
    db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")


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
        idempotency_key=row[14], request_digest=row[15],
    )
