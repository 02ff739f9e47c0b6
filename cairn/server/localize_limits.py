"""What a /localize costs, estimated before it runs, and the slots global localisation takes turns on.

X1SMSM matching (seed 004) casts map-scans: one ray per beam of the scan laid on its
panoramic grid (N = 2π / angle_increment beams; a partial scan is closed to it). Global
localisation ranks every hypothesis over the map's free space (two map-scans each: one
to align its heading, one to score it) and registers the best ``global_top`` of them;
a registration casts about ``REGISTRATION_MAP_SCANS`` map-scans. So its rays are about

    N · (2 · hypotheses + REGISTRATION_MAP_SCANS · global_top)

Measured on the development machine: the 28 × 16 m simulated floor, 12,504 hypotheses,
a 180-beam scan (N = 358): 20 M rays, 17 s of one core; an 8192-beam scan there would
be 470 M. ICP from a pose casts nothing and costs milliseconds.
"""
from __future__ import annotations

import math
import threading

from cairn.server.errors import FieldError, InvalidMap, LocalizeBusy

REGISTRATION_MAP_SCANS = 6400   # map-scans one X1SMSM registration casts, about (the profile above)
RETRY_AFTER_S = 5


def panoramic_beams(n_ranges: int, angle_increment_rad: float) -> int:
    """N: the beams of the panoramic grid the scan is laid on (itself when it already covers the circle)."""
    return max(n_ranges, int(round(2 * math.pi / abs(angle_increment_rad))))


def check_rays(rays: float, budget: int, what: str, hint: str) -> None:
    """InvalidMap (422, naming scan.ranges) when ``rays`` is over ``budget`` (CAIRN_MAX_GLOBAL_LOCALIZE_RAYS)."""
    if rays > budget:
        raise InvalidMap(
            f"{what} would cast about {rays:.3g} map-scan rays, more than {budget:.3g} "
            f"(CAIRN_MAX_GLOBAL_LOCALIZE_RAYS); {hint}",
            [FieldError("scan.ranges", f"about {rays:.3g} rays to cast, at most {budget:.3g}")])


def global_rays(n_beams: int, hypotheses: int, top: int) -> float:
    return float(n_beams) * (2 * hypotheses + REGISTRATION_MAP_SCANS * top)


class GlobalLocalizeSlots:
    """At most ``slots`` global localisations at once; one more is refused (503 with Retry-After), not queued,
    so waiting clients cannot pile up behind seconds of CPU each."""

    def __init__(self, slots: int):
        self._free = threading.BoundedSemaphore(slots)
        self.slots = slots

    def __enter__(self) -> GlobalLocalizeSlots:
        if not self._free.acquire(blocking=False):
            raise LocalizeBusy(f"{self.slots} global localisation(s) are running, the most at once "
                               "(CAIRN_GLOBAL_LOCALIZE_CONCURRENCY); retry after Retry-After seconds",
                               [FieldError("pose", "absent: global localisation")],
                               headers={"Retry-After": str(RETRY_AFTER_S)})
        return self

    def __exit__(self, *exc) -> None:
        self._free.release()
