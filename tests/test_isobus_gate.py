"""protocol/isobus_gate.py: "intended to steer" only under a valid grant, the machine's
exits, the reset handshake, machine silence, and GMI -> steer/status.

The property test drives :class:`IsobusGate` with random sequences of grants
(forged, replayed, stale), commands (forged, stale, manual), GMIs (exits, reset
requests, not ready), trips, link events and clock offsets, and checks every GSC
that says "intended" against an independent oracle, as
tests/test_bridge_core.py::test_no_auto_decision_without_a_valid_grant does for the
other bridges.
"""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import event as note_event, given, settings
from hypothesis import strategies as st

from rowpilot.protocol.grant import GrantSigner
from rowpilot.protocol.isobus_gate import (
    MANUAL_GSC,
    GscDecision,
    IsobusDeny,
    IsobusGate,
    gsc_for,
    machine_exit_reason,
    steer_status_from_gmi,
)
from rowpilot.protocol.isobus_guidance import (
    CurvatureCommandStatus,
    ExitReason,
    GuidanceLimitStatus,
    GuidanceMachineInfo,
    MechanicalLockout,
    ResetRequest,
    TwoBit,
    decode_gsc,
    encode_gsc,
)
from rowpilot.protocol.messages import Mode, SteerCommand, SupervisorMode, VehicleKind
from rowpilot.protocol.safety import GRANT_MAX_AGE_S
from rowpilot.protocol.steering_gate import DenyReason, command_problem

T0 = 1_700_000_000.0
KEY = bytes(range(32))
VEHICLE = "tractor-1"
SIGNER = GrantSigner(KEY, VEHICLE)
READY = GuidanceMachineInfo(0.0, MechanicalLockout.NOT_ACTIVE, TwoBit.ON, TwoBit.ON, ResetRequest.NOT_REQUIRED,
                            GuidanceLimitStatus.NOT_LIMITED, ExitReason.ALL_CLEAR, TwoBit.NOT_AVAILABLE)


class _Nonces:
    def __init__(self) -> None:
        self.n = 0

    def __call__(self) -> int:
        self.n += 1
        return self.n


def auto(seq: int, nonce: int | None) -> SupervisorMode:
    return SIGNER.sign(SupervisorMode(stamp=T0, mode=Mode.AUTO, grant_until=T0 + 0.2, seq=seq, nonce=nonce))


def manual(seq: int) -> SupervisorMode:
    return SIGNER.sign(SupervisorMode(stamp=T0, mode=Mode.MANUAL, seq=seq))


def command(curvature: float | None = 0.05, nonce: int | None = None, mode: Mode = Mode.AUTO) -> SteerCommand:
    cmd = SteerCommand(stamp=T0, kind=VehicleKind.ISOBUS, mode=mode, target_angle_deg=8.0, curvature_1pm=curvature)
    return SIGNER.sign_command(msgspec.structs.replace(cmd, nonce=nonce))


def engaged(seq: int = 3, at: float = T0) -> IsobusGate:
    """A gate that has seen a manual, a ready machine, a grant and a command at ``at``."""
    gate = IsobusGate(KEY, VEHICLE, _Nonces())
    gate.on_mode(manual(seq - 1), at - 0.05)
    gate.on_gmi(READY, at - 0.01)
    nonce = gate.challenge(at)
    gate.on_mode(auto(seq, nonce), at)
    gate.on_command(command(0.05, nonce), at)
    return gate


def grant_again(gate: IsobusGate, seq: int, at: float, curvature: float = 0.05) -> None:
    nonce = gate.challenge(at)
    gate.on_mode(auto(seq, nonce), at)
    gate.on_command(command(curvature, nonce), at)


# -- decisions --------------------------------------------------------------------------------------


def test_granted_gives_intended_with_the_curvature_on_the_wire_sign():
    gate = engaged()
    decision = gate.decide(T0 + 0.01)
    assert decision.intended
    gsc = gsc_for(decision)
    assert gsc.status is CurvatureCommandStatus.INTENDED
    assert gsc.curvature_km_right == -50.0  # 0.05 1/m to the LEFT is -50 km^-1 on the wire
    assert decode_gsc(encode_gsc(gsc)) == gsc


