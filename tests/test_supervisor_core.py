"""Tests for the supervisor's pure state machine (services/supervisor/core.py).

Covers: engage with every precondition met; the refusal naming each failing
precondition; every trip cause, including silence found by the timer alone;
threshold edges (torque exactly ±800 mV does not trip, 800.5 does; staleness as
a multiple of each stream's period; RTK-float grace); latched alarms and their
acknowledgement; re-engage only on a new request after the cause has cleared;
the auto grant; the tracked vehicle (no torque sensor); events for the log; and
a hypothesis invariant: random input sequences never leave the supervisor in
auto while any trip condition holds (checked by an independent model of the rules).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from rowpilot.protocol.messages import (
    CompassAttitude,
    GgaFixQuality,
    GnssFix,
    GnssHeading,
    Mode,
    NavState,
    SteerStatus,
    VehicleKind,
)
from rowpilot.services.runtime.config import default_vehicle_config, load_vehicle_config, vehicle_config_from_dict
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.supervisor.core import (
    DEFAULT_REQUIRED_SERVICES,
    AlarmCode,
    EventKind,
    LastRun,
    Outputs,
    Supervisor,
    SupervisorParams,
    service_lost_code,
)

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000.0
FIXED = GgaFixQuality.RTK_FIXED
FLOAT = GgaFixQuality.RTK_FLOAT


def make_params(kind: VehicleKind = VehicleKind.WHEELED, **changes: object) -> SupervisorParams:
    base = SupervisorParams.from_config(default_vehicle_config("t1", kind))
    return replace(base, **changes)


def fix(quality: int = FIXED, speed_mps: float | None = 1.0) -> GnssFix:
    return GnssFix(stamp=T0, lat_deg=30.0, lon_deg=114.0, alt_m=20.0, quality=quality, sats=20,
                   speed_mps=speed_mps)


def nav(xte_m: float = 0.0, ready: bool = True, done: bool = False, reason: str = "") -> NavState:
    return NavState(stamp=T0, xte_m=xte_m, heading_error_deg=0.0, segment=0, progress=0.1, done=done,
                    ready=ready, reason=reason)


def status(mode: Mode = Mode.MANUAL, torque_mv: float | None = 0.0, counter: int | None = 0,
           faults: tuple[str, ...] = (), link_ok: bool = True) -> SteerStatus:
    return SteerStatus(stamp=T0, mode=mode, torque_mv=torque_mv, counter=counter, faults=list(faults),
                       link_ok=link_ok)


HEADING = GnssHeading(stamp=T0, heading_deg=90.0, quality=4)
ATTITUDE = CompassAttitude(stamp=T0, heading_deg=90.0, pitch_deg=0.0, roll_deg=0.0)


@dataclass
class Rig:
    """A supervisor and the streams a healthy vehicle sends, driven in simulated time."""

    sup: Supervisor
    now: float = T0
    counter: int = 0
    # What the next feed() sends; tests change these to inject a fault.
    fix: GnssFix | None = field(default_factory=fix)
    heading: bool = True
    attitude: bool = True
    nav: NavState | None = field(default_factory=nav)
    steer_request: bool = True
    status: SteerStatus | None = None  # None: a healthy status in the supervisor's mode
    freeze_counter: bool = False
    send_status: bool = True

    @classmethod
    def create(cls, kind: VehicleKind = VehicleKind.WHEELED, **changes: object) -> Rig:
        params = make_params(kind, **changes)
        rig = cls(Supervisor(params, T0))
        for name in params.required_services:
            rig.sup.on_liveliness(name, True, T0)
        return rig

    def feed(self) -> list[Outputs]:
        """Every stream once, at ``now``."""
        s, now, out = self.sup, self.now, []
        if self.fix is not None:
            out.append(s.on_fix(self.fix, now))
        if self.heading:
            out.append(s.on_heading(HEADING, now))
        if self.attitude:
            out.append(s.on_attitude(ATTITUDE, now))
        if self.nav is not None:
            out.append(s.on_nav_state(self.nav, now))
        if self.steer_request:
            out.append(s.on_steer_request(now))
        if not self.send_status:
            return out
        if not self.freeze_counter:
            self.counter = (self.counter + 1) % 16
        st_msg = self.status or status(mode=s.mode)
        out.append(s.on_steer_status(replace_counter(st_msg, self.counter), now))
        return out

    def run(self, duration_s: float, step_s: float = 0.02) -> list[Outputs]:
        """Feed every ``step_s`` for ``duration_s`` (tick in between)."""
        out: list[Outputs] = []
        end = self.now + duration_s
        while self.now < end - 1e-9:
            self.now += step_s
            out.extend(self.feed())
            out.append(self.sup.tick(self.now))
        return out

    def engage(self) -> Outputs:
        self.feed()
        out = self.sup.request(Mode.AUTO, self.now, "test")
        assert out.reply is not None and out.reply.accepted, out.reply
        assert self.sup.mode is Mode.AUTO
        return out


def replace_counter(msg: SteerStatus, counter: int) -> SteerStatus:
    if msg.counter is None:
        return msg
    return SteerStatus(**{**{f: getattr(msg, f) for f in msg.__struct_fields__}, "counter": counter})


def engaged(kind: VehicleKind = VehicleKind.WHEELED, **changes: object) -> Rig:
    rig = Rig.create(kind, **changes)
    rig.run(0.1)
    rig.engage()
    rig.run(0.5)  # past the ECU settle time, the status saying auto
    assert rig.sup.mode is Mode.AUTO
    return rig


def alarm_codes(outputs: list[Outputs] | Outputs) -> set[str]:
    if isinstance(outputs, Outputs):
        outputs = [outputs]
    return {a.code for o in outputs for a in o.alarms}


def events(outputs: list[Outputs] | Outputs, kind: EventKind) -> list[dict]:
    if isinstance(outputs, Outputs):
        outputs = [outputs]
    return [e.detail for o in outputs for e in o.events if e.kind == kind.value]


# -- engage -----------------------------------------------------------------------------


def test_engage_when_every_precondition_holds() -> None:
    rig = Rig.create()
    rig.run(0.1)
    out = rig.sup.request(Mode.AUTO, rig.now, "operator")
    assert out.reply is not None and out.reply.accepted and out.reply.mode is Mode.AUTO
    assert out.mode_changed and out.mode.mode is Mode.AUTO and out.mode.seq == 1
    assert out.mode.grant_until == pytest.approx(rig.now + 0.2)
    assert "operator" in out.mode.reason
    kinds = [e.kind for e in out.events]
    assert kinds == [EventKind.ENGAGE_REQUEST.value, EventKind.MODE.value]
    assert out.events[0].detail["accepted"] is True
    assert out.events[1].detail["from"] == "manual" and out.events[1].detail["to"] == "auto"


def test_supervisor_starts_in_manual_without_a_grant() -> None:
    sup = Supervisor(make_params(), T0)
    msg = sup.mode_message()
    assert msg.mode is Mode.MANUAL and msg.grant_until is None and msg.seq == 0


def _mutate(rig: Rig, what: str) -> None:
    """Inject one failing precondition into a healthy rig."""
    mutations = {
        "no_status": lambda: setattr(rig, "send_status", False),
        "counter_frozen": lambda: setattr(rig, "freeze_counter", True),
        "link_down": lambda: setattr(rig, "status", status(link_ok=False)),
        "ecu_fault": lambda: setattr(rig, "status", status(faults=("sensor_fault",))),
        "ecu_auto": lambda: setattr(rig, "status", status(mode=Mode.AUTO)),
        "hands_on": lambda: setattr(rig, "status", status(torque_mv=350.0)),
        "no_torque": lambda: setattr(rig, "status", status(torque_mv=None)),
        "gnss_stale": lambda: setattr(rig, "fix", None),
        "gnss_float": lambda: setattr(rig, "fix", fix(FLOAT)),
        "gnss_single": lambda: setattr(rig, "fix", fix(GgaFixQuality.GPS)),
        "heading_stale": lambda: (setattr(rig, "heading", False), setattr(rig, "attitude", False)),
        "steer_request_stale": lambda: setattr(rig, "steer_request", False),
        "nav_stale": lambda: setattr(rig, "nav", None),
        "nav_not_ready": lambda: setattr(rig, "nav", nav(ready=False, reason="no mission")),
        "nav_done": lambda: setattr(rig, "nav", nav(done=True)),
        "xte_far": lambda: setattr(rig, "nav", nav(xte_m=0.31)),
        "too_slow": lambda: setattr(rig, "fix", fix(speed_mps=0.05)),
        "too_fast": lambda: setattr(rig, "fix", fix(speed_mps=4.5)),
        "speed_unknown": lambda: setattr(rig, "fix", fix(speed_mps=None)),
    }
    if what == "service_lost":
        rig.sup.on_liveliness("bridge-can", False, rig.now)
    else:
        mutations[what]()
    rig.run(0.4)  # long enough for a stopped stream to go stale


REFUSALS = {
    "no_status": AlarmCode.ECU_STATUS_TIMEOUT.value,
    "counter_frozen": AlarmCode.ECU_COUNTER_FROZEN.value,
    "link_down": AlarmCode.ECU_LINK_DOWN.value,
    "ecu_fault": AlarmCode.ECU_FAULT.value,
    "ecu_auto": AlarmCode.ECU_MODE_MISMATCH.value,
    "hands_on": AlarmCode.TORQUE_OVERRIDE.value,
    "no_torque": AlarmCode.TORQUE_UNAVAILABLE.value,
    "gnss_stale": AlarmCode.GNSS_STALE.value,
    "gnss_float": AlarmCode.GNSS_NOT_RTK_FIXED.value,
    "gnss_single": AlarmCode.GNSS_NOT_RTK_FIXED.value,
    "heading_stale": AlarmCode.ATTITUDE_STALE.value,
    "steer_request_stale": AlarmCode.STEER_REQUEST_STALE.value,
    "nav_stale": AlarmCode.NAV_STATE_STALE.value,
    "nav_not_ready": AlarmCode.NAV_NOT_READY.value,
    "nav_done": AlarmCode.NAV_NOT_READY.value,
    "xte_far": AlarmCode.XTE_BEYOND_SAFE_DISTANCE.value,
    "too_slow": AlarmCode.SPEED_OUT_OF_RANGE.value,
    "too_fast": AlarmCode.SPEED_OUT_OF_RANGE.value,
    "speed_unknown": AlarmCode.SPEED_OUT_OF_RANGE.value,
    "service_lost": service_lost_code("bridge-can"),
}


@pytest.mark.parametrize("what", sorted(REFUSALS))
def test_engage_refused_naming_the_failing_precondition(what: str) -> None:
    rig = Rig.create()
    rig.run(0.1)
    _mutate(rig, what)
    out = rig.sup.request(Mode.AUTO, rig.now, "operator")
    assert out.reply is not None and not out.reply.accepted
    assert out.reply.mode is Mode.MANUAL and rig.sup.mode is Mode.MANUAL
    assert out.reply.reason.startswith("refused: ")
    assert f"{REFUSALS[what]}: " in out.reply.reason
    assert out.mode.grant_until is None and not out.mode_changed
    assert not out.alarms  # a refusal is not an alarm
    (logged,) = events(out, EventKind.ENGAGE_REQUEST)
    assert logged["accepted"] is False and REFUSALS[what] in logged["failures"]


def test_link_down_refusal_carries_the_bridge_reason() -> None:
    rig = Rig.create()
    rig.status = SteerStatus(stamp=T0, mode=Mode.MANUAL, link_ok=False, alarm="no 0x006 for 0.300 s")
    rig.run(0.1)
    reason = rig.sup.request(Mode.AUTO, rig.now).reply.reason
    assert "ECU_LINK_DOWN: bridge reports the link to the steering controller down: no 0x006 for 0.300 s" in reason


def test_refusal_lists_every_failing_precondition_readably() -> None:
    rig = Rig.create()
    rig.fix = fix(FLOAT, speed_mps=0.0)
    rig.nav = nav(xte_m=-0.5)
    rig.run(0.1)
    reason = rig.sup.request(Mode.AUTO, rig.now).reply.reason
    assert "GNSS_NOT_RTK_FIXED: GGA fix quality 5 (rtk_float), RTK fixed needed" in reason
    assert "SPEED_OUT_OF_RANGE: speed 0.00 m/s outside [0.10, 4.00] m/s" in reason
    assert "XTE_BEYOND_SAFE_DISTANCE: |xte| 0.500 m beyond the safe distance 0.300 m" in reason
    assert rig.sup.engage_failures(rig.now)  # the same list, for a monitor


def test_fresh_supervisor_refuses_naming_every_missing_stream() -> None:
    sup = Supervisor(make_params(), T0)
    reason = sup.request(Mode.AUTO, T0 + 1.0).reply.reason
    for code in ("ECU_STATUS_TIMEOUT", "GNSS_STALE", "ATTITUDE_STALE", "STEER_REQUEST_STALE",
                 "NAV_STATE_STALE", "SERVICE_LOST:gnss", "SERVICE_LOST:bridge-can"):
        assert code in reason
    assert "never received" in reason


def test_request_auto_while_in_auto_is_accepted_without_change() -> None:
    rig = engaged()
    out = rig.sup.request(Mode.AUTO, rig.now)
    assert out.reply.accepted and out.reply.reason == "already in auto" and not out.mode_changed


def test_engage_hands_off_band_is_configurable() -> None:
    rig = Rig.create(engage_torque_max_mv=400.0)
    rig.status = status(torque_mv=350.0)
    rig.run(0.1)
    assert rig.sup.request(Mode.AUTO, rig.now).reply.accepted


# -- trips ------------------------------------------------------------------------------


def assert_tripped(rig: Rig, outputs: list[Outputs], code: str) -> None:
    assert rig.sup.mode is Mode.MANUAL
    changed = [o for o in outputs if o.mode_changed]
    assert len(changed) == 1, "exactly one drop to manual"
    assert changed[0].mode.mode is Mode.MANUAL and changed[0].mode.grant_until is None
    assert code in changed[0].mode.reason and changed[0].mode.reason.startswith("trip: ")
    raised = [a for o in changed for a in o.alarms if a.code == code]
    assert raised and raised[0].active and raised[0].latched and raised[0].severity.value == "critical"
    (mode_event,) = events(changed, EventKind.MODE)
    assert mode_event["to"] == "manual" and code in mode_event["codes"]
    assert any(e["code"] == code and e["latched"] for e in events(changed, EventKind.ALARM))


@pytest.mark.parametrize("torque_mv", [800.5, -800.5, 1500.0, -4000.0])
def test_torque_beyond_threshold_trips(torque_mv: float) -> None:
    rig = engaged()
    rig.status = status(mode=Mode.AUTO, torque_mv=torque_mv)
    out = rig.feed()
    assert_tripped(rig, out, AlarmCode.TORQUE_OVERRIDE.value)


@pytest.mark.parametrize("torque_mv", [800.0, -800.0, 799.9, 0.0, -150.0])
def test_torque_at_or_within_threshold_does_not_trip(torque_mv: float) -> None:
    """Decision: "beyond ±800 mV" is strict; exactly ±800 mV keeps auto."""
    rig = engaged()
    rig.status = status(mode=Mode.AUTO, torque_mv=torque_mv)
    rig.run(1.0)
    assert rig.sup.mode is Mode.AUTO


def test_torque_trip_is_decided_by_the_status_call_itself() -> None:
    """The shell reads the mode right after on_steer_status: no tick needed."""
    rig = engaged()
    rig.now += 0.001
    out = rig.sup.on_steer_status(status(mode=Mode.AUTO, torque_mv=900.0, counter=rig.counter + 1), rig.now)
    assert out.mode_changed and rig.sup.mode_message().mode is Mode.MANUAL
    assert rig.sup.mode_message().grant_until is None


@pytest.mark.parametrize(
    ("mutation", "code"),
    [
        ("link_down", AlarmCode.ECU_LINK_DOWN.value),
        ("ecu_fault", AlarmCode.ECU_FAULT.value),
        ("no_torque", AlarmCode.TORQUE_UNAVAILABLE.value),
        ("gnss_single", AlarmCode.GNSS_NOT_RTK_FIXED.value),
        ("nav_not_ready", AlarmCode.NAV_NOT_READY.value),
        ("nav_done", AlarmCode.NAV_NOT_READY.value),
        ("xte_left", AlarmCode.XTE_BEYOND_SAFE_DISTANCE.value),
        ("xte_right", AlarmCode.XTE_BEYOND_SAFE_DISTANCE.value),
        ("too_fast", AlarmCode.SPEED_OUT_OF_RANGE.value),
    ],
)
def test_value_trips(mutation: str, code: str) -> None:
    rig = engaged()
    setters = {
        "link_down": lambda: setattr(rig, "status", status(mode=Mode.AUTO, link_ok=False)),
        "ecu_fault": lambda: setattr(rig, "status", status(mode=Mode.AUTO, faults=("over_current",))),
        "no_torque": lambda: setattr(rig, "status", status(mode=Mode.AUTO, torque_mv=None)),
        "gnss_single": lambda: setattr(rig, "fix", fix(GgaFixQuality.DGPS)),
        "nav_not_ready": lambda: setattr(rig, "nav", nav(ready=False)),
        "nav_done": lambda: setattr(rig, "nav", nav(done=True)),
        "xte_left": lambda: setattr(rig, "nav", nav(xte_m=0.31)),
        "xte_right": lambda: setattr(rig, "nav", nav(xte_m=-0.31)),
        "too_fast": lambda: setattr(rig, "fix", fix(speed_mps=4.01)),
    }
    setters[mutation]()
    out = rig.feed()  # one message is enough: no grace for these
    assert_tripped(rig, out, code)


def test_xte_exactly_at_safe_distance_does_not_trip() -> None:
    rig = engaged()
    rig.nav = nav(xte_m=-0.3)
    rig.run(1.0)
    assert rig.sup.mode is Mode.AUTO


@pytest.mark.parametrize(
    ("stop", "code", "limit_s"),
    [
        ("status", AlarmCode.ECU_STATUS_TIMEOUT.value, 0.2),
        ("fix", AlarmCode.GNSS_STALE.value, 0.3),
        ("steer_request", AlarmCode.STEER_REQUEST_STALE.value, 0.3),
        ("nav", AlarmCode.NAV_STATE_STALE.value, 0.3),
    ],
)
def test_silence_trips_on_the_timer_alone(stop: str, code: str, limit_s: float) -> None:
    """No message arrives: tick() finds the deadline (docs/design.md: 200 ms status,
    3 periods for the 10 Hz streams)."""
    rig = engaged()
    last = rig.now
    rig.feed()
    # Keep the other streams alive by hand, without the stopped one.
    s = rig.sup
    t = last
    while t < last + limit_s - 0.03:
        t += 0.01
        if stop != "fix":
            s.on_fix(fix(), t)
        if stop != "nav":
            s.on_nav_state(nav(), t)
        if stop != "steer_request":
            s.on_steer_request(t)
        s.on_heading(HEADING, t)
        if stop != "status":
            rig.counter = (rig.counter + 1) % 16
            s.on_steer_status(status(mode=Mode.AUTO, counter=rig.counter), t)
        assert s.tick(t).mode.mode is Mode.AUTO, t - last
    out = s.tick(last + limit_s + 0.005)
    assert_tripped(rig, [out], code)


@pytest.mark.parametrize(("period_s", "periods"), [(0.1, 3.0), (0.2, 2.0), (0.05, 5.0)])
def test_gnss_staleness_is_a_multiple_of_its_period(period_s: float, periods: float) -> None:
    rig = engaged(gnss_period_s=period_s, stale_periods=periods)
    rig.fix = None
    last_fix = rig.now
    rig.sup.on_fix(fix(), last_fix)
    limit = period_s * periods
    rig.run(limit - 0.02, step_s=0.01)
    assert rig.sup.mode is Mode.AUTO
    out = rig.run(0.04, step_s=0.01)
    assert_tripped(rig, out, AlarmCode.GNSS_STALE.value)


def test_attitude_stale_needs_every_heading_source_gone() -> None:
    rig = engaged()
    rig.attitude = False  # the dual-antenna heading alone keeps auto
    rig.run(1.0)
    assert rig.sup.mode is Mode.AUTO
    rig.heading = False
    out = rig.run(0.4)
    assert_tripped(rig, out, AlarmCode.ATTITUDE_STALE.value)


def test_compass_staleness_uses_the_compass_period() -> None:
    rig = Rig.create()  # the compass the only heading source; 20 Hz: stale after 3 x 50 ms
    rig.heading = False
    rig.run(0.1)
    rig.engage()
    rig.run(0.5)
    rig.attitude = False
    t0 = rig.now
    assert rig.sup.tick(t0 + 0.14).mode.mode is Mode.AUTO
    out = rig.sup.tick(t0 + 0.16)
    assert_tripped(rig, [out], AlarmCode.ATTITUDE_STALE.value)


def test_invalid_dual_antenna_heading_is_no_heading() -> None:
    rig = engaged()
    rig.attitude = False
    rig.heading = False
    out = []
    for _ in range(20):
        rig.now += 0.02
        out.append(rig.sup.on_heading(GnssHeading(stamp=T0, heading_deg=1.0, quality=0), rig.now))
        out.extend(rig.feed())
    assert_tripped(rig, out, AlarmCode.ATTITUDE_STALE.value)


def test_frozen_counter_trips_like_a_stale_status() -> None:
    """protocol-can.md: a counter that does not move is a frozen ECU."""
    rig = engaged()
    rig.freeze_counter = True
    out = rig.run(0.15)
    assert rig.sup.mode is Mode.AUTO
    out = rig.run(0.1)
    assert_tripped(rig, out, AlarmCode.ECU_COUNTER_FROZEN.value)


def test_status_without_counter_counts_as_progress() -> None:
    rig = engaged()
    rig.status = status(mode=Mode.AUTO, counter=None)
    rig.run(1.0)
    assert rig.sup.mode is Mode.AUTO


def test_ecu_mode_mismatch_tolerated_only_during_the_settle_time() -> None:
    rig = Rig.create(ecu_settle_s=0.3)
    rig.run(0.1)
    rig.status = status(mode=Mode.MANUAL)  # the ECU never follows
    rig.engage()
    out = rig.run(0.28)
    assert rig.sup.mode is Mode.AUTO
    out = rig.run(0.04)
    assert_tripped(rig, out, AlarmCode.ECU_MODE_MISMATCH.value)


def test_ecu_leaving_auto_after_the_settle_time_trips() -> None:
    rig = engaged()
    rig.status = status(mode=Mode.MANUAL)
    out = rig.feed()
    assert_tripped(rig, out, AlarmCode.ECU_MODE_MISMATCH.value)


def test_ecu_still_in_auto_long_after_a_trip_raises_an_alarm() -> None:
    """The second line failed (bridge kept sending auto without a grant)."""
    rig = engaged()
    rig.sup.request(Mode.MANUAL, rig.now)
    rig.status = status(mode=Mode.AUTO)
    out = rig.run(0.45)  # within grant TTL + settle: the ECU may lag
    assert AlarmCode.ECU_MODE_MISMATCH.value not in alarm_codes(out)
    out = rig.run(0.1)
    (alarm,) = [a for o in out for a in o.alarms if a.code == AlarmCode.ECU_MODE_MISMATCH.value]
    assert alarm.active and alarm.latched and rig.sup.mode is Mode.MANUAL
    assert rig.sup.engage_failures(rig.now)


def test_rtk_float_grace_timing() -> None:
    rig = engaged(rtk_float_grace_s=2.0)
    rig.fix = fix(FLOAT)
    rig.now += 0.02
    rig.feed()
    rig.run(1.96)
    assert rig.sup.mode is Mode.AUTO
    # Back to fixed resets the grace; a new float run gets the whole grace again.
    rig.fix = fix(FIXED)
    rig.run(0.1)
    rig.fix = fix(FLOAT)
    rig.now += 0.02
    rig.feed()
    float_since = rig.now
    rig.run(1.96)
    assert rig.sup.mode is Mode.AUTO
    # No new fix: the grace runs out on the timer alone (the last fix still fresh).
    assert rig.sup.tick(float_since + 1.99).mode.mode is Mode.AUTO
    out = rig.sup.tick(float_since + 2.01)
    assert_tripped(rig, [out], AlarmCode.GNSS_FLOAT_GRACE_EXCEEDED.value)
    assert "RTK float for 2.010 s (grace 2.000 s)" in out.mode.reason


def test_float_grace_boundary_is_the_navigators() -> None:
    """One boundary (protocol.safety.within_grace): tolerated while float has lasted
    less than the grace; at exactly the grace the supervisor trips (the navigator
    refuses at the same instant: test_nav_controllers)."""
    rig = engaged(rtk_float_grace_s=2.0)
    rig.fix = fix(FLOAT)
    rig.now += 0.02
    rig.feed()
    float_since = rig.now
    rig.run(1.96)
    assert rig.sup.tick(float_since + 1.9999).mode.mode is Mode.AUTO
    out = rig.sup.tick(float_since + 2.0)
    assert_tripped(rig, [out], AlarmCode.GNSS_FLOAT_GRACE_EXCEEDED.value)


def test_zero_float_grace_trips_on_the_first_float_fix_after_it() -> None:
    rig = engaged(rtk_float_grace_s=0.0)
    rig.fix = fix(FLOAT)
    out = rig.run(0.04)
    assert_tripped(rig, out, AlarmCode.GNSS_FLOAT_GRACE_EXCEEDED.value)


def test_low_speed_tolerated_for_its_grace_then_trips() -> None:
    rig = engaged(low_speed_grace_s=1.0)
    rig.fix = fix(speed_mps=0.02)
    rig.run(0.98)
    assert rig.sup.mode is Mode.AUTO
    out = rig.run(0.06)
    assert_tripped(rig, out, AlarmCode.SPEED_OUT_OF_RANGE.value)


def test_required_service_lost_trips() -> None:
    rig = engaged()
    rig.now += 0.005
    out = rig.sup.on_liveliness("steering", False, rig.now)
    assert_tripped(rig, [out], service_lost_code("steering"))


def test_unrequired_service_lost_does_not_trip() -> None:
    rig = engaged()
    rig.sup.on_liveliness("monitor", False, rig.now)
    rig.run(0.5)
    assert rig.sup.mode is Mode.AUTO


def test_router_loss_trips_naming_every_service() -> None:
    """docs/design.md: a killed router looks like every service dying at once."""
    rig = engaged()
    out = [rig.sup.on_liveliness(name, False, rig.now + 0.002) for name in rig.sup.params.required_services]
    assert rig.sup.mode is Mode.MANUAL
    assert sum(o.mode_changed for o in out) == 1
    # The trip's alarm names the first loss; the rest happened in manual (no
    # trip, so no alarm) and show in the refusal of an engage.
    assert [a.code for a in rig.sup.alarms()] == [service_lost_code("gnss")]
    reason = rig.sup.request(Mode.AUTO, rig.now + 0.003).reply.reason
    assert all(service_lost_code(n) in reason for n in rig.sup.params.required_services)


def test_simultaneous_causes_raise_one_alarm_each_in_one_trip() -> None:
    rig = engaged()
    rig.now += 0.01
    out = rig.sup.tick(rig.now + 0.5)  # every stream silent at once
    assert out.mode_changed and rig.sup.mode is Mode.MANUAL
    assert {"ECU_STATUS_TIMEOUT", "GNSS_STALE", "ATTITUDE_STALE", "STEER_REQUEST_STALE",
            "NAV_STATE_STALE"} <= alarm_codes(out)
    (mode_event,) = events(out, EventKind.MODE)
    assert len(mode_event["codes"]) == len(alarm_codes(out))


# -- latching, acknowledgement, re-engage ------------------------------------------------


def test_reengage_needs_a_new_request_after_the_cause_cleared() -> None:
    rig = engaged()
    rig.status = status(mode=Mode.AUTO, torque_mv=-950.0)
    rig.feed()
    assert rig.sup.mode is Mode.MANUAL
    refused = rig.sup.request(Mode.AUTO, rig.now)
    assert not refused.reply.accepted and "TORQUE_OVERRIDE" in refused.reply.reason
    rig.status = None  # the driver lets go
    rig.run(2.0)
    assert rig.sup.mode is Mode.MANUAL, "the refused request must not be remembered"
    out = rig.sup.request(Mode.AUTO, rig.now)
    assert out.reply.accepted and rig.sup.mode is Mode.AUTO
    assert out.mode.seq == 3  # engage, trip, engage


def test_trip_alarm_stays_latched_after_the_cause_clears() -> None:
    rig = engaged()
    rig.nav = nav(xte_m=0.5)
    rig.feed()
    code = AlarmCode.XTE_BEYOND_SAFE_DISTANCE.value
    rig.nav = nav()
    out = rig.run(0.1)
    changes = [a for o in out for a in o.alarms if a.code == code]
    assert len(changes) == 1 and not changes[0].active and changes[0].latched
    (alarm,) = rig.sup.alarms()
    assert alarm.code == code and alarm.latched and not alarm.active
    # Acknowledge with a manual request: the alarm is gone.
    ack = rig.sup.request(Mode.MANUAL, rig.now, "operator")
    assert ack.reply.accepted and "1 alarm(s) acknowledged" in ack.reply.reason
    (cleared,) = ack.alarms
    assert cleared.code == code and not cleared.active and not cleared.latched
    assert rig.sup.alarms() == ()
    assert [e["code"] for e in events(ack, EventKind.ALARM)] == [code]


def test_acknowledged_alarm_stays_active_until_the_cause_clears() -> None:
    rig = engaged()
    rig.nav = nav(ready=False)
    rig.feed()
    ack = rig.sup.request(Mode.MANUAL, rig.now)
    (a,) = ack.alarms
    assert a.active and not a.latched
    out = rig.run(0.2)
    assert not alarm_codes(out)  # unchanged while the cause persists
    rig.nav = nav()
    out = rig.run(0.1)
    (gone,) = [al for o in out for al in o.alarms]
    assert not gone.active and not gone.latched and rig.sup.alarms() == ()


def test_cause_returning_in_manual_reactivates_a_latched_alarm_without_new_alarms() -> None:
    rig = engaged()
    rig.nav = nav(xte_m=0.4)
    rig.feed()
    rig.nav = nav()
    rig.run(0.1)
    rig.fix = fix(GgaFixQuality.GPS)  # not an alarm in manual: no trip
    rig.nav = nav(xte_m=0.4)
    out = rig.run(0.1)
    changes = [a for o in out for a in o.alarms]
    assert [(a.code, a.active, a.latched) for a in changes] == [("XTE_BEYOND_SAFE_DISTANCE", True, True)]


def test_successful_engage_clears_latched_alarms() -> None:
    rig = engaged()
    rig.sup.on_liveliness("gnss", False, rig.now + 0.001)
    rig.sup.on_liveliness("gnss", True, rig.now + 0.002)
    rig.run(0.1)
    (latched,) = rig.sup.alarms()
    assert latched.latched and not latched.active
    out = rig.sup.request(Mode.AUTO, rig.now)
    assert out.reply.accepted and rig.sup.alarms() == ()
    (cleared,) = out.alarms
    assert not cleared.latched and not cleared.active
    assert [e.kind for e in out.events] == ["engage_request", "mode", "alarm"]


def test_manual_request_in_auto_drops_without_an_alarm() -> None:
    rig = engaged()
    out = rig.sup.request(Mode.MANUAL, rig.now, "driver")
    assert out.mode_changed and rig.sup.mode is Mode.MANUAL and not out.alarms
    assert out.mode.reason == "manual requested by driver"
    assert out.mode.grant_until is None


# -- the grant ----------------------------------------------------------------------------


def test_grant_advances_with_ticks_and_is_none_in_manual() -> None:
    rig = engaged(grant_ttl_s=0.15)
    grants = []
    for _ in range(5):
        rig.now += 0.02
        rig.feed()
        grants.append(rig.sup.tick(rig.now).mode.grant_until)
    assert grants == sorted(grants) and len(set(grants)) == 5
    assert grants[-1] == pytest.approx(rig.now + 0.15)
    rig.sup.request(Mode.MANUAL, rig.now)
    assert rig.sup.tick(rig.now + 0.01).mode.grant_until is None


def test_grant_is_not_stretched_by_reading_late() -> None:
    """mode_message() runs the grant from the last check, not from the reader's time."""
    rig = engaged()
    checked = rig.now
    assert rig.sup.mode_message().grant_until == pytest.approx(checked + 0.2)
    assert rig.sup.mode_message().stamp == checked


