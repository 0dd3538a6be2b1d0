"""protocol.steering_gate and bridge.core: the grant and its 200 ms rule, latched trips, command selection,
frame building, status translation, error frames, the transmit schedule."""

import math

import msgspec

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.bridge.core import Backoff, BusCondition, HeldAlarm, PeriodMeter, classify_error_frame, echo_lag
from rowpilot.protocol.grant import GrantSigner
from rowpilot.protocol.safety import GRANT_MAX_AGE_S
from rowpilot.protocol.steering_gate import (
    MANUAL_HOST_COMMAND,
    MANUAL_VALVE_COMMAND,
    CommandSelector,
    Decision,
    DenyReason,
    GateParams,
    GrantKeeper,
    SteeringGate,
    can_frame_data,
    command_problem,
    link_down_status,
    override_reason,
    serial_message,
    steer_status_from_controller,
    steer_status_from_ecu,
)
from rowpilot.services.runtime.schedule import Schedule as TxSchedule
from rowpilot.protocol.messages import Mode, SteerCommand, SupervisorMode, ValveDirection, VehicleKind
from rowpilot.protocol.steering_can import (
    EcuFault,
    EcuMode,
    EcuStatus,
    HostCommand,
    decode_host_command,
    encode_host_command,
    radps_to_rate_code,
)
from rowpilot.protocol.steering_serial import (
    ControllerFault,
    ControllerMode,
    ControllerStatus,
    SteerSetpoint,
    ValveCommand,
    ValveSide,
)

T0 = 1_700_000_000.0


KEY = bytes(range(32))
VEHICLE = "t1"
SIGNER = GrantSigner(KEY, VEHICLE)


class _Nonces:
    """Deterministic challenges: 1, 2, 3, ..."""

    def __init__(self) -> None:
        self.n = 0

    def __call__(self) -> int:
        self.n += 1
        return self.n


def auto(seq: int = 1, nonce: int | None = None, until: float = T0 + 0.2) -> SupervisorMode:
    return SIGNER.sign(SupervisorMode(stamp=T0, mode=Mode.AUTO, grant_until=until, seq=seq, nonce=nonce))


def manual(seq: int = 0) -> SupervisorMode:
    return SIGNER.sign(SupervisorMode(stamp=T0, mode=Mode.MANUAL, seq=seq))


def wheeled(angle: float = 5.0, rate: float | None = 0.3, mode: Mode = Mode.AUTO) -> SteerCommand:
    return SteerCommand(stamp=T0, kind=VehicleKind.WHEELED, mode=mode, target_angle_deg=angle, rate_radps=rate)


def signed(cmd: SteerCommand, nonce: int | None) -> SteerCommand:
    """``cmd`` as the steering service sends it: on the bridge's challenge, signed."""
    return SIGNER.sign_command(msgspec.structs.replace(cmd, nonce=nonce))


def keeper_() -> GrantKeeper:
    return GrantKeeper(KEY, VEHICLE, _Nonces())


def engaged_keeper(seq: int = 1, received: float = T0) -> GrantKeeper:
    keeper = keeper_()
    keeper.update(manual(seq - 1), received - 0.02)
    keeper.update(auto(seq, keeper.challenge(received - 0.01)), received)
    return keeper


# -- the grant ------------------------------------------------------------------------------


def test_auto_only_under_a_signed_grant_answering_a_live_challenge():
    keeper = engaged_keeper()
    assert keeper.check(T0) is None
    assert keeper.check(T0 + 0.199) is None
    assert keeper.check(T0 + 0.2) is DenyReason.GRANT_STALE
    assert keeper.latched  # a lost grant latches
    # A grant for a challenge issued 200 ms before it arrived is refused.
    late = keeper_()
    late.update(manual(0), T0)
    nonce = late.challenge(T0)
    late.update(auto(1, nonce), T0 + 0.2)
    assert late.check(T0 + 0.2) is DenyReason.NO_GRANT and late.refused == 1


