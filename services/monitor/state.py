"""The monitor's model of a vehicle, updated from decoded messages. Pure.

A :class:`VehicleSnapshot` holds the newest value of every stream the dashboard
shows (mode and why, alarms, GNSS quality, heading, cross-track error and its
trend, steering, service health, message rates, plan and track). A
:class:`Fleet` routes samples from ``rowpilot/**`` to one snapshot per vehicle.

Nothing here reads a clock: every update is given ``now`` (UNIX seconds, the
receipt time stamped by the bus callback), and every age is measured from
receipt by this process, never from the vehicle's own stamps (its clock may be
off from the laptop's; docs/design.md key space: ``stamp`` is when the data was
taken). The one exception is :attr:`VehicleSnapshot.lag_s`, which compares the
vehicle's stamp with the receipt time and says so.

Reachability ("says clearly when the vehicle is unreachable"): every
service publishes ``diag/<service>`` once a second (docs/architecture.md), so a
vehicle whose services run always sends something; silence longer than
``reachable_timeout_s`` means the link or the vehicle is gone.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Any, Final

import msgspec

from rowpilot.services.runtime.clock import to_wall
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import InvalidKeyError, MessageDecodeError
from rowpilot.protocol.keys import ParsedKey, Signal, parse_key

HEALTH_DOMAIN: Final = "health"
DIAG_DOMAIN: Final = "diag"


@dataclass(frozen=True)
class MonitorParams:
    """How much the monitor remembers and when it calls something stale."""

    # Three diag periods (1 s each): one lost diag message is not an outage.
    reachable_timeout_s: float = 3.0
    # A stream older than this is drawn as stale (10 Hz GNSS: 10 periods).
    stale_after_s: float = 1.0
    # xte trend: one value per interval, the last N (60 x 0.1 s = 6 s of history).
    xte_trend_len: int = 60
    xte_trend_interval_s: float = 0.1
    # Track: a new point only after the vehicle moved this far (decimation), last N.
    track_len: int = 500
    track_step_m: float = 0.5
    # Message rates over a sliding window.
    rate_window_s: float = 2.0
    # Supervisor / navigator events kept for display.
    events_len: int = 6
    # --once: tokens must have stopped changing this long before the list is "complete".
    settle_s: float = 0.3
    # --once: collect at least this long so rates mean something.
    min_window_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("reachable_timeout_s", "stale_after_s", "xte_trend_interval_s", "track_step_m",
                     "rate_window_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"MonitorParams.{name} must be > 0")
        for name in ("xte_trend_len", "track_len", "events_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"MonitorParams.{name} must be >= 1")


@dataclass(frozen=True)
class AlarmView:
    """One alarm as the supervisor last announced it (supervisor/alarm)."""

    code: str
    severity: str
    message: str
    active: bool
    latched: bool
    first_seen: float  # receipt time of the first announcement of this code

    @property
    def state(self) -> str:
        """ACTIVE while the cause holds; LATCHED once it cleared but has not been
        acknowledged (docs/design.md: auto only after a new engage request)."""
        if self.active:
            return "ACTIVE"
        return "LATCHED" if self.latched else "CLEARED"


@dataclass(frozen=True)
class EventView:
    received: float
    source: str  # "supervisor" or "nav"
    text: str


@dataclass(frozen=True)
class ServiceView:
    """One service: its liveliness token and its last diagnostics."""

    name: str
    alive: bool
    changed: float | None  # receipt time of the last token change
    diag: m.Diagnostics | None
    diag_age_s: float | None


@dataclass
class _RateMeter:
    """Arrivals per second over a sliding window (times passed in)."""

    window_s: float
    first: float
    last: float = 0.0
    stamps: collections.deque[float] = field(default_factory=collections.deque)

    def tick(self, now: float) -> None:
        self.stamps.append(now)
        self.last = max(self.last, now)
        self._trim(now)

    def rate(self, now: float) -> float:
        self._trim(now)
        n = len(self.stamps)
        observed = now - self.first
        if observed >= self.window_s:
            return n / self.window_s
        # Shorter than a window so far (--once): the mean interval of what we saw.
        if n >= 2 and observed > 0.0:
            return (n - 1) / observed
        return 0.0

    def _trim(self, now: float) -> None:
        cutoff = now - self.window_s
        while self.stamps and self.stamps[0] <= cutoff:
            self.stamps.popleft()


@dataclass
class _Latest:
    """The newest message of one stream and when it was received."""

    msg: Any
    received: float


@dataclass
class _ServiceRecord:
    alive: bool = False
    changed: float | None = None
    diag: m.Diagnostics | None = None
    diag_received: float | None = None


class VehicleSnapshot:
    """Everything the monitor knows about one vehicle.

    Update with :meth:`apply` (a decoded message), :meth:`apply_diag`,
    :meth:`apply_liveliness`, :meth:`count` (one arrival, for rates) and
    :meth:`decode_error`; read with the properties and :meth:`to_json`.
    """

    def __init__(self, vehicle: str, params: MonitorParams, started: float) -> None:
        self.vehicle = vehicle
        self.params = params
        self.started = started
        self.clock = started  # the latest time passed in
        self.first_seen: float | None = None
        self.last_data: float | None = None  # receipt of the newest sample or token change
        self._latest: dict[Signal, _Latest] = {}
        self.alarms: dict[str, AlarmView] = {}
        self.events: collections.deque[EventView] = collections.deque(maxlen=params.events_len)
        self.xte_trend: collections.deque[float] = collections.deque(maxlen=params.xte_trend_len)
        self._xte_trend_at: float | None = None
        self.track: collections.deque[tuple[float, float]] = collections.deque(maxlen=params.track_len)
        self._services: dict[str, _ServiceRecord] = {}
        self._services_changed: float | None = None
        self._rates: dict[str, _RateMeter] = {}
        self.decode_errors: collections.Counter[str] = collections.Counter()

    # -- updates ---------------------------------------------------------------------

    def _touch(self, now: float) -> None:
        self.clock = max(self.clock, now)
        if self.first_seen is None:
            self.first_seen = now
        self.last_data = now if self.last_data is None else max(self.last_data, now)

    def count(self, path: str, now: float) -> None:
        """One sample arrived on ``<domain>/<signal>`` (decoded or not: rates count
        what the link delivered, the display keeps only the newest)."""
        self._touch(now)
        meter = self._rates.get(path)
        if meter is None:
            meter = self._rates[path] = _RateMeter(self.params.rate_window_s, now)
        meter.tick(now)

    def decode_error(self, path: str, now: float) -> None:
        self._touch(now)
        self.decode_errors[path] += 1

    def apply(self, signal: Signal, msg: msgspec.Struct, now: float) -> None:
        """A decoded message of ``signal`` received at ``now``."""
        self._touch(now)
        if signal is Signal.SUPERVISOR_ALARM:
            assert isinstance(msg, m.SupervisorAlarm)
            self._apply_alarm(msg, now)
        elif signal is Signal.SUPERVISOR_EVENTS:
            assert isinstance(msg, m.SupervisorEvent)
            self.events.append(EventView(now, "supervisor", _event_text(msg)))
        elif signal is Signal.NAV_EVENTS:
            assert isinstance(msg, m.NavEvent)
            self.events.append(EventView(now, "nav", _nav_event_text(msg)))
        else:
            previous = self._latest.get(signal)
            if previous is not None and previous.received > now:
                return  # an older sample processed late never replaces a newer one
            self._latest[signal] = _Latest(msg, now)
            if signal is Signal.NAV_STATE:
                assert isinstance(msg, m.NavState)
                self._add_xte(msg.xte_m, now)
            elif signal is Signal.GNSS_FIX:
                assert isinstance(msg, m.GnssFix)
                self._add_track(msg)

    def _apply_alarm(self, alarm: m.SupervisorAlarm, now: float) -> None:
        # The supervisor announces every change; an alarm that is neither active
        # nor latched is gone (services/supervisor/core.py, _announce).
        if not alarm.active and not alarm.latched:
            self.alarms.pop(alarm.code, None)
            return
        previous = self.alarms.get(alarm.code)
        first = previous.first_seen if previous is not None else now
        self.alarms[alarm.code] = AlarmView(alarm.code, alarm.severity.value, alarm.message,
                                            alarm.active, alarm.latched, first)

    def _add_xte(self, xte_m: float, now: float) -> None:
        # One value per interval whatever the nav/state rate, so the trend spans a
        # fixed time (and a backlog of samples cannot flood it).
        if self._xte_trend_at is not None and now - self._xte_trend_at < self.params.xte_trend_interval_s:
            if self.xte_trend:
                self.xte_trend[-1] = xte_m
            return
        self._xte_trend_at = now
        self.xte_trend.append(xte_m)

    def _add_track(self, fix: m.GnssFix) -> None:
        if fix.east_m is None or fix.north_m is None:
            return
        point = (fix.east_m, fix.north_m)
        if self.track:
            last = self.track[-1]
            if math.hypot(point[0] - last[0], point[1] - last[1]) < self.params.track_step_m:
                return
        self.track.append(point)

    def apply_diag(self, service: str, diag: m.Diagnostics, now: float) -> None:
        self._touch(now)
        rec = self._services.setdefault(service, _ServiceRecord())
        rec.diag = diag
        rec.diag_received = now

    def apply_liveliness(self, service: str, alive: bool, now: float) -> None:
        """``health/<service>`` appeared (alive) or vanished."""
        self.clock = max(self.clock, now)
        if alive:
            self._touch(now)
        rec = self._services.setdefault(service, _ServiceRecord())
        if rec.alive != alive or rec.changed is None:
            self._services_changed = now
        rec.alive = alive
        rec.changed = now

    def advance(self, now: float) -> None:
        """Only time passed (a frame with nothing new)."""
        self.clock = max(self.clock, now)

    # -- reading ---------------------------------------------------------------------

    def latest(self, signal: Signal) -> Any | None:
        entry = self._latest.get(signal)
        return entry.msg if entry is not None else None

    def age_s(self, signal: Signal, now: float | None = None) -> float | None:
        """Seconds since ``signal`` was last received (None: never)."""
        entry = self._latest.get(signal)
        if entry is None:
            return None
        return max(0.0, self._now(now) - entry.received)

    def stale(self, signal: Signal, now: float | None = None) -> bool:
        age = self.age_s(signal, now)
        return age is None or age > self.params.stale_after_s

    def _now(self, now: float | None) -> float:
        return self.clock if now is None else now

    @property
    def mode(self) -> m.SupervisorMode | None:
        return self.latest(Signal.SUPERVISOR_MODE)

    @property
    def fix(self) -> m.GnssFix | None:
        return self.latest(Signal.GNSS_FIX)

    @property
    def nav(self) -> m.NavState | None:
        return self.latest(Signal.NAV_STATE)

    @property
    def plan(self) -> m.NavPlan | None:
        return self.latest(Signal.NAV_PLAN)

    @property
    def steer_status(self) -> m.SteerStatus | None:
        return self.latest(Signal.STEER_STATUS)

    @property
    def steer_command(self) -> m.SteerCommand | None:
        return self.latest(Signal.STEER_COMMAND)

    @property
    def steer_request(self) -> m.SteerRequest | None:
        return self.latest(Signal.NAV_STEER_REQUEST)

    def reachable(self, now: float | None = None) -> bool:
        """A sample or a live token arrived within ``reachable_timeout_s``."""
        if self.last_data is None:
            return False
        return self._now(now) - self.last_data <= self.params.reachable_timeout_s

    def silence_s(self, now: float | None = None) -> float | None:
        """Seconds since anything arrived from this vehicle (None: never)."""
        return None if self.last_data is None else max(0.0, self._now(now) - self.last_data)

    def lag_s(self, now: float | None = None) -> float | None:
        """Age of the newest supervisor/mode by the vehicle's own stamp: the link's
        delay plus the monitor's, if both clocks agree (same machine, or NTP)."""
        mode = self.mode
        return None if mode is None else to_wall(self._now(now)) - mode.stamp

    def heading(self, now: float | None = None) -> tuple[float, str] | None:
        """The heading to show: dual-antenna GNSS while fresh, else the compass,
        else whichever was seen last (docs/paper-wheeled-steering.md: the heading comes from
        gnss/heading or a compass)."""
        candidates = []
        for signal, source in ((Signal.GNSS_HEADING, "gnss"), (Signal.COMPASS_ATTITUDE, "compass")):
            entry = self._latest.get(signal)
            if entry is not None:
                candidates.append((entry, source))
        if not candidates:
            return None
        for entry, source in candidates:
            if self._now(now) - entry.received <= self.params.stale_after_s:
                return entry.msg.heading_deg, source
        entry, source = max(candidates, key=lambda c: c[0].received)
        return entry.msg.heading_deg, source

    def rate_hz(self, path: str, now: float | None = None) -> float:
        meter = self._rates.get(path)
        return meter.rate(self._now(now)) if meter is not None else 0.0

    def arrival_age_s(self, path: str, now: float | None = None) -> float | None:
        """Seconds since the last arrival on ``<domain>/<signal>`` (None: never)."""
        meter = self._rates.get(path)
        return None if meter is None else max(0.0, self._now(now) - meter.last)

    def rates_hz(self, now: float | None = None) -> dict[str, float]:
        """Per-key arrival rates seen by the monitor, ``<domain>/<signal>`` -> Hz."""
        return {path: self.rate_hz(path, now) for path in sorted(self._rates)}

    def services(self, now: float | None = None) -> list[ServiceView]:
        """Every service known from its token, its diagnostics or a SERVICE_LOST alarm."""
        names = set(self._services)
        for code in self.alarms:
            if code.startswith(_SERVICE_LOST_PREFIX):
                names.add(code[len(_SERVICE_LOST_PREFIX):])
        views = []
        for name in sorted(names):
            rec = self._services.get(name, _ServiceRecord())
            diag_age = None if rec.diag_received is None else max(0.0, self._now(now) - rec.diag_received)
            views.append(ServiceView(name, rec.alive, rec.changed, rec.diag, diag_age))
        return views

    def services_alive(self) -> dict[str, bool]:
        return {view.name: view.alive for view in self.services()}

    def complete(self, now: float | None = None) -> bool:
        """--once: enough seen for a useful snapshot (mode, a fix, nav state, the
        token list settled, and a minimal window for rates)."""
        t = self._now(now)
        if self.first_seen is None or t - self.first_seen < self.params.min_window_s:
            return False
        if self.mode is None or self.fix is None or self.nav is None:
            return False
        if self._services_changed is None:
            return False
        return t - self._services_changed >= self.params.settle_s

    def to_json(self, now: float | None = None) -> dict[str, Any]:
        """One snapshot as JSON-ready types (docs/monitor.md, "--once --json")."""
        t = self._now(now)
        mode, fix, nav = self.mode, self.fix, self.nav
        heading = self.heading(t)
        return {
            "vehicle": self.vehicle,
            "stamp": t,
            "reachable": self.reachable(t),
            "silence_s": _round(self.silence_s(t)),
            "lag_s": _round(self.lag_s(t)),
            "mode": mode.mode.value if mode is not None else None,
            "mode_reason": mode.reason if mode is not None else None,
            "grant_ttl_s": _round(mode.grant_until - mode.stamp) if mode and mode.grant_until else None,
            "mode_age_s": _round(self.age_s(Signal.SUPERVISOR_MODE, t)),
            "xte_m": nav.xte_m if nav is not None else None,
            "xte_trend_m": [round(v, 4) for v in self.xte_trend],
            "nav": _nav_json(nav, self.age_s(Signal.NAV_STATE, t)),
            "gnss_quality": fix.quality if fix is not None else None,
            "gnss_quality_name": quality_name(fix.quality) if fix is not None else None,
            "gnss_sats": fix.sats if fix is not None else None,
            "gnss_hdop": fix.hdop if fix is not None else None,
            "gnss_age_s": _round(self.age_s(Signal.GNSS_FIX, t)),
            "gnss_diff_age_s": fix.diff_age_s if fix is not None else None,
            "position": _position_json(fix),
            "heading_deg": heading[0] if heading else None,
            "heading_source": heading[1] if heading else None,
            "steer": self._steer_json(t),
            "alarms": {a.code: {"severity": a.severity, "message": a.message, "active": a.active,
                                "latched": a.latched} for a in self.alarms.values()},
            "services": self.services_alive(),
            "service_detail": {v.name: _service_json(v) for v in self.services(t)},
            "rates_hz": {k: round(v, 2) for k, v in self.rates_hz(t).items()},
            "plan": ({"mission_id": self.plan.mission_id, "segments": len(self.plan.segments)}
                     if self.plan is not None else None),
            "track_points": len(self.track),
            "decode_errors": dict(self.decode_errors),
        }

    def _steer_json(self, now: float) -> dict[str, Any]:
        status, command, request = self.steer_status, self.steer_command, self.steer_request
        return {
            "requested_angle_deg": request.angle_deg if request is not None else None,
            "commanded_angle_deg": command.target_angle_deg if command is not None else None,
            "measured_angle_deg": status.wheel_angle_deg if status is not None else None,
            "torque_mv": status.torque_mv if status is not None else None,
            "motor_current_a": status.motor_current_a if status is not None else None,
            "board_temp_c": status.board_temp_c if status is not None else None,
            "supply_v": status.supply_v if status is not None else None,
            "ecu_mode": status.mode.value if status is not None else None,
            "link_ok": status.link_ok if status is not None else None,
            "faults": list(status.faults) if status is not None else [],
            "status_age_s": _round(self.age_s(Signal.STEER_STATUS, now)),
        }