def test_not_intended_is_neutral():
    assert gsc_for(GscDecision(False, reason="no_grant")) == MANUAL_GSC
    assert encode_gsc(MANUAL_GSC) == bytes((0x80, 0x7D, 0xFC, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))  # raw 32128


def test_stale_grant_gives_not_intended_and_latches():
    gate = engaged()
    assert gate.decide(T0 + GRANT_MAX_AGE_S - 0.001).intended is False  # the command (100 ms) went stale first
    gate = engaged()
    grant_again(gate, 3, T0 + 0.09)
    assert gate.decide(T0 + 0.09 + GRANT_MAX_AGE_S).reason == DenyReason.GRANT_STALE.value
    grant_again(gate, 3, T0 + 0.5)
    assert gate.decide(T0 + 0.51).reason == DenyReason.LATCHED.value  # the same engagement does not resume


def test_without_a_machine_there_is_nothing_to_steer():
    gate = IsobusGate(KEY, VEHICLE, _Nonces())
    gate.on_mode(manual(1), T0 - 0.05)
    grant_again(gate, 2, T0)
    assert gate.decide(T0 + 0.01).reason == IsobusDeny.MACHINE_SILENT.value
    gate.on_gmi(READY, T0 + 0.02)
    assert gate.decide(T0 + 0.03).intended
    grant_again(gate, 2, T0 + 0.28)
    assert gate.decide(T0 + 0.33).reason == IsobusDeny.MACHINE_SILENT.value


def test_a_machine_that_is_not_ready_is_not_commanded():
    gate = engaged()
    gate.on_gmi(msgspec_replace(READY, readiness=TwoBit.OFF), T0 + 0.005)
    assert not gate.decide(T0 + 0.01).intended


def msgspec_replace(info: GuidanceMachineInfo, **changes) -> GuidanceMachineInfo:
    from dataclasses import replace

    return replace(info, **changes)


@pytest.mark.parametrize("exit_gmi", [
    msgspec_replace(READY, reset_request=ResetRequest.REQUIRED, exit_reason=ExitReason.OPERATOR_OVERRIDE),
    msgspec_replace(READY, exit_reason=ExitReason.REMOTE_COMMAND_TIMEOUT),
    msgspec_replace(READY, readiness=TwoBit.OFF),
    msgspec_replace(READY, lockout=MechanicalLockout.ACTIVE),
    msgspec_replace(READY, limit_status=GuidanceLimitStatus.NON_RECOVERABLE_FAULT),
])
def test_a_machine_exit_trips_at_once_and_needs_a_reset_and_a_new_engagement(exit_gmi):
    gate = engaged(seq=3)
    d = gate.decide(T0 + 0.01)
    gate.sent(d)
    assert d.intended
    trip = gate.on_gmi(exit_gmi, T0 + 0.02)
    assert trip is not None and trip.grant_dropped
    assert not gate.decide(T0 + 0.02).intended
    # The same engagement never resumes, even once the machine is ready again.
    gate.sent(gate.decide(T0 + 0.03))
    gate.on_gmi(READY, T0 + 0.04)
    grant_again(gate, 3, T0 + 0.05)
    assert gate.decide(T0 + 0.06).reason == DenyReason.LATCHED.value
    # A new engagement after the reset: intended again.
    gate.on_mode(manual(4), T0 + 0.07)
    grant_again(gate, 5, T0 + 0.08)
    assert gate.decide(T0 + 0.09).intended


def test_limited_high_or_low_is_no_exit():
    assert machine_exit_reason(READY, msgspec_replace(READY, limit_status=GuidanceLimitStatus.LIMITED_HIGH)) is None
    assert machine_exit_reason(READY, msgspec_replace(READY, limit_status=GuidanceLimitStatus.LIMITED_LOW)) is None