def test_a_grant_not_renewed_goes_stale_and_latches():
    keeper = engaged_keeper(seq=3)
    keeper.update(auto(3, keeper.challenge(T0 + 0.1)), T0 + 0.1)  # renewed on a fresh challenge
    assert keeper.check(T0 + 0.29) is None
    assert keeper.check(T0 + 0.3) is DenyReason.GRANT_STALE
    # The same engagement resumes nothing: only a new one (a new seq) does.
    keeper.update(auto(3, keeper.challenge(T0 + 0.31)), T0 + 0.31)
    assert keeper.check(T0 + 0.32) is DenyReason.LATCHED
    keeper.update(auto(5, keeper.challenge(T0 + 0.33)), T0 + 0.33)
    assert keeper.check(T0 + 0.34) is None


def test_forged_grants_change_nothing():
    """No key, another vehicle's key, a tag for other fields: ignored and counted,
    whatever they say: a forged manual does not end auto nor unlatch, a forged auto
    grants nothing."""
    keeper = engaged_keeper(seq=2)
    nonce = keeper.challenge(T0 + 0.01)
    other = GrantSigner(bytes(32), VEHICLE)
    forged = [
        SupervisorMode(stamp=T0, mode=Mode.MANUAL, seq=9),  # unsigned
        other.sign(SupervisorMode(stamp=T0, mode=Mode.MANUAL, seq=9)),  # wrong key
        GrantSigner(KEY, "another-vehicle").sign(SupervisorMode(stamp=T0, mode=Mode.MANUAL, seq=9)),
        msgspec.structs.replace(auto(7, nonce), seq=8),  # tag over other fields
        msgspec.structs.replace(auto(7, nonce), sig="0" * 32),
    ]
    for msg in forged:
        keeper.update(msg, T0 + 0.02)
    assert keeper.forged == len(forged) and keeper.check(T0 + 0.03) is None and keeper.grant.seq == 2
    latched = keeper_()
    latched.update(other.sign(SupervisorMode(stamp=T0, mode=Mode.MANUAL, seq=1)), T0)
    latched.update(SIGNER.sign(SupervisorMode(stamp=T0, mode=Mode.AUTO, seq=2, nonce=latched.challenge(T0))), T0)
    assert latched.check(T0) is DenyReason.LATCHED  # the forged manual did not unlatch it


def test_a_replayed_grant_answers_no_live_challenge():
    keeper = engaged_keeper(seq=1)
    recorded = auto(1, keeper.challenge(T0 + 0.05))
    keeper.update(recorded, T0 + 0.06)
    assert keeper.check(T0 + 0.07) is None
    keeper.update(manual(2), T0 + 0.1)  # the supervisor leaves auto
    # Later, the recording is replayed: the seq is new to the latch, the challenge long gone.
    keeper.update(msgspec.structs.replace(recorded), T0 + 5.0)
    keeper.update(auto(3, 1), T0 + 5.0)  # an old nonce, signed: still not a live challenge
    assert keeper.check(T0 + 5.01) is DenyReason.NO_GRANT and keeper.refused == 2


def test_no_key_no_grant():
    keeper = GrantKeeper(None, VEHICLE, _Nonces())
    keeper.update(manual(0), T0)
    keeper.update(auto(1, keeper.challenge(T0)), T0)
    assert keeper.check(T0) is DenyReason.NO_KEY and keeper.forged == 2
    keeper.set_key(KEY)
    keeper.update(manual(0), T0 + 0.01)
    keeper.update(auto(1, keeper.challenge(T0 + 0.01)), T0 + 0.01)
    assert keeper.check(T0 + 0.02) is None


def test_our_clock_stepping_back_denies():
    keeper = engaged_keeper(received=T0)
    assert keeper.check(T0 - 0.01) is DenyReason.GRANT_STALE


