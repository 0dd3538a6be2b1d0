"""The steer-ready tractor emulator (sim/isobus_tractor.py): address claim, the reset
handshake, the 200 ms command timeout, operator override, the valve's dynamics and
the curvature sign on the plant; and the slcan adapter with 29-bit frames."""

from __future__ import annotations

import math

import pytest

from rowpilot.protocol import isobus_guidance as g
from rowpilot.protocol.isobus_guidance import CurvatureCommandStatus, ExitReason, GuidanceSystemCommand, ResetRequest
from rowpilot.sim.assembly import SimSettings
from rowpilot.sim.isobus_tractor import IsobusAssembly, SteerReadyParams, SteerReadyTractor, TractorState

DT = 0.005


def gsc(curvature_km_right: float | None, status=CurvatureCommandStatus.INTENDED, source: int = 0x1C):
    return g.gsc_frame(GuidanceSystemCommand(curvature_km_right, status), source, 0x13)


class Clock:
    def __init__(self, tractor: SteerReadyTractor) -> None:
        self.tractor = tractor
        self.now = 0.0
        self.sent: list[tuple[float, g.J1939Frame]] = []
        self.sent += [(0.0, f) for f in tractor.start(0.0)]

    def run(self, seconds: float, *, gsc_frame=None, period: float = 0.1, torque: float = 0.0, speed: float = 1.0):
        end = self.now + seconds
        next_gsc = self.now
        while self.now < end - 1e-9:
            if gsc_frame is not None and self.now >= next_gsc - 1e-9:
                self.sent += [(self.now, f) for f in self.tractor.receive(gsc_frame.can_id, gsc_frame.data, self.now)]
                next_gsc += period
            self.now += DT
            self.sent += [(self.now, f) for f in self.tractor.step(self.now, DT, torque, speed)]

    def gmis(self) -> list[tuple[float, g.GuidanceMachineInfo]]:
        return [(t, g.decode_gmi(f.data)) for t, f in self.sent if f.ident.pgn == g.PGN_GMI]


def ready_tractor(**params) -> Clock:
    clock = Clock(SteerReadyTractor(SteerReadyParams(**params)))
    clock.run(0.55)  # requested, claimed, held after 2 x 250 ms: RESET_REQUIRED
    assert clock.tractor.state is TractorState.RESET_REQUIRED
    clock.run(0.05, gsc_frame=gsc(0.0, CurvatureCommandStatus.NOT_INTENDED))
    assert clock.tractor.state is TractorState.READY
    return clock


def test_claims_its_address_then_asks_for_a_reset():
    clock = Clock(SteerReadyTractor())
    assert clock.sent[0][1] == g.request_frame(g.PGN_ADDRESS_CLAIMED)
    clock.run(0.6)
    claims = [f for _, f in clock.sent if f.ident.pgn == g.PGN_ADDRESS_CLAIMED]
    assert claims == [g.address_claimed_frame(SteerReadyParams().name, 0x13)]
    gmis = clock.gmis()
    assert gmis and gmis[0][0] >= 0.5  # none before the claim holds
    info = gmis[-1][1]
    assert info.reset_request is ResetRequest.REQUIRED and info.readiness is g.TwoBit.OFF
    assert g.encode_gmi(info)[2] == 0x50  # what AgOpenGPS reads as "not ready" (80)


def test_gmi_every_100_ms():
    clock = ready_tractor()
    clock.run(1.0)
    times = [t for t, _ in clock.gmis()][-10:]
    assert all(abs((b - a) - 0.1) < DT + 1e-9 for a, b in zip(times, times[1:]))
    assert g.encode_gmi(clock.gmis()[-1][1])[2] == 0x14  # AgOpenGPS' "ready" (20)


def test_intended_before_the_reset_is_ignored():
    clock = Clock(SteerReadyTractor())
    clock.run(0.55)
    clock.run(0.5, gsc_frame=gsc(-50.0))
    assert clock.tractor.state is TractorState.RESET_REQUIRED


def test_follows_a_left_command_with_the_valve_dynamics():
    clock = ready_tractor()
    clock.run(2.0, gsc_frame=gsc(-50.0))  # -50 km^-1: 0.05 1/m to the LEFT
    t = clock.tractor
    assert t.state is TractorState.ENGAGED
    assert t.curvature_1pm == pytest.approx(0.05, abs=1e-3) and t.bicycle_angle_deg > 0.0
    assert clock.gmis()[-1][1].estimated_curvature_km_right == pytest.approx(-50.0, abs=0.25)


def test_rate_limit_and_curvature_limit():
    clock = ready_tractor(max_curvature_rate_1pms=0.1, max_curvature_1pm=0.2)
    clock.run(0.5, gsc_frame=gsc(-1000.0))  # 1 1/m left: beyond the machine
    assert clock.tractor.curvature_1pm <= 0.1 * 0.5 + 1e-9
    clock.run(3.0, gsc_frame=gsc(-1000.0))
    assert clock.tractor.curvature_1pm == pytest.approx(0.2)
    assert clock.gmis()[-1][1].limit_status is g.GuidanceLimitStatus.LIMITED_HIGH