def test_an_exit_code_held_from_an_earlier_exit_is_not_a_new_exit():
    held = msgspec_replace(READY, exit_reason=ExitReason.OPERATOR_OVERRIDE)
    assert machine_exit_reason(held, held) is None
    assert machine_exit_reason(READY, held) == "exit reason operator_override"


def test_reset_handshake_waits_for_a_not_intended_and_a_content_machine():
    gate = IsobusGate(KEY, VEHICLE, _Nonces())
    gate.on_mode(manual(1), T0 - 0.05)
    gate.on_gmi(msgspec_replace(READY, reset_request=ResetRequest.REQUIRED), T0)
    grant_again(gate, 2, T0 + 0.01)
    assert gate.decide(T0 + 0.01).reason == IsobusDeny.RESET_PENDING.value
    # The machine stops asking, but no "not intended" has gone out since: still pending.
    gate.on_gmi(READY, T0 + 0.02)
    assert gate.reset_pending and gate.decide(T0 + 0.03).reason == IsobusDeny.RESET_PENDING.value
    gate.sent(gate.decide(T0 + 0.03))  # one "not intended" on the bus
    assert gate.reset_pending
    # The machine asks again (it had not processed ours yet). With a grant held, that
    # is an exit: tripped, latched.
    trip = gate.on_gmi(msgspec_replace(READY, reset_request=ResetRequest.REQUIRED), T0 + 0.04)
    assert trip is not None and "reset" in trip.reason
    gate.sent(gate.decide(T0 + 0.05))
    gate.on_gmi(READY, T0 + 0.06)
    assert not gate.reset_pending and gate.resets_done == 1
    gate.on_mode(manual(3), T0 + 0.065)
    grant_again(gate, 4, T0 + 0.07)
    assert gate.decide(T0 + 0.08).intended


def test_machine_silence_trips_while_granted():
    gate = engaged()
    gate.sent(gate.decide(T0 + 0.01))
    assert gate.check(T0 + 0.2) is None
    trip = gate.check(T0 + 0.3)
    assert trip is not None and "silent" in trip.reason and gate.gate.grants.latched
    assert gate.check(T0 + 1.0) is None  # nothing held any more: nothing to trip


def test_link_events_forget_the_machine_and_latch():
    gate = engaged()
    gate.link_lost()
    gate.link_restored(T0 + 0.05)
    gate.on_gmi(READY, T0 + 0.06)
    grant_again(gate, 3, T0 + 0.07)
    assert gate.decide(T0 + 0.08).reason == DenyReason.LATCHED.value


def test_isobus_commands_need_a_curvature():
    assert command_problem(command(None)) is not None
    assert command_problem(command(8.5)) is not None
    assert command_problem(command(-0.2)) is None


# -- steer/status ----------------------------------------------------------------------------------------


def test_status_from_gmi():
    st_ = steer_status_from_gmi(msgspec_replace(READY, estimated_curvature_km_right=-50.0), T0, intending=True,
                                reset_pending=False, nonce=7)
    assert st_.mode is Mode.AUTO and st_.curvature_1pm == pytest.approx(0.05) and st_.faults == []
    assert st_.machine_ready is True and st_.exit_reason == "all_clear" and st_.nonce == 7
    exited = msgspec_replace(READY, reset_request=ResetRequest.REQUIRED, readiness=TwoBit.OFF,
                             exit_reason=ExitReason.OPERATOR_OVERRIDE)
    st_ = steer_status_from_gmi(exited, T0, intending=True, reset_pending=True, alarm="bridge tripped")
    assert st_.mode is Mode.MANUAL and st_.faults == ["operator_override", "reset_pending"]
    # An exit code the machine keeps after it is ready again is no fault.
    held = msgspec_replace(READY, exit_reason=ExitReason.OPERATOR_OVERRIDE)
    assert steer_status_from_gmi(held, T0, intending=False, reset_pending=False).faults == []


# -- the property: no "intended" GSC without a valid grant, fresh command, ready machine, done reset ---------

