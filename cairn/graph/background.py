"""A session's background thread: frontend jobs that need nothing but their inputs.

Loop verification and half of map refinement's matches run here while the session thread goes
on; their compiled kernels release the GIL. Each outcome is collected at a fixed point of the
pipeline, so the map is the same whether the jobs ran here or, with ``enabled`` off, at once in
the calling thread.
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable


class BackgroundWorker:
    """One thread, started on the first job; ``submit`` returns a Future either way."""

    def __init__(self, enabled: bool = True, name: str = "cairn-session-jobs"):
        self.enabled = enabled
        self._name = name
        self._executor: ThreadPoolExecutor | None = None
        self.submitted = 0

    def submit(self, fn: Callable[..., Any], *args) -> Future:
        self.submitted += 1
        if not self.enabled:
            done: Future = Future()
            try:
                done.set_result(fn(*args))
            except Exception as exc:   # raised where the outcome is collected, as from the thread
                done.set_exception(exc)
            return done
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=self._name)
        return self._executor.submit(fn, *args)

    def close(self) -> None:
        """Stop the thread; jobs not started are dropped."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