def test_command_timeout_is_an_exit_with_its_reason():
    clock = ready_tractor()
    clock.run(0.5, gsc_frame=gsc(-20.0))
    clock.run(0.5)
    assert clock.tractor.exit_reason == ExitReason.REMOTE_COMMAND_TIMEOUT
    info = clock.gmis()[-1][1]
    assert info.reset_request is ResetRequest.REQUIRED and info.exit_reason == ExitReason.REMOTE_COMMAND_TIMEOUT


def test_command_timeout_is_200_ms_after_the_last_command():
    tractor = SteerReadyTractor()
    tractor.start(0.0)
    t = 0.0
    while t < 0.55:
        t += DT
        tractor.step(t, DT)
    frame = gsc(0.0, CurvatureCommandStatus.NOT_INTENDED)
    tractor.receive(frame.can_id, frame.data, t)
    t += DT
    tractor.step(t, DT)
    frame = gsc(-10.0)
    tractor.receive(frame.can_id, frame.data, t)
    last = t
    while tractor.state is TractorState.ENGAGED:
        t += DT
        tractor.step(t, DT)
    assert 0.2 < t - last <= 0.2 + DT + 1e-9


def test_operator_override_then_reset_required_until_a_not_intended():
    clock = ready_tractor()
    clock.run(0.5, gsc_frame=gsc(-20.0))
    clock.run(0.2, gsc_frame=gsc(-20.0), torque=5.0)
    t = clock.tractor
    assert t.state is TractorState.RESET_REQUIRED and t.exit_reason == ExitReason.OPERATOR_OVERRIDE
    clock.run(0.5, gsc_frame=gsc(-20.0))  # "intended" does not re-engage it
    assert t.state is TractorState.RESET_REQUIRED
    clock.run(0.05, gsc_frame=gsc(0.0, CurvatureCommandStatus.NOT_INTENDED))
    assert t.state is TractorState.READY and t.exit_reason == ExitReason.ALL_CLEAR


def test_a_not_intended_while_engaged_is_no_exit():
    clock = ready_tractor()
    clock.run(0.3, gsc_frame=gsc(-20.0))
    clock.run(0.3, gsc_frame=gsc(0.0, CurvatureCommandStatus.NOT_INTENDED))
    assert clock.tractor.state is TractorState.READY and clock.tractor.exit_reason == ExitReason.ALL_CLEAR


@pytest.mark.parametrize("frame", [gsc(None), gsc(0.0, CurvatureCommandStatus.ERROR)])
def test_an_invalid_command_is_an_out_of_range_exit(frame):
    clock = ready_tractor()
    clock.run(0.3, gsc_frame=gsc(-20.0))
    clock.run(0.1, gsc_frame=frame)
    assert clock.tractor.exit_reason == ExitReason.REMOTE_COMMAND_OUT_OF_RANGE


def test_commands_from_another_source_are_ignored():
    clock = ready_tractor()
    clock.run(0.3, gsc_frame=gsc(-20.0, source=0x55))
    assert clock.tractor.state is TractorState.READY and clock.tractor.commands_ignored > 0


def test_the_manual_driver_turns_the_wheel_and_the_curvature_holds():
    clock = ready_tractor()
    clock.run(0.5, torque=1.0)
    held = clock.tractor.curvature_1pm
    assert held > 0.0
    clock.run(0.5)
    assert clock.tractor.curvature_1pm == held


def test_a_left_command_turns_the_plant_left():
    """The sign end to end on the wheeled plant: a negative wire curvature turns the
    tractor to the left, i.e. its heading (clockwise from north) decreases."""
    assembly = IsobusAssembly(SimSettings(speed_mps=2.0, noise=False, start_heading_deg=90.0), 2.8)
    now = 0.0
    for f in assembly.start(now):
        pass
    for _ in range(int(0.55 / assembly.dt_s)):
        now += assembly.dt_s
        assembly.step(now)
    frame = gsc(0.0, CurvatureCommandStatus.NOT_INTENDED)
    assembly.can_input(frame.can_id, frame.data, now)
    start_heading = assembly.pose()[2]
    frame = gsc(-50.0)
    for i in range(int(3.0 / assembly.dt_s)):
        now += assembly.dt_s
        if i % 20 == 0:
            assembly.can_input(frame.can_id, frame.data, now)
        assembly.step(now)
    x, y, heading, _ = assembly.pose()
    assert assembly.tractor.state is TractorState.ENGAGED
    assert heading < start_heading - 5.0  # heading east, turned towards north: left
    assert y > 0.0
    assert assembly.wheel_angle_deg() == pytest.approx(math.degrees(math.atan(0.05 * 2.8)), abs=0.1)
