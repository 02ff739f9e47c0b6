"""Per-session workers: each owns a SlamPipeline and feeds it the session's log in seq order.

A worker wakes when the store accepts a batch, replays new batches from the
store (its odometry first -- poses, or raw wheel ticks and IMU yaw rates merged
in stamp order -- then its scans, so a scan never waits for odometry that came in
its own batch), and publishes an immutable
:class:`Published` (snapshot + counters) by swapping one reference, so readers
never wait for the optimiser. It publishes after every batch, except while it
is catching up on a backlog, when it publishes at most every
``PUBLISH_INTERVAL_S`` (a snapshot costs O(scans)). Once it has been idle for
``SETTLE_AFTER_S`` it publishes once more with marginal covariances ("settled");
the delay keeps marginals off the path of a robot streaming small batches. Neither
publish changes the estimate: what the pipeline does with later scans does not
depend on when anyone looked. A flush, or an idle of ``RELEASE_AFTER_S``, also
*settles* the pipeline (``pipeline.settle``: loops left waiting land, the map is
refined) before that publish -- the one step that depends on when it happens.

A measurement the core refuses (a CairnError) is logged, counted and dropped, and the worker
goes on; any other exception means the pipeline can go no further: the session's state is
``failed`` with the error, and the service refuses its further batches (409) until it is deleted.

Workers may share :class:`ComputeSlots`, held while a worker applies a batch or
publishes: with N slots at most N workers compute at once, whatever the number
of sessions, taking turns in arrival order one scan (or ``TURN_MESSAGES``
odometry messages, or one publish) at a time, so a session replaying a long log
or fed huge batches cannot starve the others. Under the GIL more workers
computing at once add no throughput; they only make every request thread wait
longer for the interpreter (measured with ``cairn bench load``: see docs/operations.md).
"""
from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from cairn.frontends.scan import LaserScan
from cairn.frontends.errors import CairnError
from cairn.graph.config import SessionConfig
from cairn.graph.measurement_input import raw_odometry_in_order
from cairn.graph.snapshot import Snapshot
from cairn.server.logs import session_id_var
from cairn.server.metrics import Metrics
from cairn.server.schemas import covariance_matrix
from cairn.server.store import BatchRecord, Store

log = logging.getLogger(__name__)

PipelineFactory = Callable[[SessionConfig], Any]
FETCH_BATCHES = 16         # batches read from the store per round trip
PUBLISH_INTERVAL_S = 0.2   # while catching up, publish at most this often
SETTLE_AFTER_S = 0.5       # idle this long before computing covariances (a flush does not wait)
RELEASE_AFTER_S = 30.0     # settled and idle this long: the pipeline gives back its background thread
TURN_MESSAGES = 500        # odometry / wheel / IMU messages applied in one turn of the compute slots
STORE_RETRY_S = 1.0        # a store read that failed is tried again after this


def default_pipeline(config: SessionConfig):
    """The real core pipeline (imported on first use: GTSAM is heavy)."""
    from cairn.graph.pipeline import SlamPipeline

    return SlamPipeline(config)


def _turns(items: list, size: int):
    """``items`` in consecutive chunks of at most ``size``."""
    for start in range(0, len(items), size):
        yield items[start:start + size]


class _PipelineFailed(Exception):
    """The pipeline raised an error it cannot recover from: the session stops processing."""


class ComputeSlots:
    """A counting semaphore that serves waiters first come, first served (``with slots: ...``)."""

    def __init__(self, slots: int):
        if slots < 1:
            raise ValueError(f"slots must be at least 1, got {slots}")
        self._free = slots
        self._queue: deque[object] = deque()
        self._cond = threading.Condition()

    def __enter__(self) -> ComputeSlots:
        ticket = object()
        with self._cond:
            self._queue.append(ticket)
            self._cond.wait_for(lambda: self._free > 0 and self._queue[0] is ticket)
            self._queue.popleft()
            self._free -= 1
            self._cond.notify_all()   # the next in line may find a free slot too
        return self

    def __exit__(self, *exc) -> None:
        with self._cond:
            self._free += 1
            self._cond.notify_all()


class _PipelineTotals(NamedTuple):
    """Cumulative pipeline figures the metrics count (names are Metrics counter names)."""

    optimisation_seconds: float = 0.0
    optimiser_updates: float = 0.0
    loop_closures_accepted: float = 0.0
    loop_closures_rejected: float = 0.0

    @classmethod
    def of(cls, status: dict[str, Any]) -> _PipelineTotals:
        optimiser, loops = status.get("optimiser") or {}, status.get("loop_closures") or {}
        return cls(float(optimiser.get("total_s", 0.0)), float(optimiser.get("updates", 0)),
                   float(loops.get("accepted", 0)), float(loops.get("rejected", 0)))


