"""Frontend work handed to a child process while the session thread goes on.

Some of a keyframe's work needs nothing from the graph but what its job carries: the
verification of a loop candidate (graph.loops.VerifyJob: correlative search, ICP,
recovery), the line segments of a scan, map refinement's matches when the session
settles. The pipeline submits such jobs and collects each outcome at a fixed later point
(the keyframe its result is due, or the settle), doing the next keyframes' scan matching
and iSAM2 updates meanwhile.

Outcomes are collected at the same points whether the jobs ran in the child or in the
calling thread, and each is a pure function of its job, so the two give the same map to
the last digit: the child only makes it sooner on a machine with a core to spare. If the
child cannot be started (a daemonic process may not have children) or dies, the jobs run
in the calling thread from then on.

    offload = Offload(LoopVerifier(cfg, icp, inflation), background=True)
    ticket = offload.submit("verify", job)    # keyframe k
    ...                                       # keyframe k + 1's own work
    outcome = offload.collect(ticket)
"""
from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.forkserver
import pickle
from collections import deque

from graph.line_map import scan_segments
from graph.loops import LoopVerifier
from graph.refinement import refinement_constraints

log = logging.getLogger(__name__)

KINDS = ("verify", "segments", "refine")
_LOST = object()   # a job the child did not answer


def _forkserver():
    ctx = multiprocessing.get_context("forkserver")
    # the main module too, once, rather than in every child (a service's entry point imports its CLI)
    ctx.set_forkserver_preload(["__main__", "graph.offload"])
    return ctx


def start_forkserver() -> None:
    """Start the interpreter the children are forked from (about half a second), so that a session's
    first job does not wait for it. A service calls this at start-up; it is otherwise started on first use."""
    try:
        _forkserver()
        multiprocessing.forkserver.ensure_running()
    except (OSError, ValueError) as exc:      # the sessions will run their jobs in their own threads
        log.warning("cannot start the forkserver for frontend jobs: %s", exc)


def _run(verifier: LoopVerifier, kind: str, payload):
    if kind == "verify":
        return verifier.run(payload)
    if kind == "segments":
        return scan_segments(*payload)
    return refinement_constraints(*payload)


def _serve(conn, verifier: LoopVerifier) -> None:
    """The child: run jobs in order until the parent's end of the pipe closes."""
    while True:
        try:
            kind, payload = conn.recv()
        except (EOFError, OSError):
            return
        try:
            outcome = _run(verifier, kind, payload)
        except Exception as exc:      # handed back and raised in the parent, as in its own thread
            outcome = exc
        try:
            try:
                conn.send(outcome)
            except (TypeError, AttributeError, pickle.PicklingError):   # an exception that cannot travel
                conn.send(RuntimeError(f"in the frontend job process: {outcome!r}"))
        except OSError:               # the parent has gone or closed its end
            return


class Offload:
    """Jobs in submission order; ``collect`` a ticket's outcome any time after ``submit``."""

    def __init__(self, verifier: LoopVerifier, background: bool):
        self._verifier = verifier           # the child's copy of it holds the child's cache
        self._background = background
        self._conn = None
        self._process = None
        self._next = 0
        self._queue: deque[tuple[int, str, object, bool]] = deque()   # (ticket, kind, payload, in child)
        self._done: dict[int, object] = {}

    @property
    def in_child(self) -> bool:
        """A child process runs the jobs."""
        return self._process is not None

    @property
    def pid(self) -> int | None:
        """The child's process id, if one runs."""
        return None if self._process is None else self._process.pid

    @property
    def submitted(self) -> int:
        return self._next

    def submit(self, kind: str, payload) -> int:
        """Queue a job ("verify", "segments" or "refine"); returns its ticket."""
        if kind not in KINDS:
            raise ValueError(f"unknown job kind {kind!r}: one of {', '.join(KINDS)}")
        ticket, self._next = self._next, self._next + 1
        sent = False
        if self._background and self._start():
            try:
                self._conn.send((kind, payload))
                sent = True
            except (OSError, ValueError) as exc:
                self._lost(exc)
        self._queue.append((ticket, kind, payload, sent))
        return ticket

    def collect(self, ticket: int):
        """The outcome of a submitted job (KeyError if it was never submitted or already collected)."""
        while ticket not in self._done:
            if not self._queue:
                raise KeyError(f"no job {ticket} is pending")
            t, kind, payload, sent = self._queue.popleft()
            outcome = self._receive() if sent and self._conn is not None else _LOST
            self._done[t] = _run(self._verifier, kind, payload) if outcome is _LOST else outcome
        outcome = self._done.pop(ticket)
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    def close(self) -> None:
        """Stop the child for good; the jobs still queued run here when collected. (The child also
        stops by itself when this object goes: its pipe closes.)"""
        self._background = False
        self.stop()

    def stop(self) -> None:
        """Stop the child until the next job (an idle session holds no process); the jobs still
        queued run here when collected."""
        if self._conn is not None:
            self._conn.close()
        if self._process is not None:
            self._process.join(timeout=2.0)
            if self._process.is_alive():
                self._process.terminate()
        self._conn = self._process = None
        # jobs sent but not answered run here when collected (a later child knows nothing of them)
        self._queue = deque((t, kind, payload, False) for t, kind, payload, _ in self._queue)

    def _receive(self):
        try:
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            self._lost(exc)
            return _LOST

    def _start(self) -> bool:
        if self._process is not None:
            return True
        try:
            # a fresh interpreter forks the child, never this (threaded) process
            ctx = _forkserver()
            parent, child = ctx.Pipe()
            process = ctx.Process(target=_serve, args=(child, self._verifier), name="cairn-offload", daemon=True)
            process.start()
            child.close()
        except (OSError, AssertionError, ValueError) as exc:   # AssertionError: a daemonic parent
            log.warning("frontend jobs stay in this process: %s", exc)
            self._background = False
            return False
        self._conn, self._process = parent, process
        return True

    def _lost(self, exc: BaseException) -> None:
        log.warning("the frontend job process is gone (%r): running its jobs in this process from now on", exc)
        self.close()