def test_start_up_is_latched_until_a_manual_is_seen():
    keeper = keeper_()
    keeper.update(auto(seq=7, nonce=keeper.challenge(T0)), T0)
    assert keeper.check(T0) is DenyReason.LATCHED and keeper.refused == 1
    keeper.update(manual(8), T0 + 0.02)
    assert keeper.check(T0 + 0.02) is DenyReason.NO_GRANT
    keeper.update(auto(seq=9, nonce=keeper.challenge(T0 + 0.03)), T0 + 0.04)
    assert keeper.check(T0 + 0.05) is None


def test_auto_without_a_challenge_is_no_grant():
    keeper = engaged_keeper()
    keeper.update(manual(2), T0 + 0.005)
    keeper.update(auto(3, None), T0 + 0.01)
    assert keeper.check(T0 + 0.01) is DenyReason.NO_GRANT


def test_manual_message_ends_auto_at_once():
    keeper = engaged_keeper()
    keeper.update(manual(2), T0 + 0.01)
    assert keeper.check(T0 + 0.01) is DenyReason.NO_GRANT


def test_trip_latches_until_a_new_engagement():
    keeper = engaged_keeper(seq=4)
    assert keeper.trip() and keeper.trips == 1
    assert keeper.check(T0 + 0.01) is DenyReason.LATCHED
    # The supervisor keeps granting the same engagement (it has not seen the trip yet).
    keeper.update(auto(seq=4, nonce=keeper.challenge(T0 + 0.02)), T0 + 0.02)
    assert keeper.check(T0 + 0.03) is not None
    assert not keeper.trip()  # nothing more to drop
    # A new engagement (the supervisor's seq counts mode changes) is accepted.
    keeper.update(auto(seq=6, nonce=keeper.challenge(T0 + 0.04)), T0 + 0.05)
    assert keeper.check(T0 + 0.06) is None


def test_after_a_trip_a_manual_then_auto_reengages_but_late_copies_do_not():
    keeper = engaged_keeper(seq=4)
    keeper.trip()
    keeper.update(manual(5), T0 + 0.02)
    keeper.update(auto(seq=4, nonce=keeper.challenge(T0 + 0.02)), T0 + 0.03)  # a late copy of the tripped grant
    assert keeper.check(T0 + 0.03) is not None
    keeper.update(auto(seq=6, nonce=keeper.challenge(T0 + 0.035)), T0 + 0.04)
    assert keeper.check(T0 + 0.05) is None


def test_grant_max_age_cannot_exceed_200_ms():
    with pytest.raises(ValueError):
        GrantKeeper(KEY, VEHICLE, _Nonces(), max_age_s=0.25)


def test_challenges_are_forgotten_after_the_grant_age():
    keeper = keeper_()
    for i in range(200):
        keeper.challenge(T0 + i * 0.02)
    assert len(keeper._challenges) <= round(GRANT_MAX_AGE_S / 0.02) + 1  # noqa: SLF001 - bounded state


# -- the command -----------------------------------------------------------------------------


def test_command_selector_freshness_kind_and_reconnect():
    sel = CommandSelector(VehicleKind.WHEELED, timeout_s=0.1)
    assert sel.deny_reason(T0) is DenyReason.NO_COMMAND
    tracked = SteerCommand(stamp=T0, kind=VehicleKind.TRACKED, mode=Mode.AUTO)
    assert not sel.update(tracked, T0) and sel.wrong_kind == 1
    assert sel.update(wheeled(), T0)
    assert sel.current(T0 + 0.099) is not None
    assert sel.deny_reason(T0 + 0.1001) is DenyReason.COMMAND_STALE
    sel.update(wheeled(), T0 + 0.2)
    sel.require_after(T0 + 0.21)
    assert sel.deny_reason(T0 + 0.22) is DenyReason.NO_COMMAND  # from before the reconnect
    sel.update(wheeled(), T0 + 0.23)
    assert sel.current(T0 + 0.24) is not None


