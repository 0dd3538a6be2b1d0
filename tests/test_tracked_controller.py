"""The emulated tracked-vehicle steering controller on the real pneumatic/track plant."""

import numpy as np
import pytest

from rowpilot.protocol import steering_serial as rs
from rowpilot.protocol.messages import ValveDirection
from rowpilot.protocol.angles import heading_error_left_deg
from rowpilot.sim import tracked
from rowpilot.sim.tracked_controller import TrackedControllerEmulator, TrackedControllerParams


def _run(emu, state, params, t0, t1, dt, rng, send=None, speed=0.55):
    t = t0
    while t < t1:
        if send is not None:
            for when, frame in list(send):
                if when <= t:
                    emu.receive(frame, t, state.heading_deg)
                    send.remove((when, frame))
        drive = emu.control(t, state.heading_deg, state.pneumatics.tank_mpa)
        state = tracked.step(params, state, tracked.TrackedInputs(drive.direction, drive.flow_pct, speed), dt, rng)
        t += dt
    return state, t


def test_setpoint_turns_the_vehicle_by_the_heading_change():
    params = tracked.TrackedParams().without_noise()
    rng = np.random.default_rng(0)
    state = tracked.TrackedState.initial(heading_deg=0.0, speed_mps=0.55)
    emu = TrackedControllerEmulator(TrackedControllerParams())
    seq = 0
    # 10 deg to the right (clockwise, the wire's positive) at 10 Hz like the paper's navigation computer
    frames = []
    for k in range(30):
        frames.append((k * 0.1, rs.encode_frame(rs.SteerSetpoint(rs.ControllerMode.AUTO, 0.0,
                                                                 target_heading_deg=10.0), seq)))
        seq += 1
    state, _ = _run(emu, state, params, 0.0, 3.0, 0.005, rng, send=frames)
    assert emu.mode is rs.ControllerMode.AUTO
    assert abs(heading_error_left_deg(10.0, state.heading_deg)) < 1.0


def test_comms_timeout_drops_to_manual_and_needs_a_manual_frame():
    emu = TrackedControllerEmulator(TrackedControllerParams())
    auto = rs.encode_frame(rs.ValveCommand(rs.ControllerMode.AUTO, rs.ValveSide.LEFT, 50.0), 1)
    emu.receive(auto, 0.0, 0.0)
    assert emu.control(0.0, 0.0, 0.4).direction is ValveDirection.LEFT
    # silence: manual between 200 and 250 ms (20 Hz loop)
    t = 0.0
    while emu.mode is rs.ControllerMode.AUTO:
        t += 0.001
        emu.control(t, 0.0, 0.4)
    assert 0.2 < t <= 0.25 + 1e-9
    assert emu.faults & rs.ControllerFault.COMMS_TIMEOUT
    assert emu.valves.direction is ValveDirection.NONE
    emu.receive(auto, t, 0.0)
    assert emu.mode is rs.ControllerMode.MANUAL  # not re-armed
    emu.receive(rs.encode_frame(rs.ValveCommand(rs.ControllerMode.MANUAL, rs.ValveSide.NONE, 0.0), 2), t, 0.0)
    emu.receive(auto, t, 0.0)
    assert emu.mode is rs.ControllerMode.AUTO


def test_status_frames_at_50hz_decode():
    emu = TrackedControllerEmulator(TrackedControllerParams())
    framer = rs.SerialFramer()
    frames = []
    for k in range(1000):  # 1 s at 1 kHz
        out = emu.status_due(k * 0.001, 123.45, 0.41, True, 0.0, 0.2)
        if out:
            frames += framer.feed(out)
    assert 49 <= len(frames) <= 51
    st = frames[-1].message
    assert isinstance(st, rs.ControllerStatus)
    assert st.heading_deg == pytest.approx(123.45) and st.air_pressure_mpa == pytest.approx(0.41)
    assert st.right_clutch_pull_pct == pytest.approx(20.0) and st.pump_on


def test_low_air_is_reported():
    emu = TrackedControllerEmulator(TrackedControllerParams())
    emu.control(0.0, 0.0, 0.1)
    assert emu.faults & rs.ControllerFault.LOW_AIR_PRESSURE