_SERVICE_LOST_PREFIX: Final = "SERVICE_LOST:"  # services/supervisor/core.py, service_lost_code


def quality_name(quality: int) -> str:
    """GGA fix quality as a word (NMEA 0183 field 6)."""
    try:
        return m.GgaFixQuality(quality).name
    except ValueError:
        return f"Q{quality}"


def _round(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(value, digits)


def _nav_json(nav: m.NavState | None, age_s: float | None) -> dict[str, Any] | None:
    if nav is None:
        return None
    return {"segment": nav.segment, "segment_kind": nav.segment_kind, "row": nav.row,
            "progress": nav.progress, "done": nav.done, "ready": nav.ready, "reason": nav.reason,
            "heading_error_deg": nav.heading_error_deg, "distance_to_turn_m": nav.distance_to_turn_m,
            "speed_mps": nav.speed_mps, "age_s": _round(age_s)}


def _position_json(fix: m.GnssFix | None) -> dict[str, float] | None:
    if fix is None:
        return None
    pos: dict[str, float] = {"lat_deg": fix.lat_deg, "lon_deg": fix.lon_deg}
    if fix.east_m is not None and fix.north_m is not None:
        pos.update(east_m=fix.east_m, north_m=fix.north_m)
    return pos


def _service_json(view: ServiceView) -> dict[str, Any]:
    diag = view.diag
    return {"alive": view.alive,
            "status": diag.status if diag is not None else None,
            "uptime_s": _round(diag.uptime_s, 1) if diag is not None else None,
            "rates_hz": dict(diag.rates_hz) if diag is not None else {},
            "drops": dict(diag.drops) if diag is not None else {},
            "decode_errors": dict(diag.decode_errors) if diag is not None else {},
            "diag_age_s": _round(view.diag_age_s)}


_EVENT_FIELDS: Final = ("to", "code", "mode", "accepted", "active", "latched", "requester", "reason")


def _event_text(event: m.SupervisorEvent) -> str:
    """One line per supervisor event: its kind and the scalar fields that say what
    happened (mode changes: to/reason; alarms: code/active/latched; requests)."""
    parts = [f"{k}={event.detail[k]}" for k in _EVENT_FIELDS
             if k in event.detail and isinstance(event.detail[k], (str, int, float, bool))
             and event.detail[k] != ""]
    return f"{event.kind}: {' '.join(parts)}" if parts else event.kind


def _nav_event_text(event: m.NavEvent) -> str:
    row = f" row {event.row}" if event.row is not None else ""
    detail = f" ({event.detail})" if event.detail else ""
    return f"{event.kind.value} segment {event.segment}{row}{detail}"


# -- the fleet: routing samples from rowpilot/** ---------------------------------------


class Fleet:
    """One :class:`VehicleSnapshot` per vehicle seen, in the order first seen.

    ``only``: the vehicle of ``--vehicle`` (others are ignored), or None for all.
    """

    def __init__(self, params: MonitorParams, started: float, only: str | None = None) -> None:
        self.params = params
        self.started = started
        self.only = only
        self.clock = started
        self.vehicles: dict[str, VehicleSnapshot] = {}
        self.foreign = 0  # samples on keys that are not rowpilot/<vehicle>/<domain>/<signal>
        if only is not None:
            self.vehicle(only)

    def vehicle(self, vehicle: str) -> VehicleSnapshot:
        snap = self.vehicles.get(vehicle)
        if snap is None:
            snap = self.vehicles[vehicle] = VehicleSnapshot(vehicle, self.params, self.started)
        return snap

    def _route(self, key: str) -> tuple[VehicleSnapshot, ParsedKey] | None:
        try:
            parsed = parse_key(key)
        except InvalidKeyError:
            self.foreign += 1
            return None
        if self.only is not None and parsed.vehicle != self.only:
            return None
        return self.vehicle(parsed.vehicle), parsed

    def count(self, key: str, now: float) -> None:
        """One arrival on ``key`` (for rates)."""
        routed = self._route(key)
        if routed is not None:
            snap, parsed = routed
            snap.count(f"{parsed.domain}/{parsed.signal}", now)

    def ingest(self, key: str, payload: bytes, now: float) -> None:
        """Decode ``payload`` received on ``key`` at ``now`` and apply it.

        A payload that does not decode is counted on the snapshot, never raised:
        one bad publisher must not take the dashboard down.
        """
        self.clock = max(self.clock, now)
        routed = self._route(key)
        if routed is None:
            return
        snap, parsed = routed
        try:
            if parsed.domain == DIAG_DOMAIN:
                snap.apply_diag(parsed.signal, m.decode(payload, m.Diagnostics, key), now)
                return
            signal = parsed.known
            if signal is None or signal is Signal.SUPERVISOR_ENGAGE:
                return  # a key this monitor does not draw
            snap.apply(signal, m.decode_signal(signal, payload, key), now)
        except MessageDecodeError:
            snap.decode_error(f"{parsed.domain}/{parsed.signal}", now)

    def liveliness(self, key: str, alive: bool, now: float) -> None:
        """A ``rowpilot/<vehicle>/health/<service>`` token appeared or vanished."""
        self.clock = max(self.clock, now)
        routed = self._route(key)
        if routed is None:
            return
        snap, parsed = routed
        if parsed.domain == HEALTH_DOMAIN:
            snap.apply_liveliness(parsed.signal, alive, now)

    def advance(self, now: float) -> None:
        self.clock = max(self.clock, now)
        for snap in self.vehicles.values():
            snap.advance(now)

    def seen(self) -> list[VehicleSnapshot]:
        """Vehicles from which something has arrived."""
        return [s for s in self.vehicles.values() if s.first_seen is not None]

    def complete(self, now: float) -> bool:
        """--once: every vehicle seen is complete (and at least one was seen)."""
        seen = self.seen()
        return bool(seen) and all(s.complete(now) for s in seen)


# -- engage requests -------------------------------------------------------------------


@dataclass(frozen=True)
class EngageOutcome:
    """What became of one engage/disengage request (supervisor/engage query)."""

    requested: m.Mode
    at: float
    replied: bool
    accepted: bool = False
    reason: str = ""
    mode: m.Mode | None = None
    # No reply while the supervisor's token is alive: the router's access control
    # dropped the query (an ACL-denied query simply gets no reply; docs/design.md
    # Deployment: only the monitoring role may call supervisor/engage).
    probably_denied: bool = False

    def text(self) -> str:
        verb = "engage" if self.requested is m.Mode.AUTO else "disengage"
        if not self.replied:
            why = ("not permitted for this session (supervisor alive, query unanswered)"
                   if self.probably_denied else "no supervisor answered")
            return f"{verb}: no reply: {why}"
        answer = "accepted" if self.accepted else "refused"
        # The supervisor's refusals start with "refused: " already.
        reason = self.reason.removeprefix("refused: ")
        mode = f" (mode {self.mode.value})" if self.mode is not None else ""
        return f"{verb} {answer}: {reason}{mode}"


def engage_outcome(requested: m.Mode, replies: list[bytes], supervisor_alive: bool,
                   at: float) -> EngageOutcome:
    """Interpret the replies of a supervisor/engage query (the first valid one counts)."""
    for payload in replies:
        try:
            reply = m.decode(payload, m.EngageReply, "supervisor/engage")
        except MessageDecodeError:
            continue
        return EngageOutcome(requested, at, True, reply.accepted, reply.reason, reply.mode)
    if replies:
        return EngageOutcome(requested, at, True, False, "unreadable reply", None)
    return EngageOutcome(requested, at, False, probably_denied=supervisor_alive)