GMI = st.builds(
    GuidanceMachineInfo,
    st.sampled_from([0.0, 10.0, None]),
    st.sampled_from(list(MechanicalLockout)),
    st.sampled_from([TwoBit.ON, TwoBit.ON, TwoBit.OFF, TwoBit.ERROR, TwoBit.NOT_AVAILABLE]),
    st.sampled_from(list(TwoBit)),
    st.sampled_from([ResetRequest.NOT_REQUIRED, ResetRequest.NOT_REQUIRED, ResetRequest.REQUIRED,
                     ResetRequest.NOT_AVAILABLE]),
    st.sampled_from([GuidanceLimitStatus.NOT_LIMITED, GuidanceLimitStatus.LIMITED_HIGH,
                     GuidanceLimitStatus.OPERATOR_LIMITED, GuidanceLimitStatus.NON_RECOVERABLE_FAULT,
                     GuidanceLimitStatus.NOT_AVAILABLE]),
    st.sampled_from([0, 0, 0, 3, 5, 63, 40]),
    st.sampled_from(list(TwoBit)),
)

EVENT = st.one_of(
    st.tuples(st.just("mode"), st.booleans(), st.integers(0, 3), st.integers(0, 3), st.booleans(),
              st.floats(0.0, 0.3)),
    st.tuples(st.just("status"), st.floats(0.0, 0.1)),
    st.tuples(st.just("command"), st.booleans(), st.floats(-0.3, 0.3), st.integers(0, 3), st.booleans(),
              st.floats(0.0, 0.2)),
    st.tuples(st.just("gmi"), GMI, st.floats(0.0, 0.2)),
    st.tuples(st.just("trip"), st.floats(0.0, 0.3)),
    st.tuples(st.just("lost"), st.floats(0.0, 0.3)),
    st.tuples(st.just("restored"), st.floats(0.0, 0.3)),
    st.tuples(st.just("check"), st.floats(0.0, 0.4)),
    st.tuples(st.just("send"), st.floats(-0.05, 0.4)),
    # What a working vehicle does, so that "intended" comes up often: a challenge, a
    # ready machine, a signed grant and a genuine command answering it.
    st.tuples(st.just("engage"), st.integers(0, 5), st.floats(-0.2, 0.2), st.floats(0.0, 0.05), st.booleans()),
)
LIKELY = st.one_of(EVENT, st.tuples(st.just("send"), st.floats(0.0, 0.05)), st.tuples(st.just("send"), st.just(0.0)),
                   st.tuples(st.just("engage"), st.integers(0, 5), st.floats(-0.2, 0.2), st.floats(0.0, 0.05),
                             st.booleans()))


def accepting(info: GuidanceMachineInfo) -> bool:
    """The oracle's own reading of "the machine can take intended"."""
    return (info.reset_request != ResetRequest.REQUIRED and info.readiness not in (TwoBit.OFF, TwoBit.ERROR)
            and info.lockout != MechanicalLockout.ACTIVE
            and info.limit_status not in (GuidanceLimitStatus.OPERATOR_LIMITED,
                                          GuidanceLimitStatus.NON_RECOVERABLE_FAULT))


