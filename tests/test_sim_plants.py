"""Sanity tests of the simulator's plant models (sim/dcmotor, wheeled, pneumatics, tracked, world).

Specs: docs/paper-wheeled-steering.md, docs/paper-orchard-navigation.md.
Every test runs with fixed seeds; "noise off" means the params' noise block is zeroed.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from rowpilot.services.steering.ackermann import right_wheel_from_bicycle
from rowpilot.sim.dcmotor import (
    RPM_PER_RADPS,
    DCMotorParams,
    DCMotorState,
    no_load_speed_radps,
    steady_state,
    step_motor,
)
from rowpilot.sim.pneumatics import (
    PneumaticParams,
    PneumaticState,
    ValveDirection,
    cylinder_equilibrium_travel,
    pressure_switch,
    step_pneumatics,
)
from rowpilot.sim.tracked import TrackedInputs, TrackedParams, TrackedState, clutch_speed_factor
from rowpilot.sim.tracked import step as tracked_step
from rowpilot.sim.wheeled import (
    WheeledInputs,
    WheeledParams,
    WheeledSensorParams,
    WheeledState,
    adc_counts,
    bicycle_pose_step,
    hall_counts_to_sensor_deg,
    hall_voltage_v,
    measure,
    orbitrol_meter_update,
    torque_signal_mv,
    torsion_torque_nm,
)
from rowpilot.sim.wheeled import step as wheeled_step
from rowpilot.sim.world import OpenField, Orchard, OrchardLayout, Terrain

MOTOR = DCMotorParams.spec_12v_130w()
RATED_SPEED_RADPS = 1050.0 / RPM_PER_RADPS  # spec: 1050 r/min
RATED_LOAD_NM = 130.0 / RATED_SPEED_RADPS  # spec: 130 W at rated speed -> 1.18 N·m output
QUIET = WheeledParams().without_noise()
QUIET_TRACKED = TrackedParams().without_noise()


def fit_circle(points: np.ndarray) -> tuple[float, float, float]:
    """Least-squares (Kasa) circle fit: centre x, centre y, radius."""
    a = np.column_stack((2.0 * points[:, 0], 2.0 * points[:, 1], np.ones(len(points))))
    b = (points**2).sum(axis=1)
    cx, cy, c = np.linalg.lstsq(a, b, rcond=None)[0]
    return float(cx), float(cy), math.sqrt(c + cx * cx + cy * cy)


def run_wheeled(params, state, inputs_at, seconds, dt_s=1e-3, seed=0):
    """Step the wheeled plant; `inputs_at(k)` gives the inputs of step k. Returns all states."""
    rng = np.random.default_rng(seed)
    states = []
    for k in range(int(round(seconds / dt_s))):
        state = wheeled_step(params, state, inputs_at(k), dt_s, rng)
        states.append(state)
    return states


def closed_clutch_start(params=QUIET, bicycle_angle_deg=0.0):
    """A wheeled plant at rest with the clutch already engaged."""
    state = WheeledState.initial(params, bicycle_angle_deg=bicycle_angle_deg)
    return run_wheeled(params, state, lambda k: WheeledInputs(clutch_closed=True), 0.05)[-1]


def torque_mv_trace(params, states):
    return np.array([torque_signal_mv(params.sensors, torsion_torque_nm(params, s)) for s in states])


# --------------------------------------------------------------------------- DC motor


def test_motor_constants_follow_the_stated_derivation():
    kt = 1.6 / 25.0  # max torque at rated current
    assert MOTOR.torque_constant_nm_per_a == pytest.approx(kt)
    assert MOTOR.back_emf_v_per_radps == MOTOR.torque_constant_nm_per_a
    assert MOTOR.armature_resistance_ohm == pytest.approx((12.0 - kt * RATED_SPEED_RADPS) / 25.0)
    assert MOTOR.electrical_time_constant_s == pytest.approx(1e-3)
    loss_nm = MOTOR.coulomb_friction_nm + MOTOR.viscous_friction_nms_per_rad * RATED_SPEED_RADPS
    assert loss_nm == pytest.approx(kt * 25.0 - RATED_LOAD_NM)


def test_motor_reaches_rated_point_under_rated_load():
    state = DCMotorState()
    for _ in range(1000):
        state = step_motor(MOTOR, state, 1.0, 12.0, 1e-3, resisting_torque_nm=RATED_LOAD_NM)
    # Tolerance 1 %: the rated figures are used exactly in the derivation.
    assert state.speed_rpm == pytest.approx(1050.0, rel=0.01)
    assert state.current_a == pytest.approx(25.0, rel=0.01)
    assert state.current_a * 12.0 - 130.0 == pytest.approx(170.0, rel=0.02)  # losses at the rated point


def test_motor_no_load_speed_matches_analysis_and_lies_above_rated():
    state = DCMotorState()
    for _ in range(1000):
        state = step_motor(MOTOR, state, 1.0, 12.0, 1e-3)
    expected_radps = no_load_speed_radps(MOTOR, 12.0)
    assert state.speed_radps == pytest.approx(expected_radps, rel=0.005)
    # No-load speed sits between the rated speed and the ideal V / Ke (about 1.47x rated).
    assert RATED_SPEED_RADPS < state.speed_radps < 12.0 / MOTOR.back_emf_v_per_radps
    assert 1.3 < state.speed_radps / RATED_SPEED_RADPS < 1.6


def test_stall_current_is_over_twice_rated_and_column_torque_is_the_spec_max():
    state = DCMotorState()
    for _ in range(50):
        state = step_motor(MOTOR, state, 1.0, 12.0, 1e-3, resisting_torque_nm=100.0)
    assert state.speed_radps == 0.0
    assert state.current_a == pytest.approx(12.0 / MOTOR.armature_resistance_ohm, rel=1e-6)
    assert state.current_a > 2.0 * 25.0  # spec: over 2x rated when stalled
    stall_motor_nm = MOTOR.torque_constant_nm_per_a * state.current_a - MOTOR.coulomb_friction_nm
    drive = QUIET.drive
    column_nm = stall_motor_nm * drive.worm_ratio * drive.worm_forward_efficiency
    assert column_nm == pytest.approx(30.0, rel=0.02)  # spec: max column torque 30 N·m
    assert drive.worm_forward_efficiency < 0.5  # consistent with a self-locking worm


def test_armature_update_is_exact_for_a_locked_rotor_at_one_ms():
    state = step_motor(MOTOR, DCMotorState(), 1.0, 12.0, 1e-3, resisting_torque_nm=100.0)
    stall_a = 12.0 / MOTOR.armature_resistance_ohm
    assert state.current_a == pytest.approx(stall_a * (1.0 - math.exp(-1.0)), rel=1e-9)


def test_motor_integration_is_step_independent_up_to_one_ms():
    coarse, fine = DCMotorState(), DCMotorState()
    for _ in range(60):
        coarse = step_motor(MOTOR, coarse, 0.8, 12.0, 1e-3, resisting_torque_nm=0.3)
    for _ in range(6000):
        fine = step_motor(MOTOR, fine, 0.8, 12.0, 1e-5, resisting_torque_nm=0.3)
    assert coarse.speed_radps == pytest.approx(fine.speed_radps, rel=0.01)
    assert coarse.current_a == pytest.approx(fine.current_a, rel=0.02)
    expected_radps, expected_a = steady_state(MOTOR, 0.8 * 12.0, 0.3)
    assert coarse.speed_radps == pytest.approx(expected_radps, rel=0.01)
    assert coarse.current_a == pytest.approx(expected_a, rel=0.02)


def test_disabled_bridge_lets_the_current_die_without_reversing():
    state = DCMotorState()
    for _ in range(200):
        state = step_motor(MOTOR, state, 1.0, 12.0, 1e-3)
    currents = []
    for _ in range(20):
        state = step_motor(MOTOR, state, 1.0, 12.0, 1e-4, bridge_enabled=False)
        currents.append(state.current_a)
    assert min(currents) >= 0.0
    assert currents[-1] == 0.0
    assert state.speed_radps > 0.0  # coasting, not braked


# --------------------------------------------------------------------------- wheeled chain


def test_no_spontaneous_motion_with_zero_inputs():
    start = WheeledState.initial(QUIET)
    for clutch in (False, True):
        end = run_wheeled(QUIET, start, lambda k, c=clutch: WheeledInputs(clutch_closed=c), 2.0)[-1]
        for name in (
            "motor_current_a",
            "motor_speed_radps",
            "column_angle_rad",
            "column_speed_radps",
            "handwheel_angle_rad",
            "handwheel_speed_radps",
            "meter_angle_rad",
            "bicycle_angle_deg",
            "x_m",
            "y_m",
            "yaw_rad",
            "lateral_slip_mps",
        ):
            assert getattr(end, name) == getattr(start, name), name


def test_straight_driving_stays_straight():
    start = WheeledState.initial(QUIET, heading_deg=37.0)
    end = run_wheeled(QUIET, start, lambda k: WheeledInputs(speed_mps=5.0), 20.0, dt_s=0.01)[-1]
    assert abs(end.yaw_rad - start.yaw_rad) < 1e-9
    assert math.hypot(end.x_m - start.x_m, end.y_m - start.y_m) == pytest.approx(100.0, rel=1e-9)
    assert end.heading_deg == pytest.approx(37.0, abs=1e-9)


@pytest.mark.parametrize("d_deg", [5.0, 20.0, -35.0])
def test_bicycle_turn_radius_is_wheelbase_over_tan(d_deg):
    x, y, yaw = 0.0, 0.0, 0.3
    points = []
    for _ in range(400):
        x, y, yaw = bicycle_pose_step(x, y, yaw, 2.0, d_deg, 2.5, 0.05)
        points.append((x, y))
    _, _, radius = fit_circle(np.array(points))
    assert radius == pytest.approx(2.5 / math.tan(math.radians(abs(d_deg))), rel=1e-6)


def test_full_chain_turn_radius_and_direction():
    params = replace(QUIET, orbitrol=replace(QUIET.orbitrol, leak_per_s=0.0))
    start = WheeledState.initial(params, bicycle_angle_deg=20.0)
    states = run_wheeled(params, start, lambda k: WheeledInputs(speed_mps=2.0), 10.0, dt_s=0.01)
    cx, _, radius = fit_circle(np.array([(s.x_m, s.y_m) for s in states]))
    assert radius == pytest.approx(2.5 / math.tan(math.radians(20.0)), rel=1e-6)
    assert cx < 0.0  # heading north, positive angle: the centre is to the west (left)
    assert states[10].heading_deg > 300.0  # turning left = heading decreasing through north


def test_orbitrol_deadband_backlash():
    deadband = math.radians(QUIET.orbitrol.deadband_column_deg)
    assert orbitrol_meter_update(0.0, 0.9 * deadband, deadband) == 0.0
    assert orbitrol_meter_update(0.0, 1.5 * deadband, deadband) == pytest.approx(0.5 * deadband)
    assert orbitrol_meter_update(0.0, -1.5 * deadband, deadband) == pytest.approx(-0.5 * deadband)
    # Through the plant: a column turned by 3 deg (inside the 4 deg deadband) moves no wheel;
    # 6 deg moves the wheels by (6 - 4) / 360 of a column turn's worth.
    for column_deg, expected_wheel_deg in ((3.0, 0.0), (6.0, 2.0 / 360.0 * QUIET.orbitrol.wheel_deg_per_column_rev)):
        column_rad = math.radians(column_deg)
        state = replace(WheeledState.initial(QUIET), column_angle_rad=column_rad, handwheel_angle_rad=column_rad)
        after = wheeled_step(QUIET, state, WheeledInputs(), 1e-3, np.random.default_rng(0))
        assert after.bicycle_angle_deg == pytest.approx(expected_wheel_deg, abs=1e-12)


def test_orbitrol_leaks_back_under_load_and_holds_at_standstill():
    start = closed_clutch_start(bicycle_angle_deg=20.0)
    moving = run_wheeled(QUIET, start, lambda k: WheeledInputs(clutch_closed=True, speed_mps=2.0), 1.0)[-1]
    drift_degps = start.bicycle_angle_deg - moving.bicycle_angle_deg
    assert drift_degps == pytest.approx(QUIET.orbitrol.leak_per_s * 20.0, rel=0.02)  # 0.2 deg/s
    assert 0.0 < drift_degps < 1.0  # a fraction of a degree per second
    assert moving.column_angle_rad == start.column_angle_rad  # the column did not move
    parked = run_wheeled(QUIET, start, lambda k: WheeledInputs(clutch_closed=True), 1.0)[-1]
    assert parked.bicycle_angle_deg == start.bicycle_angle_deg


def test_self_locking_worm_holds_the_column_against_the_driver():
    start = closed_clutch_start()
    states = run_wheeled(
        QUIET, start, lambda k: WheeledInputs(clutch_closed=True, driver_torque_nm=min(5.0, 10.0 * k / 1000)), 1.0
    )
    assert states[-1].column_angle_rad == 0.0
    assert states[-1].bicycle_angle_deg == 0.0
    # All of it on the torsion bar, less what the steering wheel's own static friction holds.
    friction_mv = QUIET.sensors.torque_mv_per_nm * QUIET.drive.handwheel_coulomb_nm
    assert torque_mv_trace(QUIET, states)[-1] == pytest.approx(400.0, abs=friction_mv)
    # The same driver with the clutch open turns the column and steers.
    free = run_wheeled(
        QUIET, WheeledState.initial(QUIET), lambda k: WheeledInputs(driver_torque_nm=min(5.0, 10.0 * k / 1000)), 1.0
    )
    assert free[-1].bicycle_angle_deg > 5.0


def test_clutch_engages_and_releases_within_the_switch_time():
    states = run_wheeled(QUIET, WheeledState.initial(QUIET), lambda k: WheeledInputs(clutch_closed=True), 0.05)
    engage_ms = next(k for k, s in enumerate(states) if s.clutch_closed) + 1
    assert 10 <= engage_ms <= 30
    released = run_wheeled(QUIET, states[-1], lambda k: WheeledInputs(clutch_closed=False), 0.05)
    release_ms = next(k for k, s in enumerate(released) if not s.clutch_closed) + 1
    assert release_ms < 20  # spec: measured switch time under 20 ms


def test_motor_top_speed_gives_about_the_papers_top_wheel_rate():
    start = closed_clutch_start(bicycle_angle_deg=-35.0)
    states = run_wheeled(QUIET, start, lambda k: WheeledInputs(clutch_closed=True, pwm_duty=1.0), 1.2)
    rate_radps = math.radians((states[1100].bicycle_angle_deg - states[600].bicycle_angle_deg) / 0.5)
    assert rate_radps == pytest.approx(0.581, rel=0.1)  # spec: 0.581 rad/s at the motor's top speed
    assert states[-1].bicycle_angle_deg > 0.0  # positive duty steers left


def test_torque_signal_auto_turning_stays_inside_the_spec_band():
    start = closed_clutch_start(bicycle_angle_deg=-35.0)
    # The ECU ramps the target, so the duty builds up over ~0.2 s rather than stepping.
    ramped = run_wheeled(QUIET, start, lambda k: WheeledInputs(clutch_closed=True, pwm_duty=min(1.0, k / 200)), 1.0)
    assert np.max(np.abs(torque_mv_trace(QUIET, ramped))) <= 200.0  # spec: auto within +-200 mV
    # Even a full-duty step from rest must not look like a driver override.
    stepped = run_wheeled(QUIET, start, lambda k: WheeledInputs(clutch_closed=True, pwm_duty=1.0), 1.0)
    trace = torque_mv_trace(QUIET, stepped)
    assert np.max(np.abs(trace)) < 800.0
    assert np.max(np.abs(trace[500:])) <= 200.0


def test_torque_signal_driver_steering_and_grab():
    start = WheeledState.initial(QUIET, bicycle_angle_deg=-35.0)
    steering = run_wheeled(QUIET, start, lambda k: WheeledInputs(driver_torque_nm=min(3.0, 3.0 * k / 300)), 1.0)
    trace = torque_mv_trace(QUIET, steering)
    assert np.max(np.abs(trace)) <= 400.0  # spec: driver steering -400..+400 mV
    assert trace[-1] > 150.0
    assert steering[-1].bicycle_angle_deg > start.bicycle_angle_deg + 10.0
    # A driver who grabs the wheel while the motor turns it: beyond the 800 mV override.
    turning = run_wheeled(QUIET, closed_clutch_start(), lambda k: WheeledInputs(clutch_closed=True, pwm_duty=0.5), 0.3)
    grab = run_wheeled(
        QUIET,
        turning[-1],
        lambda k: WheeledInputs(clutch_closed=True, pwm_duty=0.5, driver_torque_nm=-min(12.0, 12.0 * k / 100)),
        0.3,
    )
    assert np.min(torque_mv_trace(QUIET, grab)) < -800.0


def test_hall_sensor_linearity_within_spec():
    sensors = WheeledSensorParams()
    angles = np.linspace(0.0, 359.9, 3600)
    volts = np.array([hall_voltage_v(sensors, a) for a in angles])
    ideal = angles / 360.0 * 5.0
    assert np.max(np.abs(volts - ideal)) <= 0.003 * 5.0  # spec: linearity 0.3 %
    assert np.max(np.abs(volts - ideal)) > 0.001 * 5.0  # the nonlinearity is really there
    # Through the divider and 12-bit ADC: 0.3 % of 360 deg plus one LSB.
    lsb_deg = hall_counts_to_sensor_deg(sensors, 1)
    counts = [adc_counts(sensors, v * sensors.divider_5v_to_adc) for v in volts]
    read = np.array([hall_counts_to_sensor_deg(sensors, c) for c in counts])
    assert np.max(np.abs(read - angles)) <= 0.003 * 360.0 + lsb_deg


def test_measure_reports_the_right_wheel_and_the_other_channels():
    state = replace(WheeledState.initial(QUIET, bicycle_angle_deg=15.0), motor_current_a=5.0, board_temp_c=47.0)
    reading = measure(QUIET, state, np.random.default_rng(0))
    sensors, geometry = QUIET.sensors, QUIET.geometry
    right_deg = right_wheel_from_bicycle(15.0, geometry.wheelbase_m, geometry.kingpin_track_m)
    sensor_zero = sensors.hall_zero_deg + sensors.hall_mount_offset_deg
    # Within the sensor's own 0.3 % error plus one LSB.
    assert hall_counts_to_sensor_deg(sensors, reading.hall_counts) - sensor_zero == pytest.approx(right_deg, abs=1.2)
    assert reading.motor_current_a == pytest.approx(5.0, abs=0.02)
    assert reading.board_temp_c == pytest.approx(47.0, abs=0.2)
    assert reading.supply_v == pytest.approx(12.0, abs=0.02)
    # Spec figures: 5 mΩ x 51 = 0.255 V/A saturates the 3.3 V ADC at 12.9 A.
    heavy = measure(QUIET, replace(state, motor_current_a=25.0), np.random.default_rng(0))
    assert heavy.current_counts == (1 << sensors.adc_bits) - 1
    assert heavy.motor_current_a == pytest.approx(3.3 / 0.255, rel=1e-6)


def test_board_heats_with_motor_current():
    start = closed_clutch_start(bicycle_angle_deg=42.0)  # at the stop: the column turns against the relief
    states = run_wheeled(QUIET, start, lambda k: WheeledInputs(clutch_closed=True, pwm_duty=1.0), 30.0, dt_s=0.01)
    idle = run_wheeled(QUIET, start, lambda k: WheeledInputs(clutch_closed=True), 30.0, dt_s=0.01)
    assert states[-1].motor_current_a > 20.0
    temps = [s.board_temp_c for s in states]
    assert all(b >= a for a, b in zip(temps, temps[1:]))
    # ~11 W into 4 K/W with a 320 s time constant: about 4 K above the idle board after 30 s.
    assert 2.0 < states[-1].board_temp_c - idle[-1].board_temp_c < 6.0


def test_wheeled_determinism_per_seed():
    params = WheeledParams()
    start = WheeledState.initial(params)

    def trajectory(seed):
        rng = np.random.default_rng(seed)
        state, out = start, []
        for k in range(500):
            state = wheeled_step(params, state, WheeledInputs(speed_mps=3.0, driver_torque_nm=2.0), 0.01, rng)
            out.append((state.x_m, state.y_m, state.yaw_rad, measure(params, state, rng).torque_mv))
        return out

    assert trajectory(7) == trajectory(7)
    assert trajectory(7) != trajectory(8)


# --------------------------------------------------------------------------- pneumatics


def test_pressure_switch_hysteresis_logic():
    p = PneumaticParams()
    assert pressure_switch(p, False, 0.199) is True
    assert pressure_switch(p, False, 0.3) is False
    assert pressure_switch(p, True, 0.3) is True
    assert pressure_switch(p, True, 0.551) is False
    assert pressure_switch(p, True, 0.55) is True


def test_pressure_switch_cycle_in_simulation():
    p = PneumaticParams()
    state = PneumaticState(tank_mpa=0.25, pump_on=False)
    switches = []
    # 150 s of a valve toggling every 0.5 s at full flow, stepped at the internal sub-step so
    # the recorded pressure is the one the switch saw.
    for k in range(30000):
        direction = ValveDirection.LEFT if (k // 100) % 2 == 0 else ValveDirection.NONE
        new = step_pneumatics(p, state, direction, 100.0, p.max_substep_s)
        if new.pump_on != state.pump_on:
            switches.append((new.pump_on, state.tank_mpa))
        state = new
    on_pressures = [mpa for on, mpa in switches if on]
    off_pressures = [mpa for on, mpa in switches if not on]
    assert on_pressures and off_pressures
    assert all(0.199 < mpa < 0.2 for mpa in on_pressures)  # on just below 0.2 MPa
    assert all(0.55 < mpa < 0.551 for mpa in off_pressures)  # off just above 0.55 MPa
    assert state.pump_run_s < 140.0  # the pump does not run continuously


def test_stroke_consumption_is_the_ideal_gas_volume():
    p = PneumaticParams()
    state = PneumaticState(tank_mpa=0.5, pump_on=False)
    for _ in range(50):
        state = step_pneumatics(p, state, ValveDirection.RIGHT, 100.0, 0.01)
    assert state.right_travel == 1.0
    expected_drop = (0.5 + p.atmospheric_mpa) * p.cylinder_volume_l / p.tank_volume_l
    leak_drop = 0.5 * p.atmospheric_mpa * p.leak_free_air_lpm_at_switch_off / 60.0 / p.tank_volume_l
    assert 0.5 - state.tank_mpa == pytest.approx(expected_drop + leak_drop, rel=0.02)


def test_cylinder_does_not_act_below_its_minimum_pressure():
    p = PneumaticParams()
    assert cylinder_equilibrium_travel(p, 0.15) == 0.0
    assert cylinder_equilibrium_travel(p, 0.10) == 0.0
    assert 0.0 < cylinder_equilibrium_travel(p, 0.16) < 1.0
    state = PneumaticState(tank_mpa=0.14, pump_on=True)
    for _ in range(50):
        state = step_pneumatics(p, state, ValveDirection.LEFT, 100.0, 0.01)
    assert state.tank_mpa < 0.15
    assert state.left_travel == 0.0


def test_flow_sets_the_pull_rate_and_springs_return():
    p = PneumaticParams()
    half = PneumaticState(tank_mpa=0.5)
    full = PneumaticState(tank_mpa=0.5)
    for _ in range(10):
        half = step_pneumatics(p, half, ValveDirection.LEFT, 50.0, 0.01)
        full = step_pneumatics(p, full, ValveDirection.LEFT, 100.0, 0.01)
    assert full.left_travel == pytest.approx(2.0 * half.left_travel, rel=1e-9)
    assert full.left_travel == pytest.approx(0.1 / p.pull_full_stroke_s, rel=1e-9)
    for _ in range(30):
        full = step_pneumatics(p, full, ValveDirection.NONE, 100.0, 0.01)
    assert full.left_travel == 0.0


# --------------------------------------------------------------------------- tracked vehicle


def run_tracked(params, state, inputs, seconds, dt_s=0.01, seed=0):
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(int(round(seconds / dt_s))):
        state = tracked_step(params, state, inputs, dt_s, rng)
        states.append(state)
    return states


def test_clutch_travel_slips_the_track_linearly():
    assert clutch_speed_factor(0.0, 0.3) == 1.0
    assert clutch_speed_factor(0.3, 0.3) == 1.0
    assert clutch_speed_factor(0.65, 0.3) == pytest.approx(0.5)
    assert clutch_speed_factor(1.0, 0.3) == 0.0


@pytest.mark.parametrize(("direction", "turns_left"), [(ValveDirection.LEFT, True), (ValveDirection.RIGHT, False)])
def test_one_clutch_fully_pulled_pivots_on_half_the_track_distance(direction, turns_left):
    speed = 2.0 / 3.6
    start = TrackedState.initial(speed_mps=speed, tank_mpa=0.5)
    states = run_tracked(QUIET_TRACKED, start, TrackedInputs(direction, 100.0, speed), 20.0)
    pulled = [s for s in states if max(s.pneumatics.left_travel, s.pneumatics.right_travel) == 1.0]
    cx, _, radius = fit_circle(np.array([(s.x_m, s.y_m) for s in pulled]))
    assert radius == pytest.approx(0.5, rel=0.01)  # spec: R = L / 2 = 0.5 m
    assert (cx < 0.0) == turns_left  # heading north: a left turn centres west of the start
    assert (pulled[-1].heading_rate_degps < 0.0) == turns_left


def test_tracked_straight_with_noise_off_and_speed_limits():
    start = TrackedState.initial(heading_deg=100.0, speed_mps=6.1 / 3.6)
    states = run_tracked(QUIET_TRACKED, start, TrackedInputs(speed_cmd_mps=10.0), 60.0, dt_s=0.05)
    end = states[-1]
    assert abs(end.yaw_rad - start.yaw_rad) < 1e-9
    assert end.drive_speed_mps == pytest.approx(6.1 / 3.6)  # command clamped to 6.1 km/h
    assert math.hypot(end.x_m, end.y_m) == pytest.approx(60.0 * 6.1 / 3.6 * (1 - 0.03), rel=1e-9)


def test_tracked_no_spontaneous_motion():
    start = TrackedState.initial(tank_mpa=0.4)
    end = run_tracked(QUIET_TRACKED, start, TrackedInputs(), 5.0)[-1]
    assert (end.x_m, end.y_m, end.yaw_rad) == (start.x_m, start.y_m, start.yaw_rad)
    assert end.pneumatics.left_travel == end.pneumatics.right_travel == 0.0


def test_tracked_determinism_per_seed():
    params = TrackedParams()
    start = TrackedState.initial(speed_mps=0.55)
    inputs = TrackedInputs(ValveDirection.LEFT, 30.0, 0.55)

    def trajectory(seed):
        return [(s.x_m, s.y_m, s.yaw_rad) for s in run_tracked(params, start, inputs, 3.0, seed=seed)]

    assert trajectory(3) == trajectory(3)
    assert trajectory(3) != trajectory(4)


# --------------------------------------------------------------------------- world


def test_orchard_layout_and_tree_distances():
    layout = OrchardLayout(tree_jitter_m=0.0)
    orchard = Orchard.generate(layout, np.random.default_rng(0))
    assert len(orchard.trees_xy) == layout.tree_rows * 24  # 0..69 m every 3 m
    assert layout.free_lane_width_m == pytest.approx(2.5)
    lane = orchard.lane_centreline(2)
    assert lane.length_m == pytest.approx(70.0)
    assert lane.heading_deg == pytest.approx(0.0)
    x_m = orchard.lane_centre_east_m(2)
    assert orchard.min_distance_to_trees(x_m, 30.0) == pytest.approx(2.5)
    assert orchard.min_clearance_to_canopy(x_m, 30.0) == pytest.approx(1.25)
    assert orchard.min_distance_to_trees(orchard.tree_row_east_m(3), 31.0) == pytest.approx(1.0)
    assert orchard.headland_centre_north_m(True) > 70.0
    jittered = Orchard.generate(OrchardLayout(), np.random.default_rng(5))
    assert np.array_equal(jittered.trees_xy, Orchard.generate(OrchardLayout(), np.random.default_rng(5)).trees_xy)


def test_open_field_passes_alternate():
    passes = OpenField(width_m=30.0, pass_spacing_m=6.0).pass_lines()
    assert len(passes) == 5
    assert [round(p.heading_deg) for p in passes] == [0, 180, 0, 180, 0]
    assert passes[1].start[0] - passes[0].start[0] == pytest.approx(6.0)


def test_terrain_attitude_on_a_side_slope():
    terrain = Terrain.random(
        np.random.default_rng(0), slope_amplitude_deg=0.0, side_slope_deg=5.0, side_slope_downhill_heading_deg=90.0
    )
    roll_deg, pitch_deg = terrain.terrain_attitude(10.0, 20.0, 90.0)  # driving downhill (east)
    assert pitch_deg == pytest.approx(-5.0, abs=1e-9)
    assert roll_deg == pytest.approx(0.0, abs=1e-9)
    roll_deg, pitch_deg = terrain.terrain_attitude(10.0, 20.0, 0.0)  # north: the right side (east) is downhill
    assert roll_deg == pytest.approx(5.0, abs=1e-9)
    assert pitch_deg == pytest.approx(0.0, abs=1e-9)
    assert Terrain.flat().terrain_attitude(3.0, 4.0, 45.0) == (0.0, 0.0)


def test_random_terrain_is_smooth_bounded_and_seeded():
    terrain = Terrain.random(np.random.default_rng(11), slope_amplitude_deg=3.0)
    samples = [terrain.terrain_attitude(x, y, h) for x, y, h in np.random.default_rng(1).uniform(0, 100, (200, 3))]
    worst = max(max(abs(r), abs(p)) for r, p in samples)
    assert 0.5 < worst <= 3.0
    a = terrain.terrain_attitude(50.0, 50.0, 0.0)
    b = terrain.terrain_attitude(50.1, 50.0, 0.0)
    assert abs(a[0] - b[0]) < 0.1 and abs(a[1] - b[1]) < 0.1
    same = Terrain.random(np.random.default_rng(11), slope_amplitude_deg=3.0)
    other = Terrain.random(np.random.default_rng(12), slope_amplitude_deg=3.0)
    assert same.terrain_attitude(50.0, 50.0, 0.0) == a
    assert other.terrain_attitude(50.0, 50.0, 0.0) != a
