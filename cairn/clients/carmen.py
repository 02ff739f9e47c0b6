"""CARMEN laser logs: the ``FLASER`` reader and writer pair.

A front-laser line reads::

    FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp

``x y theta`` is the (SLAM-corrected) laser pose, kept as the reference;
``odom_x odom_y odom_theta`` is what the robot's odometry reported, the pose a
robot would send. Beam i points at −π/2 + i·π/n (n even) or −π/2 + i·π/(n−1)
(n odd). Ranges at or above the log's maximum range mean "no return".
Other messages (``PARAM``, ``ODOM``, ``NEFF``, comments, ...) are skipped.
"""
from __future__ import annotations

import gzip
import io
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Iterable, Iterator

import numpy as np

from cairn.frontends.errors import CairnError

log = logging.getLogger(__name__)

PathOrFile = str | Path | IO[str]

# Fields of a FLASER line after the n ranges: 6 pose numbers, ipc stamp, host, logger stamp
_TRAILER_FIELDS = 9
# Beams shorter than this are treated as sensor noise, not returns (m)
DEFAULT_RANGE_MIN_M = 0.0


class CarmenFormatError(CairnError, ValueError):
    """A CARMEN log line could not be read; the message names the line."""


@dataclass(frozen=True)
class CarmenScan:
    """One FLASER record.

    stamp      : float, ipc timestamp, s
    ranges     : ndarray (n,), m; values >= the log's max range mean no return
    odom       : ndarray (3,), odom2base (x m, y m, theta rad) as the robot reported it
    reference  : ndarray (3,), corrected pose (x m, y m, theta rad) in the map frame
    """

    stamp: float
    ranges: np.ndarray = field(repr=False)
    odom: np.ndarray
    reference: np.ndarray
    hostname: str = "cairn"

    def __post_init__(self):
        object.__setattr__(self, "ranges", np.asarray(self.ranges, dtype=float).reshape(-1))
        object.__setattr__(self, "odom", np.asarray(self.odom, dtype=float).reshape(3))
        object.__setattr__(self, "reference", np.asarray(self.reference, dtype=float).reshape(3))

    @property
    def beams(self) -> int:
        return int(self.ranges.size)

    @property
    def angle_min(self) -> float:
        """First beam's angle, laser frame, rad."""
        return -math.pi / 2

    @property
    def angle_increment(self) -> float:
        """Angle between beams, rad: π/n for even n, π/(n−1) for odd n."""
        n = self.beams
        return math.pi / n if n % 2 == 0 else math.pi / (n - 1)


@dataclass(frozen=True)
class CarmenLog:
    """The FLASER records of one log, in file order, plus what applies to all of them.

    max_range_m : ranges at or above it are "no return"; report it as range_max
    range_min_m : ranges below it are not returns either
    params      : the log's PARAM lines, name -> value text
    """

    scans: list[CarmenScan]
    max_range_m: float
    range_min_m: float = DEFAULT_RANGE_MIN_M
    params: dict[str, str] = field(default_factory=dict)
    source: str | None = None

    def __len__(self) -> int:
        return len(self.scans)

    def __iter__(self) -> Iterator[CarmenScan]:
        return iter(self.scans)

    def __getitem__(self, i: int) -> CarmenScan:
        return self.scans[i]

    def head(self, n: int) -> CarmenLog:
        """The first n scans as a log with the same metadata."""
        return replace(self, scans=self.scans[:n])

    def laser_scan(self, i: int):
        """Scan i as a :class:`cairn.frontends.scan.LaserScan`, with the log's range limits."""
        from cairn.frontends.scan import LaserScan

        s = self.scans[i]
        return LaserScan(stamp=s.stamp, angle_min=s.angle_min, angle_increment=s.angle_increment,
                         range_min=self.range_min_m, range_max=self.max_range_m, ranges=s.ranges)

    @property
    def stamps(self) -> np.ndarray:
        """(n,) s."""
        return np.array([s.stamp for s in self.scans], dtype=float)

    @property
    def odometry(self) -> np.ndarray:
        """(n, 3) odom poses (x m, y m, theta rad)."""
        return np.array([s.odom for s in self.scans], dtype=float).reshape(-1, 3)

    @property
    def references(self) -> np.ndarray:
        """(n, 3) reference poses (x m, y m, theta rad)."""
        return np.array([s.reference for s in self.scans], dtype=float).reshape(-1, 3)

    @property
    def stamps_increasing(self) -> bool:
        """True when every stamp is later than the one before."""
        return bool(np.all(np.diff(self.stamps) > 0))

    def with_steady_clock(self, period_s: float = 1.0) -> CarmenLog:
        """Restamp scan i as ``first stamp + i * period_s``.

        Some old logs kept too few digits, so stamps repeat or step back; the
        shared bench tool (``noisy_odometry.py``) applies the same rewrite.
        """
        if not self.scans:
            return self
        t0 = self.scans[0].stamp
        return replace(self, scans=[replace(s, stamp=t0 + i * period_s) for i, s in enumerate(self.scans)])


# -- reading -------------------------------------------------------------------

