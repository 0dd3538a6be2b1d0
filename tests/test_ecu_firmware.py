"""The emulated steering ECU firmware (sim/ecu.py) against the spec's ECU rules.

Spec docs/paper-wheeled-steering.md: CAN protocol ECU rules, driver override
(< 20 ms), 200 ms comms timeout, position PID with a rate ramp. The firmware is driven
tick by tick at its 1 kHz rate with time passed in, against a first-order stand-in
plant below (and, at the end, against sim.wheeled's full plant).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.steering_can import (
    ECU_TIMEOUT_S,
    HOST_TO_ECU_ID,
    EcuFault,
    EcuMode,
    HostCommand,
    counter_step,
    decode_ecu_status,
    encode_ecu_status,
    encode_host_command,
    radps_to_rate_code,
    rate_code_to_radps,
)
from rowpilot.sim.ecu import (
    SAFE_OUTPUTS,
    EcuFirmware,
    EcuOutputs,
    EcuParams,
    EcuSensors,
    hall_voltage_for_angle,
)

PERIOD_S = EcuParams().control_period_s
TICKS_PER_FRAME = 20  # the host sends 0x005 at 50 Hz


def manual_frame() -> bytes:
    return encode_host_command(HostCommand(EcuMode.MANUAL, 0.0, 1))


def auto_frame(target_deg: float = 0.0, rate_code: int = 255) -> bytes:
    return encode_host_command(HostCommand(EcuMode.AUTO, target_deg, rate_code))


@dataclass
class RampPlant:
    """Stand-in steering: with the clutch closed and the bridge on, the wheel's speed
    follows duty * max_rate through a first-order lag; with the clutch open the wheel
    stays where the driver leaves it. The other channels are test inputs."""

    params: EcuParams
    angle_deg: float = 0.0
    speed_degps: float = 0.0
    torque_mv: float = 0.0
    current_a: float = 2.0
    board_temp_c: float = 30.0
    supply_v: float = 12.6
    max_rate_degps: float = 45.0  # above the ECU's top 0.576 rad/s = 33 deg/s
    time_constant_s: float = 0.02
    hall_v_override: float | None = None  # a broken wire

    def sensors(self) -> EcuSensors:
        hall_v = hall_voltage_for_angle(self.params, self.angle_deg)
        return EcuSensors(
            wheel_sensor_v=hall_v if self.hall_v_override is None else self.hall_v_override,
            torque_mv=self.torque_mv,
            motor_current_a=self.current_a,
            supply_v=self.supply_v,
            board_temp_c=self.board_temp_c,
        )

    def step(self, outputs: EcuOutputs, dt_s: float) -> None:
        if not outputs.clutch_closed:
            self.speed_degps = 0.0
            return
        drive = outputs.pwm_duty * self.max_rate_degps if outputs.motor_enabled else 0.0
        self.speed_degps += (drive - self.speed_degps) * dt_s / self.time_constant_s
        self.angle_deg += self.speed_degps * dt_s


class Bench:
    """Firmware + plant stepped at the firmware rate on an integer tick count."""

    def __init__(self, params: EcuParams | None = None) -> None:
        self.params = params if params is not None else EcuParams()
        self.fw = EcuFirmware(self.params)
        self.plant = RampPlant(self.params)
        self.k = 0
        self.statuses: list[tuple[float, bytes]] = []
        self.trace: list[tuple[float, float, float]] = []  # (t, setpoint, angle)

    @property
    def now(self) -> float:
        return self.k * PERIOD_S

    def tick(self) -> EcuOutputs:
        t = self.now
        out = self.fw.control(self.plant.sensors(), t)
        self.plant.step(out, PERIOD_S)
        payload = self.fw.status_due(t)
        if payload is not None:
            self.statuses.append((t, payload))
        self.trace.append((t, self.fw.setpoint_deg, self.plant.angle_deg))
        self.k += 1
        return out

    def run(
        self,
        seconds: float,
        frame: bytes | None = None,
        until: Callable[[], bool] | None = None,
    ) -> float | None:
        """Tick for ``seconds``; send ``frame`` every 20 ms (first one now). Returns the
        time ``until`` first held after a tick, or None."""
        for i in range(round(seconds / PERIOD_S)):
            if frame is not None and i % TICKS_PER_FRAME == 0:
                self.fw.receive(HOST_TO_ECU_ID, frame, self.now)
            t = self.now
            self.tick()
            if until is not None and until():
                return t
        return None

    def engage(self, target_deg: float = 0.0, rate_code: int = 255) -> None:
        self.run(0.1, manual_frame())
        self.run(0.06, auto_frame(target_deg, rate_code))
        assert self.fw.mode is EcuMode.AUTO


# -- the ECU rules of the CAN protocol ---------------------------------------------------


def test_power_up_is_manual_with_the_clutch_open():
    bench = Bench()
    assert bench.tick() == SAFE_OUTPUTS
    assert bench.fw.mode is EcuMode.MANUAL


def test_manual_frame_opens_clutch_and_disables_motor():
    bench = Bench()
    bench.engage(target_deg=10.0)
    assert bench.fw.outputs.clutch_closed and bench.fw.outputs.motor_enabled
    bench.fw.receive(HOST_TO_ECU_ID, manual_frame(), bench.now)
    out = bench.tick()
    assert out == SAFE_OUTPUTS  # clutch open, bridge off, duty 0, on the very next tick
    assert bench.fw.mode is EcuMode.MANUAL
    assert bench.fw.faults == EcuFault.NONE  # an ordinary hand-back is not a fault


def test_any_mode_byte_other_than_2_means_manual():
    bench = Bench()
    bench.engage(target_deg=5.0)
    odd = bytes((0x01,)) + auto_frame(5.0)[1:]
    bench.fw.receive(HOST_TO_ECU_ID, odd, bench.now)
    assert bench.tick() == SAFE_OUTPUTS
    assert bench.fw.counters.nonstandard_mode_frames == 1


def test_auto_frame_closes_clutch_then_drives_after_the_engage_delay():
    bench = Bench()
    bench.run(0.1, manual_frame())
    bench.fw.receive(HOST_TO_ECU_ID, auto_frame(10.0), bench.now)
    engaged_at = bench.now
    out = bench.tick()
    assert out.clutch_closed and out.motor_enabled and out.pwm_duty == 0.0
    bench.run(bench.params.clutch_engage_delay_s - 2 * PERIOD_S)
    assert bench.fw.outputs.pwm_duty == 0.0  # clutch pulling in: no drive yet
    driving_at = bench.run(0.05, until=lambda: bench.fw.outputs.pwm_duty > 0.0)
    assert driving_at is not None
    assert driving_at - engaged_at == pytest.approx(bench.params.clutch_engage_delay_s, abs=1.5e-3)


@pytest.mark.parametrize("rate_code", [1, 128, 255])
def test_step_becomes_a_ramp_at_the_commanded_rate(rate_code):
    bench = Bench()
    bench.run(0.1, manual_frame())
    target = 12.0
    rate_degps = math.degrees(rate_code_to_radps(rate_code))
    bench.run(target / rate_degps + 1.5, auto_frame(target, rate_code))
    # The internal set-point is the ramp: exactly the commanded speed.
    ramp = [(t, sp) for t, sp, _ in bench.trace if 0.0 < sp < target]
    (t0, s0), (t1, s1) = ramp[5], ramp[-5]
    assert (s1 - s0) / (t1 - t0) == pytest.approx(rate_degps, rel=1e-6)
    # The wheel follows it at that speed (the PID's lag is constant during the ramp).
    t_low = next(t for t, _, a in bench.trace if a >= 0.25 * target)
    t_high = next(t for t, _, a in bench.trace if a >= 0.75 * target)
    assert 0.5 * target / (t_high - t_low) == pytest.approx(rate_degps, rel=0.05)
    # Spec results: steady-state error under 0.1 deg, overshoot under 1 %.
    assert abs(bench.plant.angle_deg - target) < 0.1
    assert max(a for _, _, a in bench.trace) < target * 1.01


def test_ramp_starts_from_the_wheels_present_angle():
    bench = Bench()
    bench.plant.angle_deg = -7.3  # the driver left the wheels here
    bench.run(0.1, manual_frame())
    bench.fw.receive(HOST_TO_ECU_ID, auto_frame(7.0), bench.now)
    bench.tick()
    assert bench.fw.setpoint_deg == pytest.approx(-7.3, abs=0.01)  # bumpless, no jump


def test_a_new_target_mid_ramp_turns_the_ramp():
    bench = Bench()
    bench.engage(target_deg=0.0)
    bench.run(0.2, auto_frame(20.0, 255))
    peak = bench.fw.setpoint_deg
    assert 0.0 < peak < 20.0
    bench.run(0.1, auto_frame(-20.0, 255))
    assert bench.fw.setpoint_deg < peak


# -- driver override -----------------------------------------------------------------


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_torque_beyond_800_mv_switches_to_manual_within_20_ms(sign):
    bench = Bench()
    bench.engage(target_deg=15.0, rate_code=100)
    frame = auto_frame(15.0, 100)
    # The driver grabs the wheel: the signal rises 0 -> 1200 mV over 30 ms.
    crossed_at = None
    for i in range(100):
        if i % TICKS_PER_FRAME == 0:
            bench.fw.receive(HOST_TO_ECU_ID, frame, bench.now)
        bench.plant.torque_mv = sign * min(1200.0, 40.0 * i)
        if crossed_at is None and abs(bench.plant.torque_mv) > 800.0:
            crossed_at = bench.now
        out = bench.tick()
        if bench.fw.mode is EcuMode.MANUAL:
            break
    assert crossed_at is not None
    assert bench.now - crossed_at < 0.020  # spec: measured switch time under 20 ms
    assert out == SAFE_OUTPUTS
    assert bench.fw.faults == EcuFault.DRIVER_OVERRIDE
    assert bench.fw.counters.overrides == 1


@pytest.mark.parametrize("torque_mv", [800.0, -800.0, 400.0, -150.0])
def test_torque_within_800_mv_keeps_auto(torque_mv):
    # Spec: a driver steering lightly gives up to +-400 mV, the motor turning the column
    # +-200 mV; only below -800 or above +800 mV is an override.
    bench = Bench()
    bench.engage(target_deg=5.0)
    bench.plant.torque_mv = torque_mv
    bench.run(0.5, auto_frame(5.0))
    assert bench.fw.mode is EcuMode.AUTO


def test_a_single_torque_spike_is_debounced():
    bench = Bench()
    bench.engage()
    bench.plant.torque_mv = 3000.0
    bench.tick()  # one ADC sample beyond the threshold (EMI)
    bench.plant.torque_mv = 0.0
    bench.run(0.1, auto_frame())
    assert bench.fw.mode is EcuMode.AUTO


def test_override_is_ignored_in_manual():
    bench = Bench()
    bench.run(0.1, manual_frame())
    bench.plant.torque_mv = 1500.0  # the driver steering hard by hand
    bench.run(0.1, manual_frame())
    assert bench.fw.faults == EcuFault.NONE


# -- comms timeout -------------------------------------------------------------------


def test_200_ms_silence_goes_manual_with_comms_timeout():
    bench = Bench()
    bench.engage(target_deg=5.0)
    last_frame = bench.now
    bench.fw.receive(HOST_TO_ECU_ID, auto_frame(5.0), last_frame)
    tripped = bench.run(1.0, until=lambda: bench.fw.mode is not EcuMode.AUTO)
    assert tripped is not None
    assert ECU_TIMEOUT_S < tripped - last_frame <= 0.220
    assert bench.fw.mode is EcuMode.MANUAL
    assert bench.fw.faults == EcuFault.COMMS_TIMEOUT
    assert bench.fw.outputs == SAFE_OUTPUTS


def test_comms_timeout_is_raised_in_manual_too():
    bench = Bench()
    bench.run(0.1, manual_frame())
    bench.run(0.25)
    assert bench.fw.faults == EcuFault.COMMS_TIMEOUT
    bench.run(0.02, manual_frame())  # the host is back
    assert bench.fw.faults == EcuFault.NONE


# -- re-engagement ("not intended to steer" first) -----------------------------------


def test_auto_is_refused_at_power_up_until_a_manual_frame():
    bench = Bench()
    bench.run(0.2, auto_frame(5.0))
    assert bench.fw.mode is EcuMode.MANUAL
    assert bench.fw.counters.auto_refused == 10
    bench.fw.receive(HOST_TO_ECU_ID, manual_frame(), bench.now)
    bench.run(0.04, auto_frame(5.0))
    assert bench.fw.mode is EcuMode.AUTO


def test_no_reengage_after_override_without_a_manual_frame():
    bench = Bench()
    bench.engage(target_deg=5.0)
    bench.plant.torque_mv = 1000.0
    bench.run(0.02, auto_frame(5.0))
    assert bench.fw.mode is EcuMode.MANUAL
    bench.plant.torque_mv = 0.0  # the driver lets go
    refused_before = bench.fw.counters.auto_refused
    bench.run(0.5, auto_frame(5.0))  # a host that keeps asking for auto
    assert bench.fw.mode is EcuMode.MANUAL
    assert bench.fw.outputs == SAFE_OUTPUTS
    assert bench.fw.counters.auto_refused - refused_before == 25
    assert bench.fw.faults == EcuFault.DRIVER_OVERRIDE  # latched until acknowledged
    bench.run(0.02, manual_frame())
    assert bench.fw.faults == EcuFault.NONE
    bench.run(0.04, auto_frame(5.0))
    assert bench.fw.mode is EcuMode.AUTO


def test_no_reengage_after_timeout_without_a_manual_frame():
    bench = Bench()
    bench.engage()
    bench.run(0.3)  # host silent
    assert bench.fw.faults == EcuFault.COMMS_TIMEOUT
    bench.run(0.2, auto_frame())  # host back, straight to auto
    assert bench.fw.mode is EcuMode.MANUAL
    bench.run(0.02, manual_frame())
    bench.run(0.04, auto_frame())
    assert bench.fw.mode is EcuMode.AUTO


def test_auto_is_refused_while_the_driver_holds_the_wheel():
    bench = Bench()
    bench.run(0.1, manual_frame())
    bench.plant.torque_mv = -900.0
    bench.run(0.1, auto_frame())
    assert bench.fw.mode is EcuMode.MANUAL
    assert bench.fw.outputs == SAFE_OUTPUTS  # the clutch never closed
    bench.plant.torque_mv = 0.0
    bench.run(0.04, auto_frame())
    assert bench.fw.mode is EcuMode.AUTO


# -- invalid frames --------------------------------------------------------------------


def _with(frame: bytes, index: int, *values: int) -> bytes:
    data = bytearray(frame)
    data[index : index + len(values)] = bytes(values)
    return bytes(data)


@pytest.mark.parametrize(
    "bad",
    [
        _with(auto_frame(), 7, 0),  # rate code 0
        _with(auto_frame(), 5, 0x03, 0x21),  # raw angle 801
        auto_frame()[:7],  # short
        auto_frame() + b"\x00",  # long
        b"",
    ],
    ids=["rate-code-0", "raw-801", "7-bytes", "9-bytes", "empty"],
)
def test_invalid_0x005_is_ignored_and_counted(bad):
    bench = Bench()
    bench.engage(target_deg=5.0)
    last_valid = bench.now
    bench.fw.receive(HOST_TO_ECU_ID, auto_frame(5.0), last_valid)
    # A host that now sends only garbage: the ECU keeps its last valid command (no
    # crash, no jump) and the timeout, not the garbage, ends auto.
    tripped = bench.run(1.0, bad, until=lambda: bench.fw.mode is not EcuMode.AUTO)
    assert bench.fw.counters.invalid_frames >= 10
    assert tripped is not None and ECU_TIMEOUT_S < tripped - last_valid <= 0.220
    assert bench.fw.faults == EcuFault.COMMS_TIMEOUT


def test_other_ids_are_filtered():
    bench = Bench()
    bench.run(0.1, manual_frame())
    bench.fw.receive(0x006, auto_frame(), bench.now)
    bench.fw.receive(0x105, auto_frame(), bench.now)
    assert bench.fw.counters.frames_filtered == 2
    assert bench.fw.counters.frames_received == 5


@settings(max_examples=150, deadline=None)
@given(
    frames=st.lists(
        st.tuples(st.sampled_from([HOST_TO_ECU_ID, 0x006, 0x7FF]), st.binary(max_size=12)),
        max_size=20,
    )
)
def test_no_frame_content_crashes_the_firmware(frames):
    bench = Bench()
    for can_id, data in frames:
        bench.fw.receive(can_id, data, bench.now)
        out = bench.tick()
        assert -1.0 <= out.pwm_duty <= 1.0
        decode_ecu_status(encode_ecu_status(bench.fw.status()))  # always encodable


# -- protection ------------------------------------------------------------------------


def test_sustained_over_current_trips_to_fault():
    bench = Bench()
    bench.engage()
    bench.plant.current_a = 70.0  # stalled motor
    bench.run(0.05, auto_frame())
    assert bench.fw.mode is EcuMode.AUTO  # a start-up surge is allowed
    tripped = bench.run(0.2, auto_frame(), until=lambda: bench.fw.mode is not EcuMode.AUTO)
    assert tripped is not None
    assert bench.fw.mode is EcuMode.FAULT
    assert bench.fw.faults == EcuFault.OVER_CURRENT
    assert bench.fw.outputs == SAFE_OUTPUTS
    bench.plant.current_a = 0.0
    bench.run(0.02, manual_frame())  # acknowledged: the latch clears
    assert bench.fw.mode is EcuMode.MANUAL and bench.fw.faults == EcuFault.NONE


def test_over_temperature_trips_and_clears_with_hysteresis():
    bench = Bench()
    bench.engage()
    bench.plant.board_temp_c = 90.0
    bench.run(0.02, auto_frame())
    assert bench.fw.mode is EcuMode.FAULT and bench.fw.faults == EcuFault.OVER_TEMPERATURE
    bench.plant.board_temp_c = 80.0  # below the trip, above the clear threshold
    bench.run(0.1, manual_frame())
    assert bench.fw.faults == EcuFault.OVER_TEMPERATURE
    bench.run(0.1, auto_frame())
    assert bench.fw.mode is EcuMode.FAULT
    bench.plant.board_temp_c = 70.0
    bench.run(0.04, manual_frame())
    assert bench.fw.mode is EcuMode.MANUAL and bench.fw.faults == EcuFault.NONE
    bench.run(0.04, auto_frame())
    assert bench.fw.mode is EcuMode.AUTO


@pytest.mark.parametrize("hall_v", [0.0, 5.0, hall_voltage_for_angle(EcuParams(), 60.0)])
def test_broken_wheel_angle_sensor_trips_to_sensor_fault(hall_v):
    bench = Bench()
    bench.engage()
    bench.plant.hall_v_override = hall_v
    bench.run(0.05, auto_frame())
    assert bench.fw.mode is EcuMode.FAULT
    assert bench.fw.faults == EcuFault.SENSOR_FAULT
    assert bench.fw.outputs == SAFE_OUTPUTS


def test_a_dead_adc_channel_trips_without_driving_the_motor_wild():
    bench = Bench()
    bench.engage(target_deg=5.0)
    bench.plant.hall_v_override = math.nan
    for _ in range(20):
        out = bench.tick()
        assert math.isfinite(out.pwm_duty)
    assert bench.fw.faults == EcuFault.SENSOR_FAULT and out == SAFE_OUTPUTS
    decode_ecu_status(encode_ecu_status(bench.fw.status()))


# -- 0x006 status ----------------------------------------------------------------------


def test_status_frames_at_50_hz_decode_and_report_the_state():
    bench = Bench()
    bench.run(0.1, manual_frame())
    bench.run(1.0, auto_frame(8.0, 200))
    times = [t for t, _ in bench.statuses]
    assert len(times) == 55  # 1.1 s at 50 Hz, the first at t = 0
    assert all(b - a == pytest.approx(0.020, abs=1e-9) for a, b in zip(times, times[1:]))
    decoded = [decode_ecu_status(payload) for _, payload in bench.statuses]
    assert all(counter_step(a.counter, b.counter) == 1 for a, b in zip(decoded, decoded[1:]))
    first, last = decoded[0], decoded[-1]
    assert first.mode is EcuMode.MANUAL and not first.clutch_closed
    assert last.mode is EcuMode.AUTO and last.clutch_closed
    assert last.wheel_angle_deg == pytest.approx(8.0, abs=0.1)
    assert last.torque_mv == 0.0
    assert last.motor_current_a == 2.0
    assert last.board_temp_c == 30.0
    assert last.supply_v == 12.6
    assert last.faults == EcuFault.NONE


def test_status_resynchronises_after_a_stall_instead_of_bursting():
    fw = EcuFirmware()
    assert fw.status_due(0.0) is not None
    assert fw.status_due(0.01) is None
    assert fw.status_due(0.5) is not None  # late by 460 ms: one frame, not 24
    assert fw.status_due(0.51) is None
    assert fw.status_due(0.52) is not None


def test_status_saturates_readings_into_the_frame():
    bench = Bench()
    bench.plant.angle_deg = 43.0  # on the mechanical stop, beyond the frame's +-40
    bench.plant.current_a = 300.0
    bench.plant.torque_mv = -2000.0
    bench.tick()
    status = decode_ecu_status(bench.statuses[-1][1])
    assert status.wheel_angle_deg == 40.0
    assert status.motor_current_a == 127.5
    assert status.torque_mv == -2000.0


# -- against sim.wheeled's full plant ----------------------------------------------------


def test_with_the_wheeled_plant_a_step_ramps_and_settles_and_override_trips():
    from rowpilot.sim import wheeled
    from rowpilot.sim.ecu_runner import EcuSimulation, WheeledEcuPlant, ecu_params_for

    params = wheeled.WheeledParams()
    plant = WheeledEcuPlant(params, np.random.default_rng(7))
    fw = EcuFirmware(ecu_params_for(params))
    sim = EcuSimulation(fw, plant)
    code = radps_to_rate_code(0.576)
    for k in range(1500):
        t = k * PERIOD_S
        if k % TICKS_PER_FRAME == 0:
            sim.receive(HOST_TO_ECU_ID, manual_frame() if k < 100 else auto_frame(10.0, code), t)
        sim.tick(t)
    assert fw.mode is EcuMode.AUTO and plant.state.clutch_closed
    assert fw.wheel_angle_deg == pytest.approx(10.0, abs=0.2)  # within ADC/noise
    # The driver grabs the wheel with 15 N·m.
    plant.environment = replace(plant.environment, driver_torque_nm=-15.0)
    crossed = None
    for k in range(1500, 1600):
        t = k * PERIOD_S
        if crossed is None and abs(plant.sensors().torque_mv) > 800.0:
            crossed = t
        sim.tick(t)
        if fw.mode is EcuMode.MANUAL:
            break
    assert crossed is not None and fw.faults == EcuFault.DRIVER_OVERRIDE
    assert t - crossed < 0.020
