"""Per-service counters, message rates and rate-limited error logging.

Every service owns one :class:`Diagnostics`; the runtime publishes its snapshot
once a second on ``diag/<service>``. Decode errors are counted per stream and
logged at most once per ``log_interval_s`` per stream (with the count since the
last line), so a babbling device cannot flood the log.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field

from rowpilot.protocol import messages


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


class Diagnostics:
    def __init__(self, service: str, started: float, *, log_interval_s: float = 5.0) -> None:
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

    def snapshot(self, now: float) -> messages.Diagnostics:
        return messages.Diagnostics(
            stamp=now,
            service=self.service,
            uptime_s=max(0.0, now - self.started),
            status=self.status,
            rates_hz={k: round(m.rate(now), 3) for k, m in self._rates.items()},
            drops=dict(self.drops),
            decode_errors=dict(self.decode_errors),
            counters=dict(self.counters),
        )
