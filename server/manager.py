"""SessionManager: the store plus one worker per live session.

At start-up every non-deleted session is recreated and its worker replays the
session's whole log, so a restart (even after SIGKILL) gives back every
acknowledged measurement and, the pipeline being deterministic, the same estimate.
"""
from __future__ import annotations

import logging
import threading
import uuid
from typing import Any

from graph.config import SessionConfig
from server.errors import UnknownSession
from server.schemas import BatchIn
from server.store import AppendResult, SessionRecord, Store
from server.worker import PipelineFactory, SessionWorker, default_pipeline

log = logging.getLogger(__name__)

SESSION_ID_HEX = 12  # short uuid4 hex: 48 random bits


def new_session_id() -> str:
    return uuid.uuid4().hex[:SESSION_ID_HEX]


class SessionManager:
    """Creates, finds and deletes sessions; routes accepted batches to their worker."""

    def __init__(self, store: Store, pipeline_factory: PipelineFactory = default_pipeline):
        self.store = store
        self._factory = pipeline_factory
        self._lock = threading.Lock()
        self._workers: dict[str, SessionWorker] = {}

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
    def create(self, name: str | None, config: SessionConfig | None) -> SessionRecord:
        session_id = new_session_id()
        config = config or SessionConfig()
        record = self.store.create_session(session_id, name or session_id, config.model_dump(mode="json"))
        self._spawn(record)
        return record

    def get(self, session_id: str) -> SessionRecord:
        return self.store.get_session(session_id)

    def list(self) -> list[SessionRecord]:
        return self.store.list_sessions()

    def delete(self, session_id: str) -> None:
        with self._lock:
            worker = self._workers.pop(session_id, None)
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
        """Durably append, then wake the worker. Returns only after the commit."""
        worker = self.worker(session_id)
        result = self.store.append_batch(session_id, batch.batch_id, batch.payload())
        if not result.duplicate:
            worker.notify_accepted(result.seq)
        return result

    def _spawn(self, record: SessionRecord) -> None:
        worker = SessionWorker(record.id, record.config, self.store, record.batches, self._factory)
        with self._lock:
            self._workers[record.id] = worker
        worker.start()