def test_command_mode_and_validity():
    sel = CommandSelector(VehicleKind.WHEELED)
    sel.update(wheeled(mode=Mode.MANUAL), T0)
    assert sel.deny_reason(T0) is DenyReason.COMMAND_MANUAL
    sel.update(wheeled(angle=40.5), T0)
    assert sel.deny_reason(T0) is DenyReason.COMMAND_INVALID
    sel.update(wheeled(rate=None), T0)
    assert sel.deny_reason(T0) is DenyReason.COMMAND_INVALID


def test_command_problem_rules():
    assert command_problem(wheeled(angle=-40.0)) is None
    assert "outside" in command_problem(wheeled(angle=-41.0))
    half = SteerCommand(stamp=T0, kind=VehicleKind.TRACKED, mode=Mode.AUTO, valve_direction=ValveDirection.LEFT)
    assert command_problem(half) is not None
    assert command_problem(SteerCommand(stamp=T0, kind=VehicleKind.TRACKED, mode=Mode.AUTO)) is None


# -- the gate: no auto frame without a valid grant, whatever happens ---------------------------------

EVENT = st.one_of(
    st.tuples(st.just("mode"), st.booleans(), st.integers(0, 3), st.integers(0, 3), st.booleans(),
              st.floats(0.0, 0.5)),
    st.tuples(st.just("status"), st.floats(0.0, 0.1)),
    st.tuples(st.just("command"), st.booleans(), st.floats(-45.0, 45.0), st.integers(0, 3), st.booleans(),
              st.floats(0.0, 0.3)),
    st.tuples(st.just("trip"), st.floats(0.0, 0.3)),
    st.tuples(st.just("lost"), st.floats(0.0, 0.3)),
    st.tuples(st.just("restored"), st.floats(0.0, 0.3)),
    st.tuples(st.just("decide"), st.floats(-0.05, 0.4)),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(EVENT, min_size=1, max_size=40))
def test_no_auto_decision_without_a_valid_grant(events):
    """Oracle: auto => the latest validly signed supervisor/mode was auto, received
    < 200 ms ago, answering a challenge issued < 200 ms ago, no trip / link event
    since, and a fresh auto command. Forged (unsigned) modes are thrown in too."""
    gate = SteeringGate(GateParams(kind=VehicleKind.WHEELED, command_timeout_s=0.1), KEY, VEHICLE, _Nonces())
    now = T0
    challenges: list[tuple[int, float]] = []
    last_mode = None  # (msg, received, challenge issued)
    last_command = None
    last_break = -math.inf  # last trip / link event
    for event in events:
        kind = event[0]
        if kind == "mode":
            _, is_auto, seq, back, valid, dt = event
            now += dt
            nonce, issued = challenges[-1 - back] if len(challenges) > back else (None, None)
            msg = auto(seq, nonce) if is_auto else manual(seq)
            if not valid:
                msg = msgspec.structs.replace(msg, sig="")
            gate.on_mode(msg, now)
            if valid:
                last_mode = (msg, now, issued)
        elif kind == "status":
            now += event[1]
            challenges.append((gate.challenge(now), now))
        elif kind == "command":
            _, is_auto, angle, back, genuine, dt = event
            now += dt
            nonce, issued = challenges[-1 - back] if len(challenges) > back else (None, None)
            cmd = signed(wheeled(angle=angle, mode=Mode.AUTO if is_auto else Mode.MANUAL), nonce)
            if not genuine:
                cmd = msgspec.structs.replace(cmd, sig="0" * 32)  # a rogue publisher's command
            gate.on_command(cmd, now)
            if genuine and issued is not None and 0.0 <= now - issued < GRANT_MAX_AGE_S:
                last_command = (cmd, now)
        elif kind in ("trip", "lost", "restored"):
            now += event[1]
            {"trip": gate.trip, "lost": gate.link_lost, "restored": lambda: gate.link_restored(now)}[kind]()
            last_break = now
        else:
            at = now + event[1]
            decision = gate.decide(at)
            data = can_frame_data(decision)
            if data[0] != EcuMode.AUTO:
                assert not decision.auto
                continue
            msg, received, issued = last_mode
            assert msg.mode is Mode.AUTO and 0.0 <= at - received < GRANT_MAX_AGE_S
            assert issued is not None and 0.0 <= received - issued < GRANT_MAX_AGE_S
            assert received > last_break
            cmd, cmd_received = last_command
            assert cmd.mode is Mode.AUTO and 0.0 <= at - cmd_received < 0.1 and cmd_received >= last_break
            assert decode_host_command(data).target_angle_deg == pytest.approx(cmd.target_angle_deg, abs=0.05)


