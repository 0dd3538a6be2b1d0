"""Which clock is which: monotonic inside a process, wall clock on the wire.

Every deadline, age, timeout, lease and period inside a rowpilot process runs on
``time.monotonic()``: a receipt time is stamped on it, the cores are handed it as
``now``, and NTP or GNSS time sync stepping the wall clock at boot changes
nothing (docs/safety.md "Clocks"). Wall-clock time is for what leaves the
process: message ``stamp`` / ``grant_until`` fields, logs and recordings.

The one conversion: :func:`to_wall` maps a monotonic instant to the wall clock
with the offset at the moment of publication, so a message keeps the instant it
describes (the receipt of the epoch, the input that tripped the supervisor). A
time that is already wall-clock passes unchanged: Linux's monotonic clock counts
seconds since boot (below 1e9 s, 31 years of uptime), the wall clock has been
above 1e9 s since 2001, so the domain of a time is never ambiguous.
"""

from __future__ import annotations

import time
from typing import Final

__all__ = ["WALL_CLOCK_MIN_S", "monotonic", "to_wall", "wall"]

WALL_CLOCK_MIN_S: Final = 1e9
"""Times at or above this are wall-clock (UNIX seconds), below it monotonic."""

monotonic = time.monotonic
wall = time.time


def to_wall(t_s: float) -> float:
    """A monotonic instant as UNIX seconds (a wall-clock time is returned as is)."""
    if t_s >= WALL_CLOCK_MIN_S:
        return t_s
    return t_s + (time.time() - time.monotonic())