@dataclass(frozen=True)
class Published:
    """What readers see: the estimate after batches 1..seq, and the worker's counters then."""

    snapshot: Snapshot
    seq: int = 0
    settled: bool = True            # True: published while idle, covariances computed when possible
    odometry_processed: int = 0
    scans_processed: int = 0
    wheels_processed: int = 0
    imu_processed: int = 0
    pipeline_status: dict[str, Any] = field(default_factory=dict)


class SessionWorker:
    """The thread that owns one session's pipeline."""

    def __init__(self, session_id: str, config: dict[str, Any], store: Store, accepted_seq: int,
                 pipeline_factory: PipelineFactory = default_pipeline, metrics: Metrics | None = None,
                 compute_slots: ComputeSlots | None = None):
        self.session_id = session_id
        self._slots = compute_slots or contextlib.nullcontext()
        self._metrics = metrics or Metrics()
        self._seen = _PipelineTotals()   # the pipeline's cumulative figures at the last publish
        self._config = config
        self._store = store
        self._factory = pipeline_factory
        self._cond = threading.Condition()
        self._accepted_seq = accepted_seq
        self._replay_seq = accepted_seq   # the log stored before this worker started: replayed, not a backlog
        self._stopping = False
        self._settle_requested = False
        self._settled_seq = 0            # the last batch processed when pipeline.settle ran
        self._processed_seq = 0   # worker thread only; may run ahead of _published.seq
        self._published_at = 0.0
        self._state = "starting"
        self.failure: str | None = None   # why the pipeline stopped, when it failed
        self._errors = 0
        self._last_error: str | None = None
        self._released = False          # the pipeline gave back its background thread (RELEASE_AFTER_S)
        self._odometry_processed = 0
        self._scans_processed = 0
        self._wheels_processed = 0
        self._imu_processed = 0
        base2laser = config.get("base2laser", {})
        self._published = Published(
            Snapshot.empty((base2laser.get("x", 0.0), base2laser.get("y", 0.0), base2laser.get("theta", 0.0))))
        self._thread = threading.Thread(target=self._run, name=f"cairn-session-{session_id}", daemon=True)

    # -- control (any thread) --------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def notify_accepted(self, seq: int) -> None:
        """Batch ``seq`` is durably in the store: wake up and process it."""
        with self._cond:
            if seq > self._accepted_seq:
                self._accepted_seq = seq
                self._cond.notify_all()

    def flush(self, timeout_s: float) -> bool:
        """Wait until every batch accepted before this call is processed and published.

        If nothing newer arrived meanwhile, also wait for the settled (with
        covariance) snapshot. False on timeout, or if the worker failed or stopped.
        """
        with self._cond:
            target = self._accepted_seq
            if not self._published.settled or self._settled_seq < target:
                self._settle_requested = True
                self._cond.notify_all()

            def done() -> bool:
                pub = self._published
                return (self._state in ("failed", "stopped") or
                        (pub.seq >= target and ((pub.settled and self._settled_seq >= target)
                                                or self._accepted_seq > pub.seq)))

            self._cond.wait_for(done, timeout=timeout_s)
            pub = self._published
            return pub.seq >= target

    # -- reading (any thread) -------------------------------------------------
    @property
    def pending_batches(self) -> int:
        """Batches accepted but not yet processed and published: this session's queue depth."""
        return max(self._accepted_seq - self._published.seq, 0)

    @property
    def backlog_batches(self) -> int:
        """Batches accepted since this worker started and not yet processed: what the pending limit counts
        (the stored log it replays on start-up is not a backlog)."""
        return max(self._accepted_seq - max(self._published.seq, self._replay_seq), 0)

    @property
    def published(self) -> Published:
        """The latest publication; an atomic reference read."""
        return self._published

    def status(self) -> dict[str, Any]:
        pub = self._published
        with self._cond:
            accepted, state = self._accepted_seq, self._state
            errors, last_error = self._errors, self._last_error
        if state == "running":
            state = "processing" if accepted > pub.seq else "settling" if not pub.settled else "idle"
        return {
            "state": state,
            "batches_processed": pub.seq,
            "odometry_processed": pub.odometry_processed,
            "scans_processed": int(pub.pipeline_status.get("scans_processed", pub.scans_processed)),
            "scans_handed": pub.scans_processed,
            "wheels_processed": pub.wheels_processed,
            "imu_processed": pub.imu_processed,
            "scans_pending": int(pub.pipeline_status.get("scans_pending", 0)),
            "waiting": pub.pipeline_status.get("waiting"),
            "keyframes": int(pub.pipeline_status.get("keyframes", len(pub.snapshot.keyframe_index))),
            "snapshot_version": pub.snapshot.version,
            "errors": errors,
            "last_error": last_error,
            "pipeline": pub.pipeline_status,
        }

    # -- the worker thread ---------------------------------------------------
    def _run(self) -> None:
        session_id_var.set(self.session_id)   # this thread's log lines carry the session id
        try:
            pipeline = self._factory(SessionConfig.model_validate(self._config))
        except Exception as exc:  # a bad stored config must not take the service down
            log.exception("session %s: cannot build its pipeline", self.session_id)
            self._record_error(exc)
            self._set_state("failed")
            return
        self._set_state("running")
        try:
            self._serve(pipeline)
        except _PipelineFailed as exc:
            with self._cond:
                self.failure = str(exc)
            self._set_state("failed")
        finally:
            close = getattr(pipeline, "close", None)    # its background thread, if any
            if close is not None:
                self._guard(close)

    def _serve(self, pipeline) -> None:
        idle_since = time.monotonic()
        while True:
            action = self._next_action(idle_since)
            if action == "stop":
                return
            if action == "release":
                release = getattr(pipeline, "release", None)   # its background thread, until there is work again
                if release is not None:
                    self._guard(release)
                self._released = True
                continue
            self._released = False
            if action == "process":
                if not self._process_some(pipeline):  # session deleted under us; wait to be stopped
                    with self._cond:
                        self._cond.wait_for(lambda: self._stopping, timeout=1.0)
            elif action == "publish":
                with self._slots:
                    self._publish(pipeline, self._processed_seq, settled=False)
            elif action == "covariances":
                with self._slots:
                    self._publish(pipeline, self._processed_seq, settled=True)
            else:   # settle: asked by a flush, or idle long enough
                with self._cond:
                    self._settle_requested = False
                with self._slots:
                    settle = getattr(pipeline, "settle", None)   # loops waiting, map refinement
                    if settle is not None:
                        self._guard(settle)
                    self._publish(pipeline, self._processed_seq, settled=True)
                with self._cond:
                    self._settled_seq = self._processed_seq
                    self._cond.notify_all()
            idle_since = time.monotonic()

    def _next_action(self, idle_since: float) -> str:
        """Block until there is something to do: stop, process, publish or settle."""
        with self._cond:
            while True:
                if self._stopping:
                    self._state = "stopped"
                    self._cond.notify_all()
                    return "stop"
                if self._accepted_seq > self._processed_seq:
                    return "process"
                if self._processed_seq > self._published.seq:
                    return "publish"
                if self._settle_requested:     # a flush waits
                    if self._settled_seq < self._processed_seq:
                        return "settle"
                    if not self._published.settled:
                        return "covariances"
                    self._settle_requested = False
                if self._published.settled:
                    release_s = idle_since + RELEASE_AFTER_S - time.monotonic()
                    if self._released:
                        self._cond.wait()
                    elif release_s > 0:
                        self._cond.wait(release_s)
                    elif self._settled_seq < self._processed_seq:
                        return "settle"       # idle_since restarts: the release waits once more
                    else:
                        return "release"
                    continue
                wait_s = idle_since + SETTLE_AFTER_S - time.monotonic()
                if wait_s <= 0:
                    return "covariances"
                self._cond.wait(wait_s)

    def _process_some(self, pipeline) -> bool:
        """Apply the next few stored batches, publishing unless a backlog makes that wasteful. A store
        that cannot be read now (an I/O error) is retried after a second: the batches are in it."""
        try:
            batches = self._store.batches_after(self.session_id, self._processed_seq, FETCH_BATCHES)
        except Exception as exc:
            log.exception("session %s: cannot read its stored batches; retrying", self.session_id)
            self._record_error(exc)
            with self._cond:
                self._cond.wait_for(lambda: self._stopping, timeout=STORE_RETRY_S)
            return True
        for batch in batches:
            self._apply(pipeline, batch)
            self._processed_seq = batch.seq
            backlog = self._accepted_seq > batch.seq
            if not backlog or time.monotonic() - self._published_at >= PUBLISH_INTERVAL_S:
                with self._slots:
                    self._publish(pipeline, batch.seq, settled=False)
            self._metrics.inc("batches_processed")
            self._metrics.inc("scans_processed", len(batch.payload.get("scans", [])))
            if self._stopping:
                break
        return bool(batches)

    def _apply(self, pipeline, batch: BatchRecord) -> None:
        """Hand one stored batch to the pipeline: its odometry first, then its scans, then its spots.

        Raw wheel and IMU messages are merged by stamp (graph.measurement_input.raw_odometry_in_order).
        """
        for chunk in _turns(batch.payload.get("odometry", []), TURN_MESSAGES):
            with self._slots:
                for odo in chunk:
                    self._odometry_processed += 1
                    cov = covariance_matrix(odo["covariance"]) if odo.get("covariance") is not None else None
                    self._guard(pipeline.add_odometry, odo["stamp"], np.array([odo["x"], odo["y"], odo["theta"]]),
                                cov)
        raw = raw_odometry_in_order(batch.payload.get("imu", []), batch.payload.get("wheels", []))
        for chunk in _turns(raw, TURN_MESSAGES):
            with self._slots:
                for kind, m in chunk:
                    if kind == "imu":
                        self._imu_processed += 1
                        self._guard(pipeline.add_imu, m["stamp"], m["yaw_rate"])
                    else:
                        self._wheels_processed += 1
                        self._guard(pipeline.add_wheel_ticks, m["stamp"], m["left_ticks"], m["right_ticks"])
        for s in batch.payload.get("scans", []):
            self._scans_processed += 1
            with self._slots:   # one scan per turn
                self._guard(lambda: pipeline.add_scan(LaserScan(
                    stamp=s["stamp"], angle_min=s["angle_min"], angle_increment=s["angle_increment"],
                    range_min=s["range_min"], range_max=s["range_max"], ranges=np.array(s["ranges"], float))))
        for chunk in _turns(batch.payload.get("spots", []), TURN_MESSAGES):
            with self._slots:
                for m in chunk:
                    self._guard(pipeline.add_spot, m["stamp"], m["laser_id"], m["u"], m["v"], m["range"],
                                m.get("sigma_px"), m.get("sigma_range"))

    def _publish(self, pipeline, seq: int, settled: bool) -> None:
        t0 = time.perf_counter()
        snapshot = self._guard(pipeline.snapshot, with_covariance=settled)
        if snapshot is None and settled:  # covariance failed: publish the plain estimate
            snapshot = self._guard(pipeline.snapshot, with_covariance=False)
        if snapshot is None:
            snapshot = self._published.snapshot
        pipeline_status = self._guard(pipeline.status) or {}
        self._count_pipeline_figures(pipeline_status)
        if settled:
            pipeline_status = {**pipeline_status, "covariance_s": round(time.perf_counter() - t0, 6)}
        published = Published(snapshot, seq, settled, self._odometry_processed, self._scans_processed,
                              self._wheels_processed, self._imu_processed, pipeline_status)
        with self._cond:
            self._published = published  # the atomic swap readers rely on
            self._published_at = time.monotonic()
            self._cond.notify_all()

    def _guard(self, call, *args, **kwargs):
        """Run a pipeline call. A measurement the core refuses (a CairnError: out of order, a spot off
        its camera) is logged, counted and dropped; any other exception leaves the pipeline in no state
        to go on, so the session fails (``_PipelineFailed``)."""
        try:
            return call(*args, **kwargs)
        except CairnError as exc:
            log.warning("session %s: pipeline call %s refused a measurement: %s", self.session_id,
                        getattr(call, "__name__", "add_scan"), exc)
            self._record_error(exc)
            return None
        except Exception as exc:
            log.exception("session %s: pipeline call %s failed", self.session_id,
                          getattr(call, "__name__", "add_scan"))
            self._record_error(exc)
            raise _PipelineFailed(f"{type(exc).__name__}: {exc}") from exc

    def _count_pipeline_figures(self, pipeline_status: dict[str, Any]) -> None:
        """Add what the pipeline did since the last publish to the process-wide metrics."""
        now = _PipelineTotals.of(pipeline_status)
        for name, before, after in zip(_PipelineTotals._fields, self._seen, now):
            if after > before:
                self._metrics.inc(name, after - before)
        self._seen = now

    def _record_error(self, exc: Exception) -> None:
        self._metrics.inc("pipeline_errors")
        with self._cond:
            self._errors += 1
            self._last_error = f"{type(exc).__name__}: {exc}"

    def _set_state(self, state: str) -> None:
        with self._cond:
            self._state = state
            self._cond.notify_all()