@settings(max_examples=400, deadline=None)
@given(st.lists(LIKELY, min_size=1, max_size=60))
def test_no_intended_gsc_without_a_valid_grant(events):
    gate = IsobusGate(KEY, VEHICLE, _Nonces(), command_timeout_s=0.1, machine_timeout_s=0.3)
    now = T0
    challenges: list[tuple[int, float]] = []
    grants: list[tuple[float, float, float]] = []  # signed autos on a live challenge: (received, issued, index)
    last_manual = -1.0  # index of the last signed manual
    last_command = None  # (cmd, received, index)
    last_break = -1  # index of the last trip / link event
    last_link = -1  # index of the last link event (a command must come after it)
    last_gmi = None  # (info, received, index)
    reset_event = -1  # index of the last GMI asking for a reset, or of a link event
    not_intended_sent: list[int] = []  # indices of "not intended" GSCs
    content_gmis: list[int] = []  # indices of GMIs not asking for a reset
    for index, event in enumerate(events):
        kind = event[0]
        if kind == "mode":
            _, is_auto, seq, back, valid, dt = event
            now += dt
            nonce, issued = challenges[-1 - back] if len(challenges) > back else (None, None)
            msg = auto(seq, nonce) if is_auto else manual(seq)
            if not valid:
                msg = msgspec.structs.replace(msg, sig="")
            gate.on_mode(msg, now)
            if valid and not is_auto:
                last_manual = index
            elif valid and issued is not None and 0.0 <= now - issued < GRANT_MAX_AGE_S:
                grants.append((now, issued, index))
        elif kind == "status":
            now += event[1]
            challenges.append((gate.challenge(now), now))
        elif kind == "command":
            _, is_auto, curvature, back, genuine, dt = event
            now += dt
            nonce, issued = challenges[-1 - back] if len(challenges) > back else (None, None)
            cmd = command(curvature, nonce, Mode.AUTO if is_auto else Mode.MANUAL)
            if not genuine:
                cmd = msgspec.structs.replace(cmd, sig="0" * 32)
            gate.on_command(cmd, now)
            if genuine and issued is not None and 0.0 <= now - issued < GRANT_MAX_AGE_S:
                last_command = (cmd, now, index)
        elif kind == "gmi":
            _, info, dt = event
            now += dt
            gate.on_gmi(info, now)
            last_gmi = (info, now, index)
            if info.reset_request is ResetRequest.REQUIRED:
                reset_event = index
            else:
                content_gmis.append(index)
        elif kind == "engage":
            _, seq, curvature, dt, with_manual = event
            now += dt
            if with_manual:  # the supervisor leaves auto first: a new engagement follows
                gate.on_mode(manual(seq), now)
                last_manual = index
            nonce = gate.challenge(now)
            challenges.append((nonce, now))
            gate.on_gmi(READY, now)
            last_gmi = (READY, now, index)
            content_gmis.append(index)
            msg = auto(seq, nonce)
            gate.on_mode(msg, now)
            grants.append((now, now, index + 0.5))
            cmd = command(curvature, nonce)
            gate.on_command(cmd, now)
            last_command = (cmd, now, index)
        elif kind in ("trip", "lost", "restored"):
            now += event[1]
            {"trip": gate.trip, "lost": gate.link_lost, "restored": lambda: gate.link_restored(now)}[kind]()
            last_break = index
            if kind != "trip":
                last_link = index
                reset_event = index
        elif kind == "check":
            now += event[1]
            gate.check(now)
        else:
            at = now + event[1]
            decision = gate.decide(at)
            gsc = gsc_for(decision)
            gate.sent(decision)
            frame = decode_gsc(encode_gsc(gsc))
            if frame.status is not CurvatureCommandStatus.INTENDED:
                assert not decision.intended
                not_intended_sent.append(index)
                continue
            note_event("an intended GSC")
            # A signed auto grant, answering a challenge issued < 200 ms before it
            # arrived, received < 200 ms ago, with no signed manual and no trip or
            # link event since.
            assert any(0.0 <= at - received < GRANT_MAX_AGE_S and 0.0 <= received - issued < GRANT_MAX_AGE_S
                       and grant_index > max(last_manual, last_break) for received, issued, grant_index in grants)
            # The command: genuine, auto, fresh, after any break; its curvature on the wire, sign flipped.
            cmd, cmd_received, cmd_index = last_command
            assert cmd.mode is Mode.AUTO and 0.0 <= at - cmd_received < 0.1 and cmd_index > last_link
            assert frame.curvature_km_right == pytest.approx(-1000.0 * cmd.curvature_1pm, abs=0.125)
            # The machine: heard recently and accepting.
            info, gmi_at, _ = last_gmi
            assert 0.0 <= at - gmi_at < 0.3 and accepting(info)
            # The reset handshake: since the last reset request, a "not intended" went out,
            # and after it a GMI no longer asking for a reset arrived.
            if reset_event >= 0:
                sent_after = [i for i in not_intended_sent if i > reset_event]
                assert sent_after and any(j > sent_after[0] for j in content_gmis)
