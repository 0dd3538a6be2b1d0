"""Supervisor core: the mode state machine and the safety rules, pure.

Rules (docs/design.md, "Safety rules"; docs/paper-wheeled-steering.md, "Driver override"):

- Two modes, manual and auto. Auto only on an explicit engage request while every
  precondition holds; any trip drops to manual and latches an alarm; auto comes
  back only on a *new* request after the cause has cleared (a refused request is
  not remembered), as the Danfoss PVED-CL waits for "not intended to steer".
- While in auto, ``supervisor/mode`` carries ``grant_until`` = (time of the last
  check) + ``grant_ttl_s``; the bridge sends auto only while it holds a grant
  younger than 200 ms, so a supervisor that stops checking stops granting.

Everything here is deterministic: time is passed in (``now``, UNIX seconds, the
receipt time of the input), nothing reads a clock, nothing does I/O. Freshness
is measured from receipt by this process, never from other processes' stamps.
Every input method re-checks every deadline, so :meth:`Supervisor.tick` (a
timer) finds silence without a message arriving, and reading
:meth:`Supervisor.mode_message` right after :meth:`Supervisor.on_steer_status`
gives the decision for that status (a few microseconds).

Each input method returns :class:`Outputs`: the current ``SupervisorMode``, the
alarm changes and the events to log. The shell appends the events to the event
log (fsync) *before* it publishes anything of the same :class:`Outputs`.

Alarm codes are stable strings (:class:`AlarmCode`, and ``SERVICE_LOST:<name>``).
The same codes name the failing preconditions in a refused engage's reason.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Final

from rowpilot.protocol.grant import GrantSigner
from rowpilot.protocol.safety import within_grace
from rowpilot.protocol.messages import (
    CompassAttitude,
    EngageReply,
    GgaFixQuality,
    GnssCorrections,
    GnssFix,
    GnssHeading,
    Mode,
    NavState,
    Severity,
    SteerStatus,
    SupervisorAlarm,
    SupervisorEvent,
    SupervisorMode,
    VehicleKind,
)
from rowpilot.services.runtime.config import VehicleConfig
from rowpilot.services.runtime.errors import ConfigError


class AlarmCode(str, enum.Enum):
    """Stable alarm / precondition codes (published in supervisor/alarm ``code``)."""

    TORQUE_OVERRIDE = "TORQUE_OVERRIDE"
    TORQUE_UNAVAILABLE = "TORQUE_UNAVAILABLE"
    ECU_STATUS_TIMEOUT = "ECU_STATUS_TIMEOUT"
    ECU_COUNTER_FROZEN = "ECU_COUNTER_FROZEN"
    ECU_LINK_DOWN = "ECU_LINK_DOWN"
    ECU_FAULT = "ECU_FAULT"
    ECU_MODE_MISMATCH = "ECU_MODE_MISMATCH"
    GNSS_STALE = "GNSS_STALE"
    GNSS_NOT_RTK_FIXED = "GNSS_NOT_RTK_FIXED"
    GNSS_FLOAT_GRACE_EXCEEDED = "GNSS_FLOAT_GRACE_EXCEEDED"
    ATTITUDE_STALE = "ATTITUDE_STALE"
    STEER_REQUEST_STALE = "STEER_REQUEST_STALE"
    NAV_STATE_STALE = "NAV_STATE_STALE"
    NAV_NOT_READY = "NAV_NOT_READY"
    XTE_BEYOND_SAFE_DISTANCE = "XTE_BEYOND_SAFE_DISTANCE"
    SPEED_OUT_OF_RANGE = "SPEED_OUT_OF_RANGE"
    EVENT_LOG_FAILED = "EVENT_LOG_FAILED"
    GNSS_TOO_FEW_SATELLITES = "GNSS_TOO_FEW_SATELLITES"
    GNSS_HDOP_TOO_HIGH = "GNSS_HDOP_TOO_HIGH"
    CORRECTIONS_STALE = "CORRECTIONS_STALE"  # engage: corrections older than engage_max_correction_age_s
    CORRECTIONS_LOST = "CORRECTIONS_LOST"  # warning alarm past correction_alarm_age_s (RTK fixed still gates auto)


SERVICE_LOST_PREFIX: Final = "SERVICE_LOST:"


def service_lost_code(service: str) -> str:
    """``SERVICE_LOST:<service>``: a required liveliness token is gone."""
    return f"{SERVICE_LOST_PREFIX}{service}"


class EventKind(str, enum.Enum):
    """``kind`` of a :class:`SupervisorEvent` (one event-log line)."""

    START = "start"
    SHUTDOWN = "shutdown"
    MODE = "mode"
    ALARM = "alarm"
    ENGAGE_REQUEST = "engage_request"
    # Written by the shell: the first line on disk after the log could not be
    # written (detail: since, error, unlogged_events), before the recovery's events.
    EVENT_LOG_RESUMED = "event_log_resumed"


class LastRun(str, enum.Enum):
    """How the previous supervisor run ended, read from the event log's tail."""

    CLEAN = "clean"  # its last event is a shutdown
    CRASH = "crash"  # events after its start but no shutdown (kill -9, power cut)
    NONE = "none"  # no log: first run


