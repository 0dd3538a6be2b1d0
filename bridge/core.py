"""The steering bridges' link logic (``rowpilot bridge-can``, ``rowpilot bridge-serial``).

What to send is decided in :mod:`rowpilot.protocol.steering_gate` (the grant, the
command, the frames; shared with the lockstep simulator). Here: what only a bridge
on a real link needs: the controller's echo lag, CAN error frames -> bus
condition, a held alarm text, the transmit period statistics and the reconnect
backoff. Pure: no I/O, every call takes the time it needs. The transmit schedule
is :class:`rowpilot.services.runtime.schedule.Schedule`.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass
from typing import Final

from rowpilot.services.runtime.stats import percentile

__all__ = [
    "Backoff",
    "BusCondition",
    "HeldAlarm",
    "PeriodMeter",
    "PeriodStats",
    "classify_error_frame",
    "echo_lag",
]


def echo_lag(sent_seq: int, echo_seq: int) -> int:
    """Host frames sent since the one the controller last accepted (mod 256)."""
    return (sent_seq - echo_seq) % 256


# -- CAN bus condition ----------------------------------------------------------------------

# linux/can/error.h (SocketCAN error frames; python-can passes the class bits in
# arbitration_id and the details in data).
_CAN_ERR_TX_TIMEOUT: Final = 0x001
_CAN_ERR_LOSTARB: Final = 0x002
_CAN_ERR_CRTL: Final = 0x004
_CAN_ERR_PROT: Final = 0x008
_CAN_ERR_TRX: Final = 0x010
_CAN_ERR_ACK: Final = 0x020
_CAN_ERR_BUSOFF: Final = 0x040
_CAN_ERR_BUSERROR: Final = 0x080
_CAN_ERR_RESTARTED: Final = 0x100
_CAN_ERR_CRTL_WARNING: Final = 0x04 | 0x08  # RX_WARNING | TX_WARNING (data[1])
_CAN_ERR_CRTL_PASSIVE: Final = 0x10 | 0x20  # RX_PASSIVE | TX_PASSIVE (data[1])


class BusCondition(enum.Enum):
    """What a CAN error frame says about the controller (worst first)."""

    BUS_OFF = "bus_off"  # the controller has left the bus: nothing is sent
    PASSIVE = "error_passive"
    WARNING = "error_warning"
    ERROR = "bus_error"  # protocol / ACK / transceiver / tx-timeout errors
    RESTARTED = "restarted"  # back from bus-off
    LOST_ARBITRATION = "lost_arbitration"


def classify_error_frame(arbitration_id: int, data: bytes) -> BusCondition:
    """The worst condition a SocketCAN-style error frame reports."""
    klass = arbitration_id
    controller = data[1] if len(data) > 1 else 0
    if klass & _CAN_ERR_BUSOFF:
        return BusCondition.BUS_OFF
    if klass & _CAN_ERR_CRTL and controller & _CAN_ERR_CRTL_PASSIVE:
        return BusCondition.PASSIVE
    if klass & _CAN_ERR_CRTL and controller & _CAN_ERR_CRTL_WARNING:
        return BusCondition.WARNING
    if klass & (_CAN_ERR_PROT | _CAN_ERR_ACK | _CAN_ERR_TRX | _CAN_ERR_TX_TIMEOUT
                | _CAN_ERR_BUSERROR | _CAN_ERR_CRTL):
        return BusCondition.ERROR
    if klass & _CAN_ERR_RESTARTED:
        return BusCondition.RESTARTED
    if klass & _CAN_ERR_LOSTARB:
        return BusCondition.LOST_ARBITRATION
    return BusCondition.ERROR


class HeldAlarm:
    """An alarm text that stays up ``hold_s`` after it was last raised (so a burst of
    error frames shows on every ``steer/status`` for a while, then clears)."""

    def __init__(self, hold_s: float = 1.0) -> None:
        self.hold_s = hold_s
        self._text = ""
        self._until = -math.inf

    def raise_(self, text: str, now: float) -> None:
        self._text = text
        self._until = now + self.hold_s

    def clear(self) -> None:
        self._text = ""
        self._until = -math.inf

    def text(self, now: float) -> str:
        return self._text if now < self._until else ""


@dataclass(frozen=True)
class PeriodStats:
    """Transmit periods over the recent window, milliseconds (NaN when too few)."""

    n: int
    p50_ms: float
    p99_ms: float
    p1_ms: float
    max_ms: float
    min_ms: float


class PeriodMeter:
    """Intervals between consecutive marks (the transmit loop's periods), bounded."""

    def __init__(self, capacity: int = 3000) -> None:
        self._periods: collections.deque[float] = collections.deque(maxlen=capacity)
        self._last: float | None = None

    def mark(self, t: float) -> None:
        if self._last is not None:
            self._periods.append(t - self._last)
        self._last = t

    def restart(self) -> None:
        """Forget the last mark (the loop was stopped: the gap is not a period)."""
        self._last = None

    def stats(self) -> PeriodStats:
        data = sorted(p * 1000.0 for p in self._periods)
        if not data:
            return PeriodStats(0, math.nan, math.nan, math.nan, math.nan, math.nan)
        return PeriodStats(len(data), percentile(data, 50), percentile(data, 99), percentile(data, 1),
                           data[-1], data[0])


class Backoff:
    """Reconnect delays: ``initial_s``, doubling up to ``max_s``; reset on success."""

    def __init__(self, initial_s: float, max_s: float) -> None:
        if not 0.0 < initial_s <= max_s:
            raise ValueError("need 0 < initial_s <= max_s")
        self.initial_s = initial_s
        self.max_s = max_s
        self._next = initial_s

    def next_delay(self) -> float:
        delay = self._next
        self._next = min(self._next * 2.0, self.max_s)
        return delay

    def reset(self) -> None:
        self._next = self.initial_s
