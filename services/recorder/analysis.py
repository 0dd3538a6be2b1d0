"""Figures of one run, computed from its decoded messages (pure: no I/O, no clock).

The input is what a recording holds, in recording order: ``(key, message)`` pairs
with the message decoded into its ``protocol.messages`` type. The same functions
serve the report (``rowpilot report``, from an MCAP file) and the demo (from live
samples), so the two print the same per-row table by construction.

What is computed, and why this way:

- Per-row lateral error (docs/paper-orchard-navigation.md: "the report breaks the errors
  down per row ... with max, min, mean and standard deviation of the signed
  lateral error"). The error is the navigator's own ``nav/state`` ``xte_m``; rows
  are as the navigator numbered them (``NavState.row`` on segments whose
  ``segment_kind`` is ``"row"``). Headland turns are not rows and are left out.
  Samples with ``ready`` false (not tracking) or ``done`` true (mission over)
  are left out too: their ``xte_m`` is not a tracking error. The standard
  deviation is the population one (ddof = 0) of the samples of the row.
- The track (``gnss/fix`` east/north; ``sim/truth`` as well when simulated) and
  the distance travelled along it, for lateral error over distance.
- Steering: commanded (``steer/command`` ``target_angle_deg``) against measured
  (``steer/status`` ``wheel_angle_deg``).
- Timeline: supervisor mode changes, the ECU's reported mode changes, alarm
  activations and clearances, navigator events.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import msgspec
import numpy as np

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import InvalidKeyError
from rowpilot.protocol.keys import ParsedKey, Signal, parse_key

DIAG_DOMAIN = "diag"
ROW_SEGMENT_KIND = "row"

Record = tuple[str, msgspec.Struct]


# -- typing the records ------------------------------------------------------------------


def message_type_for_key(key: str) -> type[msgspec.Struct] | None:
    """The message type published on ``key``, or None when rowpilot does not type it.

    Known signals come from ``protocol.messages.SIGNAL_TYPES``; ``diag/<service>``
    carries :class:`~protocol.messages.Diagnostics`.
    """
    parsed = _parse(key)
    if parsed is None:
        return None
    signal = parsed.known
    if signal is not None:
        return m.SIGNAL_TYPES.get(signal)
    if parsed.domain == DIAG_DOMAIN:
        return m.Diagnostics
    return None


def decode_record(key: str, payload: bytes) -> msgspec.Struct | None:
    """Decode one recorded payload; None for keys rowpilot does not type.

    Raises :class:`~protocol.errors.MessageDecodeError` for a bad payload.
    """
    msg_type = message_type_for_key(key)
    return None if msg_type is None else m.decode(payload, msg_type, key)


def _parse(key: str) -> ParsedKey | None:
    try:
        return parse_key(key)
    except InvalidKeyError:
        return None


# -- per-row lateral error -----------------------------------------------------------------


@dataclass(frozen=True)
class RowStats:
    """Signed lateral error statistics of one row (``row`` None: all rows together)."""

    row: int | None
    n: int
    max_xte_m: float
    min_xte_m: float
    mean_xte_m: float
    std_xte_m: float
    max_abs_xte_m: float
    mean_abs_xte_m: float
    rms_xte_m: float

    @classmethod
    def of(cls, row: int | None, xte_m: Sequence[float]) -> "RowStats":
        if len(xte_m) == 0:
            raise ValueError("no lateral error samples")
        a = np.asarray(xte_m, dtype=float)
        absolute = np.abs(a)
        return cls(
            row=row,
            n=int(a.size),
            max_xte_m=float(a.max()),
            min_xte_m=float(a.min()),
            mean_xte_m=float(a.mean()),
            std_xte_m=float(a.std()),  # population std (ddof = 0), see module docstring
            max_abs_xte_m=float(absolute.max()),
            mean_abs_xte_m=float(absolute.mean()),
            rms_xte_m=float(math.sqrt(float(np.mean(a * a)))),
        )

    def as_dict(self) -> dict[str, float | int | None]:
        return dataclasses.asdict(self)


_TABLE_COLUMNS = (
    ("n", "n", "{:d}"),
    ("max_xte_m", "max (m)", "{:+.3f}"),
    ("min_xte_m", "min (m)", "{:+.3f}"),
    ("mean_xte_m", "mean (m)", "{:+.3f}"),
    ("std_xte_m", "std (m)", "{:.3f}"),
    ("max_abs_xte_m", "max abs (m)", "{:.3f}"),
    ("mean_abs_xte_m", "mean abs (m)", "{:.3f}"),
    ("rms_xte_m", "rms (m)", "{:.3f}"),
)


@dataclass(frozen=True)
class RowTable:
    """The per-row table, rows in the order the vehicle drove them, and all rows together."""

    rows: tuple[RowStats, ...]
    overall: RowStats | None

    @classmethod
    def from_samples(cls, samples: dict[int, Sequence[float]]) -> "RowTable":
        """``samples``: row number -> its xte values (dict order = driving order)."""
        rows = tuple(RowStats.of(row, xte) for row, xte in samples.items() if len(xte) > 0)
        every = [x for xte in samples.values() for x in xte]
        return cls(rows=rows, overall=RowStats.of(None, every) if every else None)

    def as_dict(self) -> dict[str, object]:
        return {"rows": [r.as_dict() for r in self.rows],
                "overall": self.overall.as_dict() if self.overall else None}

    def markdown(self) -> str:
        """A Markdown table (values in metres, 3 decimals: millimetres)."""
        head = "| row | " + " | ".join(title for _f, title, _fmt in _TABLE_COLUMNS) + " |"
        rule = "| --- | " + " | ".join("---:" for _ in _TABLE_COLUMNS) + " |"
        lines = [head, rule]
        for stats in self.rows + ((self.overall,) if self.overall else ()):
            label = "all" if stats.row is None else str(stats.row)
            cells = [fmt.format(getattr(stats, name)) for name, _t, fmt in _TABLE_COLUMNS]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def row_table(records: Iterable[Record], *, vehicle: str | None = None) -> RowTable:
    """The per-row lateral error table of a run (see the module docstring)."""
    return analyse(records, vehicle=vehicle).table


def counts_for_row(state: m.NavState) -> bool:
    """Whether a nav/state sample is a row-tracking lateral error (module docstring)."""
    return (state.segment_kind == ROW_SEGMENT_KIND and state.row is not None
            and state.ready and not state.done)


# -- the whole run ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class XtePoint:
    stamp_s: float
    distance_m: float  # travelled along the GNSS track when the sample was published
    xte_m: float
    row: int | None
    on_row: bool  # counted in the row table


@dataclass(frozen=True, slots=True)
class TimedValue:
    stamp_s: float
    value: float


@dataclass(frozen=True, slots=True)
class ModeChange:
    stamp_s: float
    mode: m.Mode
    reason: str = ""


@dataclass(frozen=True, slots=True)
class AlarmChange:
    stamp_s: float
    code: str
    severity: m.Severity
    active: bool
    message: str = ""


@dataclass(frozen=True, slots=True)
class EventMark:
    stamp_s: float
    kind: m.NavEventKind
    row: int | None
    detail: str = ""


@dataclass(frozen=True)
class RunAnalysis:
    """Everything the report draws. Times are message ``stamp`` values (UNIX s)."""

    table: RowTable
    mission_complete: bool
    xte: tuple[XtePoint, ...]
    track_en: tuple[tuple[float, float], ...]
    truth_en: tuple[tuple[float, float], ...]
    plan: m.NavPlan | None
    steer_command_deg: tuple[TimedValue, ...]
    steer_measured_deg: tuple[TimedValue, ...]
    modes: tuple[ModeChange, ...]
    ecu_modes: tuple[ModeChange, ...]
    alarms: tuple[AlarmChange, ...]
    events: tuple[EventMark, ...]
    distance_m: float
    counts: dict[str, int]  # messages per "<domain>/<signal>"
    first_stamp_s: float | None
    last_stamp_s: float | None


class RunAccumulator:
    """Folds records one at a time (the demo feeds it live; the report from a file)."""

    def __init__(self, *, vehicle: str | None = None) -> None:
        self._vehicle = vehicle
        self._row_xte: dict[int, list[float]] = {}
        self._xte: list[XtePoint] = []
        self._track: list[tuple[float, float]] = []
        self._truth: list[tuple[float, float]] = []
        self._odometer_m = 0.0
        self._plan: m.NavPlan | None = None
        self._cmd: list[TimedValue] = []
        self._meas: list[TimedValue] = []
        self._modes: list[ModeChange] = []
        self._ecu_modes: list[ModeChange] = []
        self._alarms: list[AlarmChange] = []
        self._alarm_active: dict[str, bool] = {}
        self._events: list[EventMark] = []
        self._complete = False
        self._counts: collections.Counter[str] = collections.Counter()
        self._first: float | None = None
        self._last: float | None = None

    def add(self, key: str, msg: msgspec.Struct) -> None:
        parsed = _parse(key)
        if parsed is None or (self._vehicle is not None and parsed.vehicle != self._vehicle):
            return
        self._counts[f"{parsed.domain}/{parsed.signal}"] += 1
        stamp = getattr(msg, "stamp", None)
        if isinstance(stamp, (float, int)):
            self._first = stamp if self._first is None else min(self._first, stamp)
            self._last = stamp if self._last is None else max(self._last, stamp)
        self._dispatch(parsed.known, msg)

    def _dispatch(self, signal: Signal | None, msg: msgspec.Struct) -> None:
        match signal:
            case Signal.NAV_STATE if isinstance(msg, m.NavState):
                self._nav_state(msg)
            case Signal.NAV_EVENTS if isinstance(msg, m.NavEvent):
                self._nav_event(msg)
            case Signal.NAV_PLAN if isinstance(msg, m.NavPlan):
                self._plan = msg  # the latest plan is the one driven
            case Signal.GNSS_FIX if isinstance(msg, m.GnssFix):
                self._fix(msg)
            case Signal.SIM_TRUTH if isinstance(msg, m.SimTruth):
                self._truth.append((msg.east_m, msg.north_m))
            case Signal.STEER_COMMAND if isinstance(msg, m.SteerCommand):
                self._cmd.append(TimedValue(msg.stamp, msg.target_angle_deg))
            case Signal.STEER_STATUS if isinstance(msg, m.SteerStatus):
                self._steer_status(msg)
            case Signal.SUPERVISOR_MODE if isinstance(msg, m.SupervisorMode):
                _append_change(self._modes, ModeChange(msg.stamp, msg.mode, msg.reason))
            case Signal.SUPERVISOR_ALARM if isinstance(msg, m.SupervisorAlarm):
                self._alarm(msg)
            case _:
                pass

    def _nav_state(self, state: m.NavState) -> None:
        on_row = counts_for_row(state)
        if on_row:
            assert state.row is not None  # counts_for_row checked it
            self._row_xte.setdefault(state.row, []).append(state.xte_m)
        self._xte.append(XtePoint(state.stamp, self._odometer_m, state.xte_m, state.row, on_row))
        self._complete = self._complete or state.done

    def _nav_event(self, event: m.NavEvent) -> None:
        self._events.append(EventMark(event.stamp, event.kind, event.row, event.detail))
        self._complete = self._complete or event.kind is m.NavEventKind.MISSION_COMPLETE

    def _fix(self, fix: m.GnssFix) -> None:
        if fix.east_m is None or fix.north_m is None:
            return  # no local frame yet (origin unknown)
        point = (fix.east_m, fix.north_m)
        if self._track:
            last = self._track[-1]
            self._odometer_m += math.hypot(point[0] - last[0], point[1] - last[1])
        self._track.append(point)

    def _steer_status(self, status: m.SteerStatus) -> None:
        if status.wheel_angle_deg is not None:
            self._meas.append(TimedValue(status.stamp, status.wheel_angle_deg))
        _append_change(self._ecu_modes, ModeChange(status.stamp, status.mode))

    def _alarm(self, alarm: m.SupervisorAlarm) -> None:
        if self._alarm_active.get(alarm.code) == alarm.active:
            return  # alarms are republished; only changes go on the timeline
        self._alarm_active[alarm.code] = alarm.active
        self._alarms.append(AlarmChange(alarm.stamp, alarm.code, alarm.severity, alarm.active, alarm.message))

    def result(self) -> RunAnalysis:
        return RunAnalysis(
            table=RowTable.from_samples(self._row_xte),
            mission_complete=self._complete,
            xte=tuple(self._xte),
            track_en=tuple(self._track),
            truth_en=tuple(self._truth),
            plan=self._plan,
            steer_command_deg=tuple(self._cmd),
            steer_measured_deg=tuple(self._meas),
            modes=tuple(self._modes),
            ecu_modes=tuple(self._ecu_modes),
            alarms=tuple(self._alarms),
            events=tuple(self._events),
            distance_m=self._odometer_m,
            counts=dict(self._counts),
            first_stamp_s=self._first,
            last_stamp_s=self._last,
        )


def _append_change(changes: list[ModeChange], change: ModeChange) -> None:
    # supervisor/mode is republished at >= 20 Hz and steer/status at 50 Hz: keep changes.
    if not changes or changes[-1].mode is not change.mode:
        changes.append(change)


def analyse(records: Iterable[Record], *, vehicle: str | None = None) -> RunAnalysis:
    """Fold ``(key, message)`` pairs (recording order) into a :class:`RunAnalysis`.

    ``vehicle``: only keys of that vehicle (default: every key given).
    """
    acc = RunAccumulator(vehicle=vehicle)
    for key, msg in records:
        acc.add(key, msg)
    return acc.result()