def test_time_going_backwards_does_not_undo_a_check() -> None:
    rig = engaged()
    rig.sup.tick(rig.now + 0.1)
    out = rig.sup.on_steer_request(rig.now)  # an older receipt time
    assert out.mode.stamp == pytest.approx(rig.now + 0.1)


# -- vehicle kinds and config ----------------------------------------------------------------


def test_tracked_vehicle_needs_no_torque_but_a_fresh_status() -> None:
    rig = engaged(VehicleKind.TRACKED)
    rig.status = status(mode=Mode.AUTO, torque_mv=None)
    rig.run(1.0)
    assert rig.sup.mode is Mode.AUTO
    rig.status = status(mode=Mode.AUTO, torque_mv=5000.0)  # meaningless there
    rig.run(0.2)
    assert rig.sup.mode is Mode.AUTO
    out = rig.sup.tick(rig.now + 0.25)
    assert_tripped(rig, [out], AlarmCode.ECU_STATUS_TIMEOUT.value)


def test_tracked_vehicle_requires_the_compass_service() -> None:
    rig = engaged(VehicleKind.TRACKED)
    out = rig.sup.on_liveliness("compass", False, rig.now + 0.001)
    assert_tripped(rig, [out], service_lost_code("compass"))


def test_params_from_the_vehicle_configs() -> None:
    orchard = SupervisorParams.from_config(load_vehicle_config(REPO / "deploy/vehicles/orchard-sprayer.toml"))
    assert orchard.kind is VehicleKind.TRACKED and not orchard.has_torque_sensor
    assert orchard.max_speed_mps == 1.7 and orchard.safe_distance_m == 0.3
    assert orchard.gnss_period_s == pytest.approx(0.1) and orchard.attitude_period_s == pytest.approx(0.05)
    assert orchard.required_services == DEFAULT_REQUIRED_SERVICES[VehicleKind.TRACKED]
    tractor = SupervisorParams.from_config(load_vehicle_config(REPO / "deploy/vehicles/tractor.toml"))
    assert tractor.has_torque_sensor and tractor.torque_threshold_mv == 800.0
    custom = vehicle_config_from_dict({
        "vehicle": {"id": "t1", "kind": "wheeled"},
        "gnss": {"rate_hz": 5.0},
        "supervisor": {"required_services": ["gnss", "bridge-can"], "ecu_settle_s": 0.5},
    })
    params = SupervisorParams.from_config(custom)
    assert params.required_services == ("gnss", "bridge-can")
    assert params.gnss_period_s == pytest.approx(0.2) and params.ecu_settle_s == 0.5


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"min_speed_mps": 2.0, "max_speed_mps": 1.0}, "min_speed_mps"),
        ({"engage_torque_max_mv": 900.0}, "engage_torque_max_mv"),
    ],
)
def test_inconsistent_thresholds_are_refused(section: dict, key: str) -> None:
    # The rule is the config's (SupervisorConfig): refused when the file is read.
    with pytest.raises(ConfigError, match=rf"^v\.toml: supervisor\.{key} = "):
        vehicle_config_from_dict({"vehicle": {"id": "t1", "kind": "wheeled"}, "supervisor": section}, source="v.toml")


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"ecu_settle_s": -1.0}, "supervisor.ecu_settle_s"),
        ({"required_services": ["bad name"]}, "supervisor.required_services"),
        ({"max_speed_mps": 0.0}, "supervisor.max_speed_mps"),
    ],
)
def test_config_range_checks(section: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        vehicle_config_from_dict({"vehicle": {"id": "t1", "kind": "wheeled"}, "supervisor": section})


# -- lifecycle events ---------------------------------------------------------------------


def test_start_reports_how_the_last_run_ended() -> None:
    sup = Supervisor(make_params(), T0)
    out = sup.start(T0, LastRun.CRASH, Mode.AUTO, torn_last_line=True)
    assert sup.mode is Mode.MANUAL and out.mode.reason == "start (last run: crash in auto)"
    (detail,) = events(out, EventKind.START)
    assert detail == {"last_run": "crash", "last_mode": "auto", "torn_last_line": True}


def test_shutdown_drops_to_manual_and_is_the_last_event() -> None:
    rig = engaged()
    out = rig.sup.shutdown(rig.now)
    assert rig.sup.mode is Mode.MANUAL and out.mode_changed
    assert [e.kind for e in out.events] == ["mode", "shutdown"]
    assert out.events[-1].detail == {"mode_before": "auto"}


def test_every_mode_change_and_alarm_change_is_an_event() -> None:
    rig = engaged()
    outputs = rig.run(0.2)
    rig.status = status(mode=Mode.AUTO, torque_mv=1000.0)
    outputs += rig.feed()
    rig.status = None
    outputs += rig.run(0.1)
    outputs.append(rig.sup.request(Mode.MANUAL, rig.now))
    outputs += rig.run(0.1)
    outputs.append(rig.sup.request(Mode.AUTO, rig.now))
    assert sum(o.mode_changed for o in outputs) == len([e for o in outputs for e in o.events if e.kind == "mode"])
    assert sum(len(o.alarms) for o in outputs) == len(events(outputs, EventKind.ALARM))
    assert len(events(outputs, EventKind.ENGAGE_REQUEST)) == 2


# -- speed of the decision -------------------------------------------------------------------


def test_status_decision_takes_microseconds() -> None:
    rig = engaged()
    sup, t = rig.sup, rig.now
    msgs = [status(mode=Mode.AUTO, counter=i % 16) for i in range(1000)]
    began = time.perf_counter()
    for i, msg in enumerate(msgs):
        sup.on_steer_status(msg, t + i * 1e-4)
        sup.mode_message()
    per_call_s = (time.perf_counter() - began) / len(msgs)
    assert sup.mode is Mode.AUTO
    assert per_call_s < 200e-6, f"{per_call_s * 1e6:.1f} us per status"  # typically ~10 us


# -- the invariant ----------------------------------------------------------------------------


class RuleModel:
    """An independent statement of the trip rules, fed the same inputs."""

    def __init__(self, p: SupervisorParams, now: float) -> None:
        self.p = p
        self.last: dict[str, float] = {}
        self.fix: GnssFix | None = None
        self.float_start: float | None = None
        self.slow_start: float | None = None
        self.nav: NavState | None = None
        self.status: SteerStatus | None = None
        self.counter_moved: float | None = None
        self.alive: dict[str, bool] = {}
        self.engaged_at = now

    def see(self, stream: str, now: float, value: object = None) -> None:
        self.last[stream] = now
        if stream == "fix":
            assert isinstance(value, GnssFix)
            self.float_start = (self.float_start if self.fix is not None and self.fix.quality == FLOAT
                                and self.float_start is not None else now) if value.quality == FLOAT else None
            slow = value.speed_mps is None or value.speed_mps < self.p.min_speed_mps
            self.slow_start = (self.slow_start or now) if slow else None
            self.fix = value
        elif stream == "nav":
            self.nav = value  # type: ignore[assignment]
        elif stream == "status":
            assert isinstance(value, SteerStatus)
            if self.status is None or value.counter is None or value.counter != self.status.counter:
                self.counter_moved = now
            self.status = value

    def stale(self, stream: str, now: float, limit: float) -> bool:
        return stream not in self.last or now - self.last[stream] > limit

    def violations(self, now: float) -> list[str]:
        p, bad = self.p, []
        k = p.stale_periods
        if self.stale("status", now, p.status_timeout_s):
            bad.append("status stale")
        elif self.counter_moved is None or now - self.counter_moved > p.status_timeout_s:
            bad.append("counter frozen")
        else:
            s = self.status
            assert s is not None
            if not s.link_ok or s.faults:
                bad.append("ecu unhealthy")
            if s.mode is not Mode.AUTO and now - self.engaged_at > p.ecu_settle_s:
                bad.append("ecu mode")
            if p.kind is VehicleKind.WHEELED and (s.torque_mv is None or abs(s.torque_mv) > p.torque_threshold_mv):
                bad.append("torque")
        if self.stale("fix", now, k * p.gnss_period_s):
            bad.append("gnss stale")
        else:
            assert self.fix is not None
            if self.fix.quality not in (FIXED, FLOAT):
                bad.append("not rtk")
            if self.fix.quality == FLOAT and now - self.float_start > p.rtk_float_grace_s:
                bad.append("float too long")
            if self.fix.speed_mps is not None and self.fix.speed_mps > p.max_speed_mps:
                bad.append("too fast")
            if self.slow_start is not None and now - self.slow_start > p.low_speed_grace_s:
                bad.append("too slow")
        if self.stale("heading", now, k * p.heading_period_s) and self.stale("attitude", now, k * p.attitude_period_s):
            bad.append("no heading")
        if self.stale("steer_request", now, k * p.steer_request_period_s):
            bad.append("steer request stale")
        if self.stale("nav", now, k * p.nav_period_s):
            bad.append("nav stale")
        else:
            assert self.nav is not None
            if not self.nav.ready or self.nav.done or abs(self.nav.xte_m) > p.safe_distance_m:
                bad.append("nav")
        bad += [f"lost {n}" for n in p.required_services if not self.alive.get(n, False)]
        return bad


class Checked:
    """A supervisor and the rule model fed the same inputs; every output is checked:
    never auto while a rule is broken, a grant exactly while in auto, auto entered
    only by an accepted auto request."""

    def __init__(self, rig: Rig) -> None:
        self.sup = rig.sup
        self.model = RuleModel(rig.sup.params, rig.now)
        self.counter = rig.counter
        self.auto_calls = 0
        for name in rig.sup.params.required_services:
            self.model.alive[name] = True
        # The rig's last feed, at rig.now, as the model would have seen it.
        for stream, value in (("fix", fix()), ("heading", None), ("attitude", None), ("nav", nav()),
                              ("steer_request", None), ("status", status(mode=Mode.AUTO, counter=rig.counter))):
            self.model.see(stream, rig.now, value)

    def check(self, out: Outputs, now: float) -> None:
        sup, model = self.sup, self.model
        if out.mode_changed and out.mode.mode is Mode.AUTO:
            model.engaged_at = now
        if out.mode_changed and out.mode.reason.startswith("trip: "):
            event("tripped on " + out.mode.reason.split(": ")[1])
        if sup.mode is Mode.AUTO:
            self.auto_calls += 1
            assert model.violations(now) == [], "auto while a trip condition holds"
            assert out.mode.grant_until == pytest.approx(now + sup.params.grant_ttl_s)
        else:
            assert out.mode.grant_until is None
        assert all(a.active or a.latched for a in sup.alarms())

    def fix(self, msg: GnssFix, now: float) -> None:
        self.model.see("fix", now, msg)
        self.check(self.sup.on_fix(msg, now), now)

    def heading(self, now: float) -> None:
        self.model.see("heading", now)
        self.check(self.sup.on_heading(HEADING, now), now)

    def attitude(self, now: float) -> None:
        self.model.see("attitude", now)
        self.check(self.sup.on_attitude(ATTITUDE, now), now)

    def nav(self, msg: NavState, now: float) -> None:
        self.model.see("nav", now, msg)
        self.check(self.sup.on_nav_state(msg, now), now)

    def steer_request(self, now: float) -> None:
        self.model.see("steer_request", now)
        self.check(self.sup.on_steer_request(now), now)

    def status(self, msg: SteerStatus, now: float) -> None:
        self.model.see("status", now, msg)
        self.check(self.sup.on_steer_status(msg, now), now)

    def live(self, service: str, alive: bool, now: float) -> None:
        self.model.alive[service] = alive
        self.check(self.sup.on_liveliness(service, alive, now), now)

    def request(self, mode: Mode, now: float) -> None:
        was = self.sup.mode
        out = self.sup.request(mode, now)
        assert out.reply is not None and out.reply.mode is self.sup.mode
        if was is Mode.MANUAL and self.sup.mode is Mode.AUTO:
            assert out.reply.accepted and mode is Mode.AUTO
        self.check(out, now)

    def tick(self, now: float) -> None:
        self.check(self.sup.tick(now), now)

    def healthy(self, now: float) -> None:
        self.counter = (self.counter + 1) % 16
        self.fix(fix(), now)
        self.heading(now)
        self.attitude(now)
        self.nav(nav(), now)
        self.steer_request(now)
        self.status(status(mode=self.sup.mode, counter=self.counter), now)


MOSTLY_TRUE = st.sampled_from([True, True, True, False])
MOSTLY_FALSE = st.sampled_from([False, False, False, True])
SERVICES = st.sampled_from(["gnss", "navigator", "steering", "bridge-can", "monitor"])
TORQUES = st.sampled_from([0.0, 150.0, 800.0, -800.0, 800.1, -2000.0, None])
XTES = st.sampled_from([0.0, 0.1, 0.3, -0.3, 0.31, -0.5])
QUALITIES = st.sampled_from([FIXED, FLOAT, GgaFixQuality.GPS])
SPEEDS = st.sampled_from([1.0, 0.1, 0.05, 4.0, 4.5, None])

# Arbitrary interleavings: one input per step, any gap between inputs.
DT = st.sampled_from([0.0, 0.005, 0.01, 0.02, 0.02, 0.02, 0.02, 0.05, 0.1, 0.15, 0.19, 0.21, 0.31, 1.1, 2.05])
HEALTHY = st.tuples(st.just("healthy"))
OPS = st.one_of(
    HEALTHY, HEALTHY, HEALTHY, HEALTHY,
    st.tuples(st.just("request"), st.sampled_from([Mode.AUTO, Mode.AUTO, Mode.MANUAL])),
    st.tuples(st.just("fix"), QUALITIES, SPEEDS),
    st.tuples(st.just("heading")),
    st.tuples(st.just("attitude")),
    st.tuples(st.just("nav"), MOSTLY_TRUE, MOSTLY_FALSE, XTES),
    st.tuples(st.just("steer_request")),
    st.tuples(st.just("status"), st.sampled_from([Mode.AUTO, Mode.MANUAL]), TORQUES,
              st.sampled_from([(), (), ("over_current",)]), st.sampled_from([1, 1, 0]), MOSTLY_TRUE),
    st.tuples(st.just("live"), SERVICES, MOSTLY_TRUE),
    st.tuples(st.just("tick")),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(DT, OPS), min_size=10, max_size=80))
