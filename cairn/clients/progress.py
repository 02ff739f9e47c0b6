"""A one-line progress bar on a terminal; silent anywhere else. And what a replay's bar says."""
from __future__ import annotations

import sys
import time
from typing import IO, Any, Mapping


class ProgressBar:
    """``[#####.....] 120/910 scans  38.1/s  detail``, redrawn in place on a TTY stream.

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

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self._t0

    def update(self, done: int, detail: str = "") -> None:
        self.done = done
        if not self.enabled:
            return
        frac = min(done / self.total, 1.0) if self.total else 1.0
        filled = int(round(frac * self.width))
        rate = done / max(self.elapsed_s, 1e-9)
        bar = "#" * filled + "." * (self.width - filled)
        tail = f"  {detail}" if detail else ""
        self.stream.write(f"\r[{bar}] {done}/{self.total} {self.label} {rate:6.1f}/s{tail}\033[K")
        self.stream.flush()

    def close(self, message: str = "") -> None:
        if self.enabled:
            self.stream.write(f"\r\033[K{message}\n" if message else "\n")
            self.stream.flush()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def processing_detail(status: Mapping[str, Any], posted: int | None = None) -> str:
    """``posted 400 · 120 keyframes · 3 loops closed, 1 rejected`` from a session's status."""
    loops = (status.get("pipeline") or {}).get("loop_closures") or {}
    accepted, rejected = int(loops.get("accepted", 0)), int(loops.get("rejected", 0))
    parts = [] if posted is None else [f"posted {posted}"]
    parts.append(f"{int(status.get('keyframes', 0))} keyframes")
    parts.append(f"{accepted} loop{'s' if accepted != 1 else ''} closed, {rejected} rejected")
    return " · ".join(parts)
