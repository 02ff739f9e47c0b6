"""SessionManager: the store plus one worker per live session.

At start-up every non-deleted session is recreated and its worker replays the
session's whole log, so a restart (even after SIGKILL) gives back every
acknowledged measurement and, the pipeline being deterministic, the same estimate.
That replay is not a backlog: the pending-batches limit counts only batches accepted
since the start, and a batch the store already holds is acknowledged again (as a
duplicate) before any limit is checked.
"""
from __future__ import annotations

import hmac
import logging
import threading
import uuid
from typing import Any

from cairn.graph.config import SessionConfig
from cairn.server.errors import (
    FieldError,
    IdempotencyKeyReused,
    ServiceFull,
    SessionBacklogged,
    SessionFailed,
    SessionLimit,
    UnknownSession,
)
from cairn.server.map_store import LocalisationMaps, localisation_factory
from cairn.server.metrics import Metrics
from cairn.server.schemas import BatchIn
from cairn.server.store import AppendResult, SessionRecord, Store
from cairn.server.worker import ComputeSlots, PipelineFactory, SessionWorker, default_pipeline

log = logging.getLogger(__name__)

SESSION_ID_HEX = 12  # short uuid4 hex: 48 random bits


def new_session_id() -> str:
    return uuid.uuid4().hex[:SESSION_ID_HEX]