def read_carmen_log(path_or_file: PathOrFile, max_range_m: float | None = None,
                    range_min_m: float = DEFAULT_RANGE_MIN_M) -> CarmenLog:
    """Read the FLASER records of a CARMEN log (plain or gzip), a path or an open text file.

    max_range_m : "no return" threshold, m; default the largest range in the log
    """
    if max_range_m is not None and not (math.isfinite(max_range_m) and max_range_m > 0):
        raise CarmenFormatError(f"max_range_m must be a positive number, got {max_range_m!r}")
    source = None if hasattr(path_or_file, "read") else str(path_or_file)
    with _open_text(path_or_file) as f:
        scans, params = _parse(f, source or "<stream>")
    if max_range_m is None:
        max_range_m = max((float(s.ranges.max()) for s in scans if s.beams), default=0.0)
        if not max_range_m > 0:
            max_range_m = math.inf
    log.debug("read %d FLASER scans from %s, max range %.2f m", len(scans), source, max_range_m)
    return CarmenLog(scans=scans, max_range_m=float(max_range_m), range_min_m=range_min_m,
                     params=params, source=source)


def _open_text(path_or_file: PathOrFile):
    if hasattr(path_or_file, "read"):
        first = path_or_file.read(0)
        if isinstance(first, bytes):  # a binary stream: gzip or plain bytes
            return _wrap_binary(path_or_file)
        return _NoClose(path_or_file)
    path = Path(path_or_file)
    if not path.exists():
        raise CarmenFormatError(f"no such CARMEN log: {path}")
    return _wrap_binary(open(path, "rb"))


def _wrap_binary(raw: IO[bytes]) -> IO[str]:
    buffered = raw if hasattr(raw, "peek") else io.BufferedReader(raw)
    magic = buffered.peek(2)[:2]
    stream = gzip.GzipFile(fileobj=buffered) if magic == b"\x1f\x8b" else buffered
    return io.TextIOWrapper(stream, encoding="utf-8", errors="replace")


class _NoClose:
    """Use a caller's file in a ``with`` block without closing it."""

    def __init__(self, f):
        self._f = f

    def __enter__(self):
        return self._f

    def __exit__(self, *exc):
        return False


def _parse(lines: Iterable[str], source: str) -> tuple[list[CarmenScan], dict[str, str]]:
    scans: list[CarmenScan] = []
    params: dict[str, str] = {}
    for lineno, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        kind = fields[0]
        if kind == "PARAM":
            if len(fields) >= 3:
                params[fields[1]] = fields[2]
        elif kind == "FLASER":
            scans.append(_parse_flaser(fields, f"{source}:{lineno}"))
        # ODOM, RLASER, NEFF, TRUEPOS, SYNC, ...: not needed for replay
    return scans, params


def _parse_flaser(fields: list[str], where: str) -> CarmenScan:
    try:
        n = int(fields[1])
    except (IndexError, ValueError):
        raise CarmenFormatError(f"{where}: FLASER needs a beam count, got {fields[1:2]}") from None
    if n < 2:
        raise CarmenFormatError(f"{where}: FLASER beam count must be at least 2, got {n}")
    expected = 2 + n + _TRAILER_FIELDS
    if len(fields) < expected:
        raise CarmenFormatError(
            f"{where}: FLASER with {n} beams needs {expected} fields, got {len(fields)}")
    try:
        ranges = np.array(fields[2:2 + n], dtype=float)
        x, y, theta, ox, oy, otheta = (float(v) for v in fields[2 + n:8 + n])
        stamp = float(fields[8 + n])
    except ValueError as e:
        raise CarmenFormatError(f"{where}: FLASER has a non-numeric field ({e})") from None
    numbers = np.concatenate([ranges, [x, y, theta, ox, oy, otheta, stamp]])
    if not np.all(np.isfinite(numbers)):
        raise CarmenFormatError(f"{where}: FLASER has a NaN or infinite value")
    if np.any(ranges < 0):
        raise CarmenFormatError(f"{where}: FLASER has a negative range ({ranges.min()} m)")
    return CarmenScan(stamp=stamp, ranges=ranges, odom=(ox, oy, otheta),
                      reference=(x, y, theta), hostname=fields[9 + n])


# -- writing -------------------------------------------------------------------

def write_carmen_log(path_or_file: PathOrFile, records: CarmenLog | Iterable[CarmenScan],
                     params: dict[str, str] | None = None) -> None:
    """Write records as a CARMEN log of PARAM and FLASER lines (gzip if the path ends in .gz).

    A log's own params are written unless ``params`` is given.
    """
    if params is None:
        params = records.params if isinstance(records, CarmenLog) else {}
    if hasattr(path_or_file, "write"):
        _write(path_or_file, records, params)
        return
    path = Path(path_or_file)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", encoding="utf-8") as f:
        _write(f, records, params)


def _write(f: IO[str], records: Iterable[CarmenScan], params: dict[str, str]) -> None:
    f.write("# written by cairn: FLASER n r_1..r_n x y theta odom_x odom_y odom_theta "
            "ipc_timestamp ipc_hostname logger_timestamp\n")
    for name, value in params.items():
        f.write(f"PARAM {name} {value} cairn 0\n")
    for s in records:
        ranges = " ".join(_num(r) for r in s.ranges)
        ref = " ".join(f"{v:.6f}" for v in s.reference)
        odom = " ".join(f"{v:.6f}" for v in s.odom)
        f.write(f"FLASER {s.beams} {ranges} {ref} {odom} {s.stamp:.6f} {s.hostname} {s.stamp:.6f}\n")


def _num(r: float) -> str:
    return f"{r:.4f}".rstrip("0").rstrip(".") or "0"