# The services whose health/<name> token must be present, per vehicle kind
# (docs/design.md "a required service's liveliness token gone"; the wheeled vehicle
# gets its heading from gnss/heading or a compass, so the compass is optional).
DEFAULT_REQUIRED_SERVICES: Final[Mapping[VehicleKind, tuple[str, ...]]] = MappingProxyType(
    {
        VehicleKind.WHEELED: ("gnss", "navigator", "steering", "bridge-can"),
        VehicleKind.TRACKED: ("gnss", "compass", "navigator", "steering", "bridge-serial"),
        VehicleKind.ISOBUS: ("gnss", "navigator", "steering", "bridge-isobus"),
    }
)


@dataclass(frozen=True)
class SupervisorParams:
    """Every threshold the rules use, built by :meth:`from_config` only: the values,
    their defaults, ranges and cross-key rules are declared once, in the vehicle
    config (services/runtime/config.py SupervisorConfig); tests start from
    ``from_config(default_vehicle_config(...))`` and ``dataclasses.replace``.

    Stream periods: gnss/fix, gnss/heading, nav/state and nav/steer_request come at
    the receiver rate, compass/attitude at the compass rate (docs/design.md key table).
    """

    kind: VehicleKind
    required_services: tuple[str, ...]
    torque_threshold_mv: float
    engage_torque_max_mv: float
    status_timeout_s: float
    stale_periods: float
    gnss_period_s: float
    heading_period_s: float
    attitude_period_s: float
    nav_period_s: float
    steer_request_period_s: float
    rtk_float_grace_s: float
    safe_distance_m: float
    headland_safe_distance_m: float
    min_speed_mps: float
    max_speed_mps: float
    low_speed_grace_s: float
    grant_ttl_s: float
    ecu_settle_s: float
    engage_min_sats: int = 5
    engage_max_hdop: float = 2.5
    engage_max_correction_age_s: float = 5.0
    correction_alarm_age_s: float = 10.0

    def __post_init__(self) -> None:
        periods = ("gnss_period_s", "heading_period_s", "attitude_period_s", "nav_period_s",
                   "steer_request_period_s")
        for name in periods:
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ConfigError(f"supervisor: {name} = {value} must be positive")

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> SupervisorParams:
        sup = cfg.supervisor
        gnss_period_s = 1.0 / cfg.gnss.rate_hz
        return cls(
            kind=cfg.kind,
            required_services=sup.required_services or DEFAULT_REQUIRED_SERVICES[cfg.kind],
            torque_threshold_mv=sup.torque_threshold_mv,
            engage_torque_max_mv=sup.engage_torque_max_mv,
            status_timeout_s=sup.status_timeout_s,
            stale_periods=sup.stale_periods,
            gnss_period_s=gnss_period_s,
            heading_period_s=gnss_period_s,
            attitude_period_s=1.0 / cfg.compass.rate_hz,
            nav_period_s=gnss_period_s,
            steer_request_period_s=gnss_period_s,
            rtk_float_grace_s=sup.rtk_float_grace_s,
            safe_distance_m=sup.safe_distance_m,
            headland_safe_distance_m=sup.headland_safe_distance_m,
            min_speed_mps=sup.min_speed_mps,
            max_speed_mps=sup.max_speed_mps,
            low_speed_grace_s=sup.low_speed_grace_s,
            grant_ttl_s=sup.grant_ttl_s,
            ecu_settle_s=sup.ecu_settle_s,
            engage_min_sats=sup.engage_min_sats,
            engage_max_hdop=sup.engage_max_hdop,
            engage_max_correction_age_s=sup.engage_max_correction_age_s,
            correction_alarm_age_s=sup.correction_alarm_age_s,
        )

    @property
    def has_torque_sensor(self) -> bool:
        """Only the wheeled vehicles have a column torque sensor (docs/paper-wheeled-steering.md
        "Sensors"); the tracked sprayer's clutches give the driver nothing to push."""
        return self.kind is VehicleKind.WHEELED


@dataclass(frozen=True)
class Failure:
    """One failing rule: a stable code and a human-readable message."""

    code: str
    message: str

    def text(self) -> str:
        return f"{self.code}: {self.message}"


class Observations:
    """What the supervisor has seen, with receipt times (mutable, updated per input)."""

    __slots__ = (
        "fix_at", "fix_quality", "fix_speed_mps", "float_since", "speed_bad_since",
        "heading_at", "attitude_at", "nav_at", "nav", "steer_request_at",
        "status_at", "status_progress_at", "status", "alive", "event_log_error",
        "fix_sats", "fix_hdop", "fix_diff_age_s", "corrections_at", "corrections_age_s", "corrections_source",
        "corrections_since",
    )

    def __init__(self) -> None:
        self.fix_at: float | None = None
        self.fix_quality: int | None = None
        self.fix_speed_mps: float | None = None
        self.float_since: float | None = None  # start of the current run of RTK-float fixes
        self.speed_bad_since: float | None = None  # start of the current run of slow/unknown speed
        self.heading_at: float | None = None
        self.attitude_at: float | None = None
        self.nav_at: float | None = None
        self.nav: NavState | None = None
        self.steer_request_at: float | None = None
        self.status_at: float | None = None  # any steer/status
        self.status_progress_at: float | None = None  # a steer/status whose counter moved
        self.status: SteerStatus | None = None
        self.alive: dict[str, bool] = {}
        self.event_log_error: str | None = None  # why the event log cannot be written, None if it can
        self.fix_sats: int | None = None
        self.fix_hdop: float | None = None
        self.fix_diff_age_s: float | None = None  # the receiver's own correction age (GGA), at fix_at
        self.corrections_at: float | None = None  # receipt of the last gnss/corrections
        self.corrections_age_s: float | None = None  # its age of the last RTCM frame (None: none yet)
        self.corrections_source: str = ""
        self.corrections_since: float | None = None  # receipt of the first gnss/corrections