class SessionManager:
    """Creates, finds and deletes sessions; routes accepted batches to their worker.

    max_sessions_per_key : live sessions one owner may hold (None: no limit)
    max_sessions         : live sessions in all, every owner together (None: no limit)
    max_pending_batches  : batches one session accepted since start-up and has not processed (None: no limit)
    compute_slots        : workers applying batches at once (None: no limit)
    """

    def __init__(self, store: Store, pipeline_factory: PipelineFactory = default_pipeline,
                 max_sessions_per_key: int | None = None, max_pending_batches: int | None = None,
                 metrics: Metrics | None = None, compute_slots: int | None = None,
                 max_sessions: int | None = None):
        self.store = store
        self._factory = pipeline_factory
        self._max_sessions_per_key = max_sessions_per_key
        self._max_sessions = max_sessions
        self._max_pending = max_pending_batches
        self.metrics = metrics or Metrics()
        # Workers computing at once (None: no limit); see server.worker
        self._compute_slots = ComputeSlots(compute_slots) if compute_slots else None
        self._lock = threading.Lock()
        self._create_lock = threading.Lock()    # count-then-insert of a session is one step
        self._workers: dict[str, SessionWorker] = {}
        self._owners: dict[str, str | None] = {}
        self.localisation_maps = LocalisationMaps(store)   # stored maps ready to localise in (server.map_store)

    # -- lifecycle -------------------------------------------------------------
    def start(self) -> None:
        """Recreate every stored session; each worker replays its log in the background."""
        for record in self.store.list_sessions():
            self._spawn(record)
        log.info("restored %d session(s) from %s", len(self._workers), getattr(self.store, "path", "store"))

    def stop(self) -> None:
        with self._lock:
            workers, self._workers = list(self._workers.values()), {}
        for worker in workers:
            worker.stop()
        self.store.close()

    # -- sessions --------------------------------------------------------------
    def create(self, name: str | None, config: SessionConfig | None, owner: str | None = None,
               idempotency_key: str | None = None, request_digest: str | None = None) -> SessionRecord:
        """A new session belonging to ``owner`` (a hashed API key; None in open mode).

        With ``idempotency_key``: the session this owner already created with that key and the same
        ``request_digest``, if it is live, else a new one remembering both (see :meth:`created_with`)."""
        session_id = new_session_id()
        config = config or SessionConfig()
        with self._create_lock:
            if idempotency_key is not None:
                existing = self.created_with(owner, idempotency_key, request_digest)
                if existing is not None:
                    return existing
            with self._lock:
                held = sum(1 for o in self._owners.values() if o == owner)
                total = len(self._owners)
            if self._max_sessions_per_key is not None and held >= self._max_sessions_per_key:
                raise SessionLimit(
                    f"this key holds {held} live sessions, the most allowed (CAIRN_MAX_SESSIONS_PER_KEY); "
                    "delete one to create another", [])
            if self._max_sessions is not None and total >= self._max_sessions:
                raise ServiceFull(
                    f"the service holds {total} live sessions, the most it takes (CAIRN_MAX_SESSIONS); "
                    "a place frees when a session is deleted", [])
            record = self.store.create_session(session_id, name or session_id, config.model_dump(mode="json"),
                                               owner=owner, idempotency_key=idempotency_key,
                                               request_digest=request_digest)
            self._spawn(record)
        return record

    def created_with(self, owner: str | None, idempotency_key: str, request_digest: str | None) -> SessionRecord | None:
        """The live session ``owner`` created with ``idempotency_key``; IdempotencyKeyReused if that request
        had another body (``request_digest``)."""
        record = self.store.session_by_idempotency_key(owner, idempotency_key)
        if record is None or not self._has_worker(record.id):
            return None
        if record.request_digest != request_digest:
            raise IdempotencyKeyReused(
                f"Idempotency-Key {idempotency_key!r} already created session {record.id!r} with another request "
                "body; use a new key for a new request",
                [FieldError("Idempotency-Key", "already used for a request with another body")])
        return record

    def get(self, session_id: str) -> SessionRecord:
        return self.store.get_session(session_id)

    def list(self, owner: str | None = None, all_owners: bool = True) -> list[SessionRecord]:
        """Every live session, or with ``all_owners=False`` only those of ``owner`` (a session being deleted is
        not listed: its worker is gone, its rows go next)."""
        records = [r for r in self.store.list_sessions() if self._has_worker(r.id)]
        return records if all_owners else [r for r in records if r.owner == owner]

    def statuses(self, records: list[SessionRecord]) -> list[tuple[SessionRecord, dict[str, Any]]]:
        """Each record with its status, leaving out those deleted meanwhile."""
        out = []
        for record in records:
            try:
                out.append((record, self.status(record)))
            except UnknownSession:
                continue
        return out

    def owned_by(self, session_id: str, owner: str) -> bool:
        """True if the live session ``session_id`` belongs to ``owner`` (compared in constant time)."""
        with self._lock:
            stored = self._owners.get(session_id)
        return stored is not None and hmac.compare_digest(stored, owner)

    def delete(self, session_id: str) -> None:
        with self._lock:
            worker = self._workers.pop(session_id, None)
            self._owners.pop(session_id, None)
        if worker is None:
            raise UnknownSession(session_id)
        worker.stop()
        self.store.delete_session(session_id)

    def worker(self, session_id: str) -> SessionWorker:
        with self._lock:
            worker = self._workers.get(session_id)
        if worker is None:
            raise UnknownSession(session_id)
        return worker

    def status(self, record: SessionRecord) -> dict[str, Any]:
        """Accepted counters from the store merged with the worker's processed counters."""
        return {
            "batches_accepted": record.batches,
            "odometry_accepted": record.odometry,
            "scans_accepted": record.scans,
            "last_odometry_stamp": record.last_odometry_stamp,
            "last_scan_stamp": record.last_scan_stamp,
            "wheels_accepted": record.wheels,
            "imu_accepted": record.imu,
            "last_wheels_stamp": record.last_wheels_stamp,
            "last_imu_stamp": record.last_imu_stamp,
            "odometry_source": record.odometry_source,
            **self.worker(record.id).status(),
        }

    # -- measurements ----------------------------------------------------------
    def append(self, session_id: str, batch: BatchIn) -> AppendResult:
        """Durably append, then wake the worker. Returns only after the commit.

        A batch already stored is acknowledged again (duplicate) whatever the backlog; the backlog
        limit counts batches accepted since start-up only (replaying the stored log is not a backlog)."""
        worker = self.worker(session_id)
        if worker.failure is not None:
            raise SessionFailed(f"the session's pipeline stopped on an error and takes no more batches "
                                f"({worker.failure}); its log is kept: delete the session to start afresh", [])
        payload = batch.payload()
        backlog = worker.backlog_batches
        if self._max_pending is not None and backlog >= self._max_pending:
            stored = self.store.stored_batch(session_id, batch.batch_id, payload)
            if stored is not None:
                self.metrics.inc("batches_duplicate")
                return stored
            self.metrics.inc("batches_backlogged")
            raise SessionBacklogged(
                f"the session has {backlog} batches accepted since start-up waiting to be processed, the most "
                "allowed (CAIRN_MAX_PENDING_BATCHES); retry after Retry-After seconds", [],
                headers={"Retry-After": "1"})
        result = self.store.append_batch(session_id, batch.batch_id, payload)
        if result.duplicate:
            self.metrics.inc("batches_duplicate")
        else:
            self.metrics.inc("batches_accepted")
            self.metrics.inc("scans_accepted", result.scans)
            worker.notify_accepted(result.seq)
        return result

    def pending_batches(self) -> list[int]:
        """Accepted but unprocessed batches of each live session (the work queues' depths)."""
        with self._lock:
            workers = list(self._workers.values())
        return [w.pending_batches for w in workers]

    def _has_worker(self, session_id: str) -> bool:
        with self._lock:
            return session_id in self._workers

    def _spawn(self, record: SessionRecord) -> None:
        factory = localisation_factory(self.localisation_maps, self._factory)
        worker = SessionWorker(record.id, record.config, self.store, record.batches, factory,
                               metrics=self.metrics, compute_slots=self._compute_slots)
        with self._lock:
            self._workers[record.id] = worker
            self._owners[record.id] = record.owner
        worker.start()