def test_gate_reconnect_needs_new_engagement_and_new_command():
    gate = SteeringGate(GateParams(kind=VehicleKind.WHEELED), KEY, VEHICLE, _Nonces())
    gate.on_mode(manual(0), T0 - 0.05)
    nonce = gate.challenge(T0)
    gate.on_mode(auto(1, nonce), T0)
    gate.on_command(signed(wheeled(), nonce), T0)
    assert gate.decide(T0 + 0.01).auto
    gate.link_lost()
    gate.link_restored(T0 + 0.05)
    nonce = gate.challenge(T0 + 0.06)
    gate.on_mode(auto(1, nonce), T0 + 0.06)  # same engagement: refused
    gate.on_command(signed(wheeled(), nonce), T0 + 0.06)
    assert gate.decide(T0 + 0.07).reason is DenyReason.LATCHED
    gate.on_mode(auto(3, gate.challenge(T0 + 0.08)), T0 + 0.08)
    assert gate.decide(T0 + 0.09).auto


# -- frames ------------------------------------------------------------------------------------


def test_manual_can_frame_is_neutral():
    data = can_frame_data(Decision(auto=False, reason=DenyReason.NO_GRANT))
    assert data == bytes.fromhex("0000000000019001")
    assert decode_host_command(data) == MANUAL_HOST_COMMAND


@settings(max_examples=100, deadline=None)
@given(st.floats(-40.0, 40.0), st.floats(0.0, 1.0))
def test_auto_can_frame_carries_the_command(angle, rate):
    data = can_frame_data(Decision(auto=True, command=wheeled(angle=angle, rate=rate)))
    assert data == encode_host_command(HostCommand(EcuMode.AUTO, angle, radps_to_rate_code(rate)))
    assert data[0] == 2


def test_serial_messages():
    assert serial_message(Decision(auto=False)) == MANUAL_VALVE_COMMAND
    valve = SteerCommand(stamp=T0, kind=VehicleKind.TRACKED, mode=Mode.AUTO, target_angle_deg=10.0,
                         valve_direction=ValveDirection.RIGHT, valve_flow_pct=42.5)
    assert serial_message(Decision(auto=True, command=valve)) == ValveCommand(ControllerMode.AUTO, ValveSide.RIGHT, 42.5)
    # No valve fields: a SteerSetpoint; a LEFT turn of 12.5 deg is the paper's -12.5 (clockwise positive).
    setpoint = SteerCommand(stamp=T0, kind=VehicleKind.TRACKED, mode=Mode.AUTO, target_angle_deg=12.5,
                            target_heading_deg=87.25)
    assert serial_message(Decision(auto=True, command=setpoint)) == SteerSetpoint(
        ControllerMode.AUTO, -12.5, target_heading_deg=87.25)


# -- the second line of defence -------------------------------------------------------------------


def ecu_status(**changes) -> EcuStatus:
    base = dict(mode=EcuMode.AUTO, wheel_angle_deg=-12.3, torque_mv=120.0, motor_current_a=3.5, board_temp_c=41.0,
                supply_v=12.6, clutch_closed=True, faults=EcuFault.NONE, counter=9)
    base.update(changes)
    return EcuStatus(**base)


def test_override_reason():
    assert override_reason(ecu_status(torque_mv=800.0), 800.0) is None  # strictly beyond
    assert "beyond" in override_reason(ecu_status(torque_mv=-801.0), 800.0)
    assert "override" in override_reason(ecu_status(faults=EcuFault.DRIVER_OVERRIDE, mode=EcuMode.MANUAL), 800.0)
    assert override_reason(ecu_status(torque_mv=500.0), 400.0) is not None  # the configured threshold