# -- the rules: one small function each ------------------------------------------------


def is_older(last_at: float | None, now: float, limit_s: float) -> bool:
    """Never received, or received more than ``limit_s`` ago (strictly)."""
    return last_at is None or now - last_at > limit_s


def _age_text(last_at: float | None, now: float) -> str:
    return "never received" if last_at is None else f"last {now - last_at:.3f} s ago"


def _stream_failure(code: AlarmCode, stream: str, last_at: float | None, now: float,
                    limit_s: float) -> Failure | None:
    if not is_older(last_at, now, limit_s):
        return None
    return Failure(code.value, f"{stream} {_age_text(last_at, now)} (limit {limit_s:.3f} s)")


def status_is_fresh(p: SupervisorParams, o: Observations, now: float) -> bool:
    return o.status is not None and not is_older(o.status_at, now, p.status_timeout_s)


def check_status_fresh(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """docs/design.md: steer/status older than 200 ms trips. protocol-can.md: a rolling
    counter that does not move is a frozen ECU repeating its frame: as stale."""
    if is_older(o.status_at, now, p.status_timeout_s):
        return _stream_failure(AlarmCode.ECU_STATUS_TIMEOUT, "steer/status", o.status_at, now,
                               p.status_timeout_s)
    if is_older(o.status_progress_at, now, p.status_timeout_s):
        return Failure(AlarmCode.ECU_COUNTER_FROZEN.value,
                       f"steer/status counter has not moved, {_age_text(o.status_progress_at, now)}"
                       f" (limit {p.status_timeout_s:.3f} s)")
    return None


def check_torque_override(p: SupervisorParams, status: SteerStatus) -> Failure | None:
    """Trip: driver torque beyond ±800 mV (docs/paper-wheeled-steering.md "Driver override").
    Beyond means strictly: exactly ±800 mV does not trip."""
    torque = status.torque_mv
    if torque is None or abs(torque) <= p.torque_threshold_mv:
        return None
    return Failure(AlarmCode.TORQUE_OVERRIDE.value,
                   f"driver torque {torque:+.0f} mV beyond ±{p.torque_threshold_mv:.0f} mV")


def check_torque_hands_off(p: SupervisorParams, status: SteerStatus) -> Failure | None:
    """Engage: the driver is not touching the wheel (|torque| within the hands-off
    band, below the ±400 mV of a steering driver)."""
    torque = status.torque_mv
    if torque is None or abs(torque) <= p.engage_torque_max_mv:
        return None
    return Failure(AlarmCode.TORQUE_OVERRIDE.value,
                   f"driver is touching the wheel: torque {torque:+.0f} mV"
                   f" beyond ±{p.engage_torque_max_mv:.0f} mV")


def check_torque_available(status: SteerStatus) -> Failure | None:
    """A wheeled status without a torque reading cannot show a driver override."""
    if status.torque_mv is not None:
        return None
    return Failure(AlarmCode.TORQUE_UNAVAILABLE.value, "steer/status carries no column torque")


def check_link(status: SteerStatus) -> Failure | None:
    """The bridge reports its CAN / RS232 link to the ECU as down."""
    if status.link_ok:
        return None
    why = f": {status.alarm}" if status.alarm else ""
    return Failure(AlarmCode.ECU_LINK_DOWN.value, f"bridge reports the link to the steering controller down{why}")


def check_ecu_faults(status: SteerStatus) -> Failure | None:
    """docs/design.md: ECU fault bits trip (protocol-can.md: any fault bit)."""
    if not status.faults:
        return None
    text = ", ".join(status.faults)
    if status.alarm:
        text = f"{text} ({status.alarm})"
    return Failure(AlarmCode.ECU_FAULT.value, f"steering controller reports fault(s): {text}")


def check_ecu_mode_agrees(p: SupervisorParams, status: SteerStatus, mode: Mode, mode_since: float,
                          now: float) -> Failure | None:
    """docs/design.md: an ECU mode that disagrees trips. In auto the ECU may still say
    manual for ``ecu_settle_s`` after engaging; in manual it may still say auto
    until the grant has expired and the bridge's next manual frame has settled."""
    if status.mode is mode:
        return None
    tolerance_s = p.ecu_settle_s if mode is Mode.AUTO else p.grant_ttl_s + p.ecu_settle_s
    if now - mode_since <= tolerance_s:
        return None
    return Failure(AlarmCode.ECU_MODE_MISMATCH.value,
                   f"steering controller reports {status.mode.value}, supervisor is {mode.value}"
                   f" (for more than {tolerance_s:.3f} s)")


def check_ecu_manual_ready(status: SteerStatus) -> Failure | None:
    """Engage: the ECU is in manual, ready to be engaged."""
    if status.mode is Mode.MANUAL:
        return None
    return Failure(AlarmCode.ECU_MODE_MISMATCH.value,
                   f"steering controller reports {status.mode.value}, expected manual before engaging")


def gnss_is_fresh(p: SupervisorParams, o: Observations, now: float) -> bool:
    return not is_older(o.fix_at, now, p.stale_periods * p.gnss_period_s)


def check_gnss_fresh(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """docs/design.md: gnss/fix older than 3 periods trips."""
    return _stream_failure(AlarmCode.GNSS_STALE, "gnss/fix", o.fix_at, now,
                           p.stale_periods * p.gnss_period_s)


def check_gnss_rtk_trip(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """docs/design.md "Safety rules": below RTK fixed trips, with a configurable grace
    for float: float is tolerated while it has lasted less than ``rtk_float_grace_s``
    (:func:`~rowpilot.protocol.safety.within_grace`, the navigator's boundary too)."""
    quality = o.fix_quality
    if quality == GgaFixQuality.RTK_FIXED:
        return None
    if quality == GgaFixQuality.RTK_FLOAT:
        assert o.float_since is not None
        if within_grace(o.float_since, now, p.rtk_float_grace_s):
            return None
        return Failure(AlarmCode.GNSS_FLOAT_GRACE_EXCEEDED.value,
                       f"RTK float for {now - o.float_since:.3f} s (grace {p.rtk_float_grace_s:.3f} s)")
    return Failure(AlarmCode.GNSS_NOT_RTK_FIXED.value, f"GGA fix quality {_quality_name(quality)}")


def check_gnss_rtk_fixed(o: Observations) -> Failure | None:
    """Engage: a fresh RTK fixed position (no grace for float at engage)."""
    if o.fix_quality == GgaFixQuality.RTK_FIXED:
        return None
    return Failure(AlarmCode.GNSS_NOT_RTK_FIXED.value,
                   f"GGA fix quality {_quality_name(o.fix_quality)}, RTK fixed needed")


def check_gnss_geometry(p: SupervisorParams, o: Observations) -> list[Failure]:
    """Engage: enough satellites and a good geometry (``engage_min_sats``,
    ``engage_max_hdop``). A receiver that does not report one is not judged on
    it (RTK fixed, checked apart, still gates)."""
    found = []
    if o.fix_sats is not None and o.fix_sats < p.engage_min_sats:
        found.append(Failure(AlarmCode.GNSS_TOO_FEW_SATELLITES.value,
                             f"{o.fix_sats} satellites in the fix, at least {p.engage_min_sats} needed"))
    if o.fix_hdop is not None and o.fix_hdop > p.engage_max_hdop:
        found.append(Failure(AlarmCode.GNSS_HDOP_TOO_HIGH.value,
                             f"HDOP {o.fix_hdop:.2f} above {p.engage_max_hdop:.2f}"))
    return found


def correction_age_s(o: Observations, now: float) -> float | None:
    """How old the corrections are at ``now``: the receiver's own age (GGA
    field 13) grown since the fix, else gnss/corrections' age grown since its
    receipt; ``inf`` when a corrections source reports none received yet,
    None when nothing tells (no age in the GGA and no corrections service)."""
    if o.fix_diff_age_s is not None and o.fix_at is not None:
        return o.fix_diff_age_s + max(0.0, now - o.fix_at)
    if o.corrections_at is None:
        return None
    if o.corrections_age_s is None:
        return math.inf
    return o.corrections_age_s + max(0.0, now - o.corrections_at)


def _age_words(age: float) -> str:
    return "no corrections received" if math.isinf(age) else f"corrections {age:.1f} s old"


def check_corrections_fresh(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """Engage: corrections younger than ``engage_max_correction_age_s``."""
    age = correction_age_s(o, now)
    if age is None or age <= p.engage_max_correction_age_s:
        return None
    return Failure(AlarmCode.CORRECTIONS_STALE.value,
                   f"{_age_words(age)} (engage needs under {p.engage_max_correction_age_s:.1f} s)")


def check_corrections_alarm(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """Warning in any mode: corrections older than ``correction_alarm_age_s``.
    It does not trip by itself: the receiver falls from RTK fixed, which does."""
    age = correction_age_s(o, now)
    if age is not None and math.isinf(age) and o.corrections_since is not None:
        # None received yet: a source that has just started is given the alarm age.
        if now - o.corrections_since <= p.correction_alarm_age_s:
            return None
    if age is None or age <= p.correction_alarm_age_s:
        return None
    return Failure(AlarmCode.CORRECTIONS_LOST.value,
                   f"{_age_words(age)} (alarm past {p.correction_alarm_age_s:.1f} s)")


def warning_failures(p: SupervisorParams, o: Observations, now: float) -> list[Failure]:
    """Conditions that raise a warning alarm, in manual and in auto, without a trip."""
    return [f for f in (check_corrections_alarm(p, o, now),) if f is not None]


def _quality_name(quality: int | None) -> str:
    try:
        return f"{quality} ({GgaFixQuality(quality).name.lower()})"
    except ValueError:
        return str(quality)


def check_heading_fresh(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """docs/design.md: attitude stale trips. Either heading source will do: the
    dual-antenna gnss/heading or compass/attitude (the navigator uses either)."""
    heading_limit_s = p.stale_periods * p.heading_period_s
    attitude_limit_s = p.stale_periods * p.attitude_period_s
    if not is_older(o.heading_at, now, heading_limit_s) or not is_older(o.attitude_at, now, attitude_limit_s):
        return None
    return Failure(AlarmCode.ATTITUDE_STALE.value,
                   f"no heading source: gnss/heading {_age_text(o.heading_at, now)}"
                   f" (limit {heading_limit_s:.3f} s), compass/attitude {_age_text(o.attitude_at, now)}"
                   f" (limit {attitude_limit_s:.3f} s)")


def check_steer_request_fresh(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """docs/design.md: steer requests stale trips."""
    return _stream_failure(AlarmCode.STEER_REQUEST_STALE, "nav/steer_request", o.steer_request_at, now,
                           p.stale_periods * p.steer_request_period_s)


def nav_is_fresh(p: SupervisorParams, o: Observations, now: float) -> bool:
    return o.nav is not None and not is_older(o.nav_at, now, p.stale_periods * p.nav_period_s)


def check_nav_fresh(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """Without a fresh nav/state the cross-track error is unknown."""
    return _stream_failure(AlarmCode.NAV_STATE_STALE, "nav/state", o.nav_at, now,
                           p.stale_periods * p.nav_period_s)


def check_nav_ready(nav: NavState) -> Failure | None:
    """Navigator ready with a mission (a finished mission is not one)."""
    if nav.ready and not nav.done:
        return None
    why = "mission complete" if nav.done else "navigator not ready"
    if nav.reason:
        why = f"{why}: {nav.reason}"
    return Failure(AlarmCode.NAV_NOT_READY.value, why)


def check_xte(p: SupervisorParams, nav: NavState) -> Failure | None:
    """docs/design.md: |xte| beyond the safe distance (D0 = 0.3 m in the orchard,
    docs/paper-orchard-navigation.md) trips; exactly D0 does not. D0 is the corridor
    between the tree rows; on headland segments and turns (no trees beside
    the path, a wider corridor) the headland safe distance applies instead."""
    on_row = nav.segment_kind in ("row", "")
    limit = p.safe_distance_m if on_row else p.headland_safe_distance_m
    if abs(nav.xte_m) <= limit:
        return None
    where = "safe distance" if on_row else "headland safe distance"
    return Failure(AlarmCode.XTE_BEYOND_SAFE_DISTANCE.value,
                   f"|xte| {abs(nav.xte_m):.3f} m beyond the {where} {limit:.3f} m")


def check_speed_in_range(p: SupervisorParams, o: Observations) -> Failure | None:
    """Engage: speed known and within [min_speed_mps, max_speed_mps]."""
    speed = o.fix_speed_mps
    if speed is not None and p.min_speed_mps <= speed <= p.max_speed_mps:
        return None
    return Failure(AlarmCode.SPEED_OUT_OF_RANGE.value, _speed_text(p, speed))


def check_speed_trip(p: SupervisorParams, o: Observations, now: float) -> Failure | None:
    """In auto: too fast trips at once; too slow or unknown trips after
    ``low_speed_grace_s`` (a slow headland turn, a missing RMC epoch)."""
    speed = o.fix_speed_mps
    if speed is not None and speed > p.max_speed_mps:
        return Failure(AlarmCode.SPEED_OUT_OF_RANGE.value, _speed_text(p, speed))
    if o.speed_bad_since is None or within_grace(o.speed_bad_since, now, p.low_speed_grace_s):
        return None
    return Failure(AlarmCode.SPEED_OUT_OF_RANGE.value,
                   f"{_speed_text(p, speed)} for {now - o.speed_bad_since:.3f} s"
                   f" (grace {p.low_speed_grace_s:.3f} s)")


def _speed_text(p: SupervisorParams, speed: float | None) -> str:
    if speed is None:
        return "speed unknown"
    return f"speed {speed:.2f} m/s outside [{p.min_speed_mps:.2f}, {p.max_speed_mps:.2f}] m/s"


def check_services(p: SupervisorParams, alive: Mapping[str, bool]) -> list[Failure]:
    """docs/design.md: a required service's liveliness token gone trips (never seen = gone)."""
    return [
        Failure(service_lost_code(name), f"health/{name} liveliness token absent")
        for name in p.required_services
        if not alive.get(name, False)
    ]


def check_event_log(o: Observations) -> Failure | None:
    """Auto only while every decision can be recorded (docs/safety.md "Event log")."""
    if o.event_log_error is None:
        return None
    return Failure(AlarmCode.EVENT_LOG_FAILED.value, f"event log not writable: {o.event_log_error}")


def trip_failures(p: SupervisorParams, o: Observations, mode: Mode, mode_since: float,
                  now: float) -> list[Failure]:
    """Every trip condition that holds at ``now``. Values of a stale stream are not
    judged (the staleness is the failure)."""
    found: list[Failure | None] = [check_status_fresh(p, o, now)]
    status = o.status
    if status is not None:
        # The bridge's own link-down report is judged even though it does not
        # count as a fresh ECU status (on_steer_status): it says why.
        found.append(check_link(status))
    if status is not None and status_is_fresh(p, o, now):
        found.append(check_ecu_faults(status))
        found.append(check_ecu_mode_agrees(p, status, mode, mode_since, now))
        if p.has_torque_sensor:
            found.append(check_torque_override(p, status))
            found.append(check_torque_available(status))
    found.append(check_gnss_fresh(p, o, now))
    if gnss_is_fresh(p, o, now):
        found.append(check_gnss_rtk_trip(p, o, now))
        found.append(check_speed_trip(p, o, now))
    found.append(check_heading_fresh(p, o, now))
    found.append(check_steer_request_fresh(p, o, now))
    found.append(check_nav_fresh(p, o, now))
    if o.nav is not None and nav_is_fresh(p, o, now):
        found.append(check_nav_ready(o.nav))
        found.append(check_xte(p, o.nav))
    found.append(check_event_log(o))
    failures = [f for f in found if f is not None]
    failures.extend(check_services(p, o.alive))
    return failures


def engage_failures(p: SupervisorParams, o: Observations, now: float) -> list[Failure]:
    """Every engage precondition that does not hold (fresh RTK fixed
    position, fresh heading, navigator ready, steering and bridge alive, ECU
    healthy and in manual, hands off the wheel, speed in range). Each is at least
    as strict as the matching trip, so an engage never trips at once."""
    found: list[Failure | None] = [check_status_fresh(p, o, now)]
    status = o.status
    if status is not None:
        # The bridge's own link-down report is judged even though it does not
        # count as a fresh ECU status (on_steer_status): it says why.
        found.append(check_link(status))
    if status is not None and status_is_fresh(p, o, now):
        found.append(check_ecu_faults(status))
        found.append(check_ecu_manual_ready(status))
        if p.has_torque_sensor:
            found.append(check_torque_hands_off(p, status))
            found.append(check_torque_available(status))
    found.append(check_gnss_fresh(p, o, now))
    if gnss_is_fresh(p, o, now):
        found.append(check_gnss_rtk_fixed(o))
        found.append(check_speed_in_range(p, o))
        found.extend(check_gnss_geometry(p, o))
        found.append(check_corrections_fresh(p, o, now))
    found.append(check_heading_fresh(p, o, now))
    found.append(check_steer_request_fresh(p, o, now))
    found.append(check_nav_fresh(p, o, now))
    if o.nav is not None and nav_is_fresh(p, o, now):
        found.append(check_nav_ready(o.nav))
        found.append(check_xte(p, o.nav))
    found.append(check_event_log(o))
    failures = [f for f in found if f is not None]
    failures.extend(check_services(p, o.alive))
    return failures


# Codes that raise an alarm even in manual (no trip: already manual). A steering
# controller still in auto long after the grant expired means the second line
# (bridge grant / ECU timeout) has failed: the operator must know. So must an
# event log that cannot be written: decisions are going unrecorded.
_MANUAL_ALARM_CODES: Final = frozenset({AlarmCode.ECU_MODE_MISMATCH.value, AlarmCode.EVENT_LOG_FAILED.value})


# -- the state machine -----------------------------------------------------------------


@dataclass(frozen=True)
class Outputs:
    """What one input produced. ``events`` go to the event log first (fsync), then
    ``mode``, ``alarms`` and ``events`` may be published; ``reply`` answers a request."""

    mode: SupervisorMode
    mode_changed: bool = False
    alarms: tuple[SupervisorAlarm, ...] = ()
    events: tuple[SupervisorEvent, ...] = ()
    reply: EngageReply | None = None


class _Alarm:
    """An alarm's state: raised active and latched (docs/design.md "a latched alarm")."""

    __slots__ = ("code", "severity", "message", "active", "latched")

    def __init__(self, code: str, severity: Severity, message: str) -> None:
        self.code = code
        self.severity = severity
        self.message = message
        self.active = True
        self.latched = True

    def to_message(self, now: float) -> SupervisorAlarm:
        return SupervisorAlarm(stamp=now, code=self.code, severity=self.severity, message=self.message,
                               active=self.active, latched=self.latched)


class Supervisor:
    """The supervisor's state machine. Starts in manual; see the module docstring."""

    def __init__(self, params: SupervisorParams, now: float, signer: GrantSigner | None = None) -> None:
        self.params = params
        # Signs every supervisor/mode (protocol/grant.py): without a signer the
        # messages are unsigned and no bridge will steer on them (unit tests).
        self._signer = signer
        self._obs = Observations()
        self._mode = Mode.MANUAL
        self._mode_since = now  # when the current mode was entered
        self._reason = "start"
        self._seq = 0  # number of mode changes: a reader sees a change it missed
        self._checked_at = now  # time of the last full check; grants run from here
        self._alarms: dict[str, _Alarm] = {}
        self._out_alarms: list[SupervisorAlarm] = []
        self._out_events: list[SupervisorEvent] = []
        self._mode_changed = False

    # -- reading ------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def observations(self) -> Observations:
        """What has been seen (read-only by convention; for monitors and tests)."""
        return self._obs

    def mode_message(self) -> SupervisorMode:
        """The current supervisor/mode. The grant runs from the last check, never
        from a later time, so a stalled caller cannot stretch it."""
        auto = self._mode is Mode.AUTO
        grant_until = self._checked_at + self.params.grant_ttl_s if auto else None
        # Every mode answers the bridge's latest challenge (steer/status nonce): a
        # bridge takes no auto grant answering a challenge older than a manual's.
        nonce = self._obs.status.nonce if self._obs.status is not None else None
        mode = SupervisorMode(stamp=self._checked_at, mode=self._mode, reason=self._reason,
                              grant_until=grant_until, seq=self._seq, nonce=nonce)
        return mode if self._signer is None else self._signer.sign(mode)

    def alarms(self) -> tuple[SupervisorAlarm, ...]:
        """Every alarm that is active or latched (for republishing to a new monitor)."""
        return tuple(a.to_message(self._checked_at) for a in self._alarms.values())

    def engage_failures(self, now: float) -> list[Failure]:
        """The preconditions an engage request at ``now`` would fail (empty = ready)."""
        return engage_failures(self.params, self._obs, max(now, self._checked_at))

    # -- lifecycle ----------------------------------------------------------------

    def start(self, now: float, last_run: LastRun, last_mode: Mode | None = None,
              torn_last_line: bool = False) -> Outputs:
        """Log the start and how the last run ended (from the event log's tail).
        The supervisor is in manual whatever the last run was in."""
        now = self._evaluate(now)
        how = last_run.value if last_mode is None else f"{last_run.value} in {last_mode.value}"
        self._reason = f"start (last run: {how})"
        self._event(now, EventKind.START, {
            "last_run": last_run.value,
            "last_mode": None if last_mode is None else last_mode.value,
            "torn_last_line": torn_last_line,
        })
        return self._finish()

    def shutdown(self, now: float) -> Outputs:
        """Drop to manual and log a clean shutdown (the last event of the run)."""
        now = self._evaluate(now)
        before = self._mode
        if before is Mode.AUTO:
            self._set_mode(Mode.MANUAL, now, "shutdown", [])
        self._event(now, EventKind.SHUTDOWN, {"mode_before": before.value})
        return self._finish()

    # -- inputs -------------------------------------------------------------------

    def on_fix(self, fix: GnssFix, now: float) -> Outputs:
        o = self._obs
        o.fix_at = now
        o.fix_quality = fix.quality
        o.fix_speed_mps = fix.speed_mps
        o.fix_sats = fix.sats
        o.fix_hdop = fix.hdop
        o.fix_diff_age_s = fix.diff_age_s
        if fix.quality == GgaFixQuality.RTK_FLOAT:
            if o.float_since is None:
                o.float_since = now
        else:
            o.float_since = None
        # Slow or unknown speed is tolerated in auto for low_speed_grace_s.
        if fix.speed_mps is not None and fix.speed_mps >= self.params.min_speed_mps:
            o.speed_bad_since = None
        elif o.speed_bad_since is None:
            o.speed_bad_since = now
        self._evaluate(now)
        return self._finish()

    def on_heading(self, heading: GnssHeading, now: float) -> Outputs:
        """Dual-antenna heading; quality 0 (invalid on the GGA scale) is no heading."""
        if heading.quality != GgaFixQuality.INVALID:
            self._obs.heading_at = now
        self._evaluate(now)
        return self._finish()

    def on_attitude(self, attitude: CompassAttitude, now: float) -> Outputs:
        del attitude  # only its arrival matters to the rules
        self._obs.attitude_at = now
        self._evaluate(now)
        return self._finish()

    def on_nav_state(self, nav: NavState, now: float) -> Outputs:
        self._obs.nav_at = now
        self._obs.nav = nav
        self._evaluate(now)
        return self._finish()

    def on_steer_request(self, now: float) -> Outputs:
        self._obs.steer_request_at = now
        self._evaluate(now)
        return self._finish()

    def on_steer_status(self, status: SteerStatus, now: float) -> Outputs:
        o = self._obs
        previous = o.status
        if status.counter is None or previous is None or previous.counter != status.counter:
            o.status_progress_at = now
        # A bridge reporting its own link down (link_ok false) is news about the
        # bridge, not a fresh word from the ECU: it must not reset the ECU's
        # 200 ms status deadline.
        if status.link_ok:
            o.status_at = now
        o.status = status
        self._evaluate(now)
        return self._finish()

    def on_liveliness(self, service: str, alive: bool, now: float) -> Outputs:
        self._obs.alive[service] = alive
        self._evaluate(now)
        return self._finish()

    def on_corrections(self, corrections: GnssCorrections, now: float) -> Outputs:
        """gnss/corrections: the age of the last RTCM frame, as its publisher saw it."""
        o = self._obs
        o.corrections_at = now
        if o.corrections_since is None:
            o.corrections_since = now
        o.corrections_age_s = corrections.age_s
        o.corrections_source = corrections.source
        self._evaluate(now)
        return self._finish()

    def on_event_log(self, error: str | None, now: float) -> Outputs:
        """The shell could (None) or could not (why) write the event log."""
        self._obs.event_log_error = error
        self._evaluate(now)
        return self._finish()

    def tick(self, now: float) -> Outputs:
        """Timer: check every deadline (silence trips without a message arriving)."""
        self._evaluate(now)
        return self._finish()

    def request(self, mode: Mode, now: float, requester: str = "") -> Outputs:
        """An engage (auto) or manual request; the answer is ``Outputs.reply``.

        Auto is granted only if every precondition holds now; a refusal names each
        failing precondition and is not remembered. Manual always succeeds and
        acknowledges latched alarms; a successful engage acknowledges them too.
        """
        now = self._evaluate(now)
        request_index = len(self._out_events)  # the request precedes what it causes
        by = f" by {requester}" if requester else ""
        failures: list[Failure] = []
        if mode is Mode.MANUAL:
            if self._mode is Mode.AUTO:
                self._set_mode(Mode.MANUAL, now, f"manual requested{by}", [])
            acknowledged = self._acknowledge(now)
            reply = EngageReply(accepted=True, mode=self._mode,
                                reason=f"manual; {acknowledged} alarm(s) acknowledged")
        elif self._mode is Mode.AUTO:
            reply = EngageReply(accepted=True, mode=self._mode, reason="already in auto")
        else:
            failures = engage_failures(self.params, self._obs, now)
            if failures:
                reply = EngageReply(accepted=False, mode=self._mode,
                                    reason="refused: " + "; ".join(f.text() for f in failures))
            else:
                self._set_mode(Mode.AUTO, now, f"engaged{by}", [])
                self._acknowledge(now)
                reply = EngageReply(accepted=True, mode=self._mode, reason=f"engaged{by}")
        self._event(now, EventKind.ENGAGE_REQUEST, {
            "mode": mode.value,
            "requester": requester,
            "accepted": reply.accepted,
            "reason": reply.reason,
            "failures": [f.code for f in failures],
        }, at=request_index)
        return self._finish(reply)

    # -- internals ----------------------------------------------------------------

    def _evaluate(self, now: float) -> float:
        """Apply every trip rule at ``now`` (never earlier than the last check)."""
        if now < self._checked_at:
            now = self._checked_at
        self._checked_at = now
        failures = trip_failures(self.params, self._obs, self._mode, self._mode_since, now)
        warnings = warning_failures(self.params, self._obs, now)
        if not failures and not warnings and not self._alarms:
            return now  # the common path: nothing wrong, nothing to clear
        for w in warnings:
            self._raise(w, now, latch=False, severity=Severity.WARNING)
        holding = {f.code for f in failures} | {w.code for w in warnings}
        if failures and self._mode is Mode.AUTO:
            self._set_mode(Mode.MANUAL, now, "trip: " + "; ".join(f.text() for f in failures),
                           [f.code for f in failures])
            for f in failures:
                self._raise(f, now, latch=True)
        else:
            for f in failures:
                if f.code in self._alarms or f.code in _MANUAL_ALARM_CODES:
                    self._raise(f, now, latch=f.code not in self._alarms)
        for code, alarm in list(self._alarms.items()):
            if alarm.active and code not in holding:
                alarm.active = False
                self._alarm_changed(alarm, now)
        return now

    def _raise(self, failure: Failure, now: float, latch: bool, severity: Severity = Severity.CRITICAL) -> None:
        alarm = self._alarms.get(failure.code)
        if alarm is None:
            alarm = self._alarms[failure.code] = _Alarm(failure.code, severity, failure.message)
            alarm.latched = latch
            self._alarm_changed(alarm, now)
            return
        changed = not alarm.active or (latch and not alarm.latched)
        alarm.active = True
        alarm.latched = alarm.latched or latch
        if changed:
            alarm.message = failure.message
            self._alarm_changed(alarm, now)

    def _acknowledge(self, now: float) -> int:
        count = 0
        for alarm in list(self._alarms.values()):
            if alarm.latched:
                alarm.latched = False
                count += 1
                self._alarm_changed(alarm, now)
        return count

    def _alarm_changed(self, alarm: _Alarm, now: float) -> None:
        """Announce an alarm's new state; one that is neither active nor latched is gone."""
        if not alarm.active and not alarm.latched:
            del self._alarms[alarm.code]
        message = alarm.to_message(now)
        self._out_alarms.append(message)
        self._event(now, EventKind.ALARM, {
            "code": alarm.code,
            "severity": alarm.severity.value,
            "message": alarm.message,
            "active": alarm.active,
            "latched": alarm.latched,
        })

    def _set_mode(self, mode: Mode, now: float, reason: str, codes: list[str]) -> None:
        previous = self._mode
        self._mode = mode
        self._mode_since = now
        self._reason = reason
        self._seq += 1
        self._mode_changed = True
        self._event(now, EventKind.MODE, {"from": previous.value, "to": mode.value, "reason": reason,
                                          "codes": codes, "seq": self._seq})

    def _event(self, now: float, kind: EventKind, detail: dict[str, Any], at: int | None = None) -> None:
        event = SupervisorEvent(stamp=now, kind=kind.value, detail=detail)
        if at is None:
            self._out_events.append(event)
        else:
            self._out_events.insert(at, event)

    def _finish(self, reply: EngageReply | None = None) -> Outputs:
        """Collect what this input produced (the mode message carries the time of
        the last check)."""
        out = Outputs(mode=self.mode_message(), mode_changed=self._mode_changed,
                      alarms=tuple(self._out_alarms), events=tuple(self._out_events), reply=reply)
        self._mode_changed = False
        self._out_alarms.clear()
        self._out_events.clear()
        return out
