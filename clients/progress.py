"""A one-line progress bar on a terminal; silent anywhere else."""
from __future__ import annotations

import sys
import time
from typing import IO


class ProgressBar:
    """``[#####.....] 120/910 scans  38.1/s``, redrawn in place on a TTY stream.

    Draws nothing when ``quiet`` or when the stream is not a terminal (CI logs,
    pipes), so captured output stays clean.
    """

    def __init__(self, total: int, label: str = "scans", stream: IO[str] | None = None,
                 quiet: bool = False, width: int = 30):
        self.total, self.label, self.width = max(int(total), 0), label, width
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = not quiet and bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0
        self._t0 = time.monotonic()

    def update(self, done: int) -> None:
        self.done = done
        if not self.enabled:
            return
        frac = done / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        rate = done / max(time.monotonic() - self._t0, 1e-9)
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {done}/{self.total} {self.label} {rate:6.1f}/s")
        self.stream.flush()

    def close(self, message: str = "") -> None:
        if self.enabled:
            self.stream.write(f"\r\033[K{message}\n" if message else "\n")
            self.stream.flush()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