def test_never_in_auto_while_a_trip_condition_holds(steps: list) -> None:
    rig = engaged()
    c = Checked(rig)
    now = rig.now
    c.healthy(now)
    for dt, op in steps:
        now += dt
        kind, args = op[0], op[1:]
        if kind == "healthy":
            c.healthy(now)
        elif kind == "fix":
            c.fix(fix(*args), now)
        elif kind == "nav":
            c.nav(nav(ready=args[0], done=args[1], xte_m=args[2]), now)
        elif kind == "status":
            c.counter = (c.counter + args[3]) % 16
            c.status(status(mode=args[0], torque_mv=args[1], faults=args[2], counter=c.counter,
                            link_ok=args[4]), now)
        elif kind == "live":
            c.live(args[0], args[1], now)
        elif kind == "request":
            c.request(args[0], now)
        elif kind in ("heading", "attitude", "steer_request", "tick"):
            getattr(c, kind)(now)


@dataclass
class World:
    """What a vehicle is doing; fed to the supervisor at the streams' rates."""

    quality: int = FIXED
    speed_mps: float | None = 1.0
    fix_on: bool = True
    heading_on: bool = True
    attitude_on: bool = True
    nav_on: bool = True
    nav: NavState = field(default_factory=nav)
    steer_on: bool = True
    status_on: bool = True
    ecu: str = "follow"  # follow the supervisor's mode, or stuck in "auto" / "manual"
    torque_mv: float | None = 0.0
    faults: tuple[str, ...] = ()
    link_ok: bool = True
    counter_frozen: bool = False


