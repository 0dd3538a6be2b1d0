"""Per-service counters, message rates and rate-limited error logging.

Every service owns one :class:`Diagnostics`; the runtime publishes its snapshot
once a second on ``diag/<service>``. Decode errors are counted per stream and
logged at most once per ``log_interval_s`` per stream (with the count since the
last line), so a babbling device cannot flood the log.

The snapshot also carries what the bus dropped at its edge, where no service
code sees it (``counters``: ``flood_dropped``, ``oversize_dropped``,
``inbox_bytes_dropped``, in total and per stream, runtime/bus.py), and once a
burst was dropped it hands freed memory back to the system (:class:`MemoryTrim`).
"""

from __future__ import annotations

import collections
import ctypes
import ctypes.util
import logging
import time
from dataclasses import dataclass, field
from typing import Callable

from rowpilot.protocol import messages
from rowpilot.services.runtime.bus import edge_counters


@dataclass
class _RateMeter:
    """Messages per second over a sliding window (times passed in)."""

    window_s: float = 2.0
    stamps: collections.deque[float] = field(default_factory=collections.deque)

    def tick(self, now: float) -> None:
        self.stamps.append(now)
        self._trim(now)

    def rate(self, now: float) -> float:
        self._trim(now)
        return len(self.stamps) / self.window_s

    def _trim(self, now: float) -> None:
        cutoff = now - self.window_s
        while self.stamps and self.stamps[0] < cutoff:
            self.stamps.popleft()


class MemoryTrim:
    """Gives freed heap back to the system after a burst: glibc's
    ``malloc_trim(0)`` (a no-op where there is none, e.g. musl or macOS).

    Python returns its own small-object arenas once empty, but payloads are
    malloc'd, and so are Zenoh's reassembly buffers: after a burst of big
    samples glibc keeps the freed heap (its mmap threshold has grown to their
    size), so the process's RSS stays up. A trim costs a few milliseconds on a
    heap of some hundred MiB; it is called at most once per ``min_interval_s``.
    """

    def __init__(self, min_interval_s: float = 1.0) -> None:
        self.min_interval_s = min_interval_s
        self.trims = 0
        self.last_ms = 0.0
        self._last: float | None = None
        self._trim: Callable[[int], int] | None = _load_malloc_trim()

    @property
    def available(self) -> bool:
        return self._trim is not None

    def __call__(self, now: float) -> bool:
        """Trim now unless one ran less than ``min_interval_s`` ago; whether it did."""
        if self._trim is None or (self._last is not None and now - self._last < self.min_interval_s):
            return False
        self._last = now
        start = time.perf_counter()
        self._trim(0)
        self.last_ms = (time.perf_counter() - start) * 1000.0
        self.trims += 1
        return True


def _load_malloc_trim() -> Callable[[int], int] | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


# What the edge dropped that makes a burst (runtime/bus.py edge_counters).
_BURST_COUNTERS = ("flood_dropped", "oversize_dropped", "inbox_bytes_dropped")


class Diagnostics:
    def __init__(self, service: str, started: float, *, log_interval_s: float = 5.0,
                 trim: MemoryTrim | None = None) -> None:
        self.service = service
        self.started = started
        self.status = "ok"
        self.counters: collections.Counter[str] = collections.Counter()
        self.decode_errors: collections.Counter[str] = collections.Counter()
        self.drops: dict[str, int] = {}
        self._rates: dict[str, _RateMeter] = {}
        self._log_interval_s = log_interval_s
        self._last_logged: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()
        self.trim = trim if trim is not None else MemoryTrim()
        self._burst_seen = 0

    def tick(self, stream: str, now: float) -> None:
        """One message seen on ``stream`` (received or published)."""
        meter = self._rates.get(stream)
        if meter is None:
            meter = self._rates[stream] = _RateMeter()
        meter.tick(now)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def set_drops(self, stream: str, dropped: int) -> None:
        self.drops[stream] = dropped

    def decode_error(self, stream: str, err: Exception, now: float, logger: logging.Logger) -> None:
        """Count a bad input on ``stream`` and log it, rate-limited."""
        self.decode_errors[stream] += 1
        last = self._last_logged.get(stream)
        if last is None or now - last >= self._log_interval_s:
            extra = self._suppressed.pop(stream, 0)
            more = f" (+{extra} more since last report)" if extra else ""
            logger.warning("dropped bad input on %s: %s%s", stream, err, more)
            self._last_logged[stream] = now
        else:
            self._suppressed[stream] += 1

    def rate(self, stream: str, now: float) -> float:
        meter = self._rates.get(stream)
        return meter.rate(now) if meter else 0.0

    def after_burst(self, edge: dict[str, int], now: float) -> None:
        """The once-a-second hook (from :meth:`snapshot`): when the edge dropped
        something since the last call, a burst went by: return its memory."""
        burst = sum(edge.get(name, 0) for name in _BURST_COUNTERS)
        if burst > self._burst_seen:
            self._burst_seen = burst
            if self.trim(now):
                self.counters["memory_trims"] += 1

    def snapshot(self, now: float) -> messages.Diagnostics:
        """Called once a second by the runtime: the message, with the edge's drops
        among the counters (memory is trimmed after a burst, :meth:`after_burst`)."""
        edge = edge_counters()
        self.after_burst(edge, now)
        return messages.Diagnostics(
            stamp=now,
            service=self.service,
            uptime_s=max(0.0, now - self.started),
            status=self.status,
            rates_hz={k: round(m.rate(now), 3) for k, m in self._rates.items()},
            drops=dict(self.drops),
            decode_errors=dict(self.decode_errors),
            counters={**self.counters, **edge},
        )