# -- status translation ---------------------------------------------------------------------------


def test_ecu_status_translation():
    s = steer_status_from_ecu(ecu_status(faults=EcuFault.COMMS_TIMEOUT | EcuFault.OVER_CURRENT), T0, "x")
    assert (s.mode, s.link_ok, s.wheel_angle_deg, s.torque_mv, s.motor_current_a) == (Mode.AUTO, True, -12.3, 120.0, 3.5)
    assert (s.board_temp_c, s.supply_v, s.clutch_closed, s.counter, s.stamp, s.alarm) == (41.0, 12.6, True, 9, T0, "x")
    assert s.faults == ["comms_timeout", "over_current"]
    fault = steer_status_from_ecu(ecu_status(mode=EcuMode.FAULT, clutch_closed=False), T0)
    assert fault.mode is Mode.MANUAL and fault.faults == ["fault_mode"]


def controller_status(**changes) -> ControllerStatus:
    base = dict(mode=ControllerMode.AUTO, heading_deg=87.25, left_valve_on=True, right_valve_on=False, flow_pct=60.0,
                air_pressure_mpa=0.42, pump_on=False, loop_counter=123, echo_seq=7)
    base.update(changes)
    return ControllerStatus(**base)


def test_controller_status_translation():
    s = steer_status_from_controller(controller_status(), T0)
    assert (s.mode, s.heading_deg, s.air_pressure_mpa, s.valve_direction, s.valve_flow_pct, s.counter) == (
        Mode.AUTO, 87.25, 0.42, ValveDirection.LEFT, 60.0, 123)
    assert s.faults == [] and s.torque_mv is None
    s = steer_status_from_controller(controller_status(mode=ControllerMode.MANUAL, left_valve_on=False,
                                                       heading_deg=None,
                                                       faults=ControllerFault(0x0041)), T0)
    assert (s.mode, s.valve_direction, s.heading_deg) == (Mode.MANUAL, ValveDirection.NONE, None)
    assert s.faults == ["comms_timeout", "unknown_0x0040"]
    both = steer_status_from_controller(controller_status(right_valve_on=True), T0)
    assert both.valve_direction is None and "both_valves_on" in both.faults


def test_link_down_status_and_echo_lag():
    s = link_down_status(T0, "adapter gone")
    assert (s.mode, s.link_ok, s.alarm, s.counter) == (Mode.MANUAL, False, "adapter gone", None)
    assert echo_lag(5, 3) == 2 and echo_lag(1, 250) == 7


# -- CAN error frames ----------------------------------------------------------------------------


def test_classify_error_frames():
    assert classify_error_frame(0x040, bytes(8)) is BusCondition.BUS_OFF
    assert classify_error_frame(0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0])) is BusCondition.PASSIVE
    assert classify_error_frame(0x004, bytes([0, 0x08, 0, 0, 0, 0, 0, 0])) is BusCondition.WARNING
    assert classify_error_frame(0x020, bytes(8)) is BusCondition.ERROR  # no ACK
    assert classify_error_frame(0x100, bytes(8)) is BusCondition.RESTARTED
    assert classify_error_frame(0x044, bytes([0, 0x20, 0, 0, 0, 0, 0, 0])) is BusCondition.BUS_OFF


def test_held_alarm():
    alarm = HeldAlarm(hold_s=1.0)
    assert alarm.text(T0) == ""
    alarm.raise_("CAN error_passive", T0)
    assert alarm.text(T0 + 0.99) == "CAN error_passive" and alarm.text(T0 + 1.0) == ""


# -- timing ------------------------------------------------------------------------------------