def _flag(name: str) -> st.SearchStrategy:
    """Switch a world flag, mostly to its faulty side (a stream stops, a link drops)."""
    faulty = name == "counter_frozen"
    return st.tuples(st.just(name), st.sampled_from([faulty, faulty, not faulty]))


# One branch per kind of change, so each is drawn often enough.
CHANGES = st.one_of(
    st.tuples(st.just("heal")),
    st.tuples(st.just("heal")),
    st.tuples(st.just("request"), st.sampled_from([Mode.AUTO, Mode.AUTO, Mode.MANUAL])),
    st.tuples(st.just("request"), st.just(Mode.AUTO)),
    st.tuples(st.just("request"), st.just(Mode.AUTO)),
    st.tuples(st.just("none")),
    st.tuples(st.just("quality"), QUALITIES),
    st.tuples(st.just("speed_mps"), SPEEDS),
    *(_flag(name) for name in ("fix_on", "heading_on", "attitude_on", "nav_on", "steer_on", "status_on",
                               "link_ok", "counter_frozen")),
    st.tuples(st.just("nav"), st.builds(nav, xte_m=XTES, ready=MOSTLY_TRUE, done=MOSTLY_FALSE)),
    st.tuples(st.just("ecu"), st.sampled_from(["follow", "auto", "manual"])),
    st.tuples(st.just("torque_mv"), TORQUES),
    st.tuples(st.just("faults"), st.sampled_from([(), ("sensor_fault",)])),
    st.tuples(st.just("live"), SERVICES, st.booleans()),
)
DURATIONS = st.sampled_from([0.0, 0.02, 0.06, 0.1, 0.16, 0.2, 0.3, 0.5, 1.0, 2.1])


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(CHANGES, DURATIONS), min_size=5, max_size=30))
def test_sustained_conditions_never_leave_it_in_auto(steps: list) -> None:
    """The same invariant with conditions that last (float for seconds, a slow
    vehicle, an ECU stuck in manual), the streams at their own rates."""
    # Short graces, so that the sequences reach their ends.
    rig = engaged(rtk_float_grace_s=0.5, low_speed_grace_s=0.4)
    c = Checked(rig)
    world = World()
    now = rig.now
    for change, duration_s in steps:
        name, args = change[0], change[1:]
        if name == "heal":
            alive = {n: True for n in c.sup.params.required_services}
            for service, up in alive.items():
                if not c.model.alive.get(service, False):
                    c.live(service, up, now)
            world = World()
        elif name == "request":
            c.request(args[0], now)
        elif name == "live":
            c.live(args[0], args[1], now)
        elif name != "none":
            setattr(world, name, args[0])
        end = now + duration_s
        while now < end - 1e-9:
            now += 0.02  # the 50 Hz rhythm; the 10 Hz streams every fifth step
            step = round((now - rig.now) / 0.02)
            if step % 5 == 0:
                if world.fix_on:
                    c.fix(fix(world.quality, world.speed_mps), now)
                if world.heading_on:
                    c.heading(now)
                if world.nav_on:
                    c.nav(world.nav, now)
                if world.steer_on:
                    c.steer_request(now)
            if world.attitude_on and step % 2 == 0:
                c.attitude(now)
            if world.status_on:
                if not world.counter_frozen:
                    c.counter = (c.counter + 1) % 16
                mode = c.sup.mode if world.ecu == "follow" else Mode(world.ecu)
                c.status(status(mode=mode, torque_mv=world.torque_mv, faults=world.faults, counter=c.counter,
                                link_ok=world.link_ok), now)
            c.tick(now)
    event("calls in auto: " + ("0" if not c.auto_calls else "<100" if c.auto_calls < 100 else "100+"))


def test_an_unwritable_event_log_trips_refuses_engage_and_recovers() -> None:
    """docs/safety.md "Event log": auto only while every decision can be recorded."""
    rig = engaged()
    out = rig.sup.on_event_log("No space left on device", rig.now)
    assert_tripped(rig, [out], AlarmCode.EVENT_LOG_FAILED.value)
    rig.run(0.1)
    refused = rig.sup.request(Mode.AUTO, rig.now, "test").reply
    assert refused is not None and not refused.accepted and "event log not writable" in refused.reason
    rig.sup.on_event_log(None, rig.now)
    rig.run(0.1)
    rig.engage()
