"""The one periodic scheduler: drift-free deadlines, missed ticks skipped and counted.

Every periodic loop of rowpilot (the bridges' transmit loop, the steering
service's 50 Hz command, the supervisor's deadline checks and mode refresh, the
simulator's periodic publications) runs on :class:`Schedule`, so they all share
one catch-up rule: a loop that stalled for more than a period does not send a
burst of the ticks it missed (a device needs the latest frame, not a backlog,
and a burst would hide the stall); it skips to the next grid point and counts
what it skipped.

:class:`Schedule` is pure (the time is passed in); :func:`ticks` is its asyncio
driver on the event loop's monotonic clock.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable

__all__ = ["Schedule", "ticks"]


class Schedule:
    """Deadlines ``start + k * period`` (k = 1, 2, ...), in one monotonic time base.

    After the tick for the current deadline ran at ``now``, :meth:`advance` moves to
    the next grid point after ``now``; grid points already past are skipped and
    added to :attr:`skipped`.
    """

    def __init__(self, period_s: float, start: float) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be positive and finite, got {period_s!r}")
        self.period_s = period_s
        self.start = start
        self._k = 1
        self.skipped = 0

    @property
    def deadline(self) -> float:
        return self.start + self._k * self.period_s

    def advance(self, now: float) -> int:
        """The tick for the current deadline ran at ``now``; returns the ticks skipped."""
        self._k += 1
        behind = math.ceil((now - self.deadline) / self.period_s)
        if behind > 0:
            self._k += behind
            self.skipped += behind
            return behind
        return 0


async def ticks(period_s: float, on_skip: Callable[[int], None] | None = None) -> AsyncIterator[Schedule]:
    """Yield once per period on the event loop's clock (``loop.time()``, monotonic).

    The caller reads its own clock for the tick's ``now``; ``on_skip(n)`` is told
    when ``n`` ticks were skipped after a stall.
    """
    loop = asyncio.get_running_loop()
    schedule = Schedule(period_s, loop.time())
    while True:
        await asyncio.sleep(max(0.0, schedule.deadline - loop.time()))
        yield schedule
        skipped = schedule.advance(loop.time())
        if skipped and on_skip is not None:
            on_skip(skipped)