def test_schedule_is_drift_free_and_skips_after_a_stall():
    sched = TxSchedule(0.02, 100.0)
    sent = []
    lateness = [0.0005, 0.0011, 0.0002, 0.0300, 0.0001]
    for late in lateness:
        t = sched.deadline + late
        sent.append(sched.deadline)
        sched.advance(t)
    # Grid points 100.02, .04, .06, .08 then a 30 ms stall at .08 skips .10.
    assert sent == pytest.approx([100.02, 100.04, 100.06, 100.08, 100.12])
    assert sched.skipped == 1


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 0.019), min_size=1, max_size=200))
def test_schedule_never_drifts_when_ticks_are_less_than_a_period_late(lateness):
    sched = TxSchedule(0.02, 0.0)
    for k, late in enumerate(lateness, start=1):
        assert sched.deadline == pytest.approx(k * 0.02)
        sched.advance(sched.deadline + late)
    assert sched.skipped == 0


def test_period_meter():
    meter = PeriodMeter()
    assert meter.stats().n == 0 and math.isnan(meter.stats().p99_ms)
    for k in range(101):
        meter.mark(k * 0.02 + (0.001 if k == 50 else 0.0))
    stats = meter.stats()
    assert stats.n == 100 and stats.p50_ms == pytest.approx(20.0)
    assert stats.max_ms == pytest.approx(21.0) and stats.min_ms == pytest.approx(19.0)
    meter.restart()
    meter.mark(100.0)  # the gap across a restart is not a period
    assert meter.stats().n == 100


def test_backoff():
    b = Backoff(0.1, 0.5)
    assert [b.next_delay() for _ in range(5)] == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])
    b.reset()
    assert b.next_delay() == 0.1
    with pytest.raises(ValueError):
        Backoff(1.0, 0.5)


def test_only_the_steering_services_commands_steer():
    """Under a genuine grant, a command without the key's signature, or a signed one
    replayed after its challenge expired, is not taken: the genuine one stays."""
    gate = SteeringGate(GateParams(kind=VehicleKind.WHEELED), KEY, VEHICLE, _Nonces())
    gate.on_mode(manual(0), T0 - 0.05)
    nonce = gate.challenge(T0)
    gate.on_mode(auto(1, nonce), T0)
    genuine = signed(wheeled(angle=2.0), nonce)
    assert gate.on_command(genuine, T0)
    rogue = [msgspec.structs.replace(signed(wheeled(angle=20.0), nonce), sig=""),
             GrantSigner(bytes(32), VEHICLE).sign_command(msgspec.structs.replace(wheeled(angle=20.0), nonce=nonce)),
             msgspec.structs.replace(genuine, target_angle_deg=20.0)]  # the tag covers the set-point
    for cmd in rogue:
        assert not gate.on_command(cmd, T0 + 0.01)
    assert gate.grants.commands_forged == len(rogue)
    assert gate.decide(T0 + 0.02).command.target_angle_deg == 2.0
    # A recorded genuine command, replayed once its challenge is gone, is refused.
    later = gate.challenge(T0 + 0.3)
    gate.on_mode(auto(1, later), T0 + 0.3)
    assert not gate.on_command(genuine, T0 + 0.3) and gate.grants.commands_refused == 1


def test_a_grant_replayed_after_the_manual_that_ended_it_is_refused():
    """Within the challenge's 200 ms, a captured grant replayed after the supervisor's
    manual (which answers a newer challenge) grants nothing."""
    keeper = keeper_()
    keeper.update(manual(0), T0)
    c1 = keeper.challenge(T0)
    grant = auto(1, c1)
    keeper.update(grant, T0 + 0.005)
    assert keeper.check(T0 + 0.01) is None
    c2 = keeper.challenge(T0 + 0.02)
    keeper.update(SIGNER.sign(SupervisorMode(stamp=T0, mode=Mode.MANUAL, seq=2, nonce=c2)), T0 + 0.03)
    keeper.update(grant, T0 + 0.04)  # replayed: its challenge is older than the manual's
    assert keeper.check(T0 + 0.05) is DenyReason.NO_GRANT and keeper.refused == 1
    keeper.update(auto(3, keeper.challenge(T0 + 0.06)), T0 + 0.07)  # a real new engagement
    assert keeper.check(T0 + 0.08) is None
