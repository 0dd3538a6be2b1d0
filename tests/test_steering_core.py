"""Steering core: wheeled set-point chain, WAS calibration, heading PID, actuator monitor.

Specs: docs/paper-wheeled-steering.md (Yang et al. 2020: Ackermann, CAN ranges, the
ECU ramps at the commanded angular speed) and docs/paper-orchard-navigation.md
(Xiong et al. 2017: heading PID, Δψ = θ, clutch steering). docs/steering.md.
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections import deque
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.messages import Mode, SteerRequest, ValveDirection, VehicleKind
from rowpilot.protocol.steering_can import RATE_MAX_RADPS, RATE_MIN_RADPS, rate_code_to_radps
from rowpilot.services.runtime.config import VehicleConfig, default_vehicle_config, vehicle_config_from_dict
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.steering.core import (
    ActuatorMonitor,
    ActuatorMonitorParams,
    CalibrationPoint,
    CommandSequence,
    SteeringFault,
    TrackedSteering,
    TrackedSteeringParams,
    WasCalibration,
    WasCalibrationError,
    WheeledSteering,
    WheeledSteeringParams,
    bicycle_angle_from_turn_radius_deg,
    fit_circle,
    fit_was_calibration,
    monitor_params_from_config,
    rear_axle_radius_from_point_radius_m,
    right_wheel_reference_from_turn_radius_deg,
    tracked_params_from_config,
    was_calibration_plan,
    wheeled_params_from_config,
    wheeled_setpoint,
)
from rowpilot.services.steering.heading_pid import (
    HeadingPid,
    HeadingPidParams,
    ValveOutput,
    heading_error_left_deg,
    wrap_deg,
    wrap_heading_deg,
)

L_M, B_M = 2.8, 1.6  # the sprayer chassis of the default config: wheelbase, kingpin track
T0 = 1_700_000_000.0  # a UNIX time for stamps
DEFAULTS = default_vehicle_config("t1", VehicleKind.WHEELED)  # parameters come from the config only


def wheeled_params(**changes: object) -> WheeledSteeringParams:
    return dataclasses.replace(wheeled_params_from_config(DEFAULTS), **changes)


def tracked_params(**changes: object) -> TrackedSteeringParams:
    return dataclasses.replace(tracked_params_from_config(DEFAULTS), **changes)


def pid_params(**changes: object) -> HeadingPidParams:
    return dataclasses.replace(HeadingPidParams.from_config(DEFAULTS.steering), **changes)


def monitor_params(**changes: object) -> ActuatorMonitorParams:
    return dataclasses.replace(monitor_params_from_config(DEFAULTS.steering), **changes)


def request(angle_deg: float, rate_radps: float = 0.3, stamp: float = T0) -> SteerRequest:
    return SteerRequest(stamp=stamp, angle_deg=angle_deg, rate_radps=rate_radps)


# -- wheeled set-point chain ----------------------------------------------------------------


def test_left_turn_right_wheel_is_outer() -> None:
    # Bicycle 10 deg left, L = 2.8, B = 1.6:
    #   rear-axle radius R = L / tan 10 = 2.8 / 0.17633 = 15.880 m (centre on the left)
    #   the right wheel's kingpin is B/2 = 0.8 m right of centre, so 16.680 m from it:
    #   tan(d_r) = 2.8 / 16.680 = 0.16787 -> d_r = 9.529 deg (outer wheel, smaller)
    #   (left wheel: 2.8 / 15.080 -> 10.519 deg; cot 9.529 - cot 10.519 = 5.957 - 5.386
    #    = 0.571 = B / L, the spec's Ackermann condition)
    sp = wheeled_setpoint(wheeled_params(), 10.0, 0.3)
    assert sp.right_wheel_deg == pytest.approx(9.529, abs=0.001)
    assert sp.ecu_target_deg == pytest.approx(9.529, abs=0.001)  # identity calibration
    assert sp.bicycle_deg == pytest.approx(10.0)
    assert not sp.clamped


def test_right_turn_right_wheel_is_inner() -> None:
    # Bicycle 10 deg right: R = -15.880 m; the right wheel is 15.880 - 0.8 = 15.080 m
    # from the centre: tan(d_r) = -2.8 / 15.080 -> d_r = -10.519 deg (inner, larger).
    sp = wheeled_setpoint(wheeled_params(), -10.0, 0.3)
    assert sp.right_wheel_deg == pytest.approx(-10.519, abs=0.001)
    assert not sp.clamped


def test_clamp_to_wheel_limit_in_a_right_turn() -> None:
    # Bicycle 40 deg right: R = -3.337 m, right wheel tan = -2.8 / 2.537 -> -47.82 deg,
    # beyond the +-40 deg the ECU accepts: clamped to -40; the bicycle angle that gives
    # -40 on the right wheel is -34.09 deg.
    sp = wheeled_setpoint(wheeled_params(), -40.0, 0.3)
    assert sp.right_wheel_deg == -40.0
    assert sp.ecu_target_deg == -40.0
    assert sp.bicycle_deg == pytest.approx(-34.091, abs=0.001)
    assert sp.clamped
    # Bicycle 40 deg LEFT: outer wheel 34.09 deg, inside the limit.
    left = wheeled_setpoint(wheeled_params(), 40.0, 0.3)
    assert left.right_wheel_deg == pytest.approx(34.091, abs=0.001) and not left.clamped


def test_clamp_beyond_ackermann_domain_and_configured_max() -> None:
    # 170 deg is a valid SignedAngle but no steering geometry: clamped, no exception.
    assert wheeled_setpoint(wheeled_params(), 170.0, 0.3).right_wheel_deg == 40.0
    assert wheeled_setpoint(wheeled_params(), -170.0, 0.3).right_wheel_deg == -40.0
    tight = wheeled_params(max_wheel_angle_deg=30.0)
    sp = wheeled_setpoint(tight, 60.0, 0.3)  # right wheel would be 49.2 deg
    assert sp.right_wheel_deg == 30.0 and sp.clamped


def test_calibration_moves_target_into_sensor_frame_and_can_range() -> None:
    # The sensor reads true + 1.5 deg (a mounting error, as in sim.wheeled):
    # true = sensor - 1.5, so zero_offset = -1.5, gain = 1; the ECU must be sent
    # true + 1.5. True 9.529 -> ECU 11.029.
    params = wheeled_params(calibration=WasCalibration(zero_offset_deg=-1.5, gain=1.0))
    sp = wheeled_setpoint(params, 10.0, 0.3)
    assert sp.ecu_target_deg == pytest.approx(9.529 + 1.5, abs=0.001)
    # True -40 -> ECU -38.5 (fine); true +40 would be ECU 41.5, beyond the CAN frame's
    # +40: clamped to ECU 40, i.e. true 38.5 deg.
    sp = wheeled_setpoint(params, 80.0, 0.3)
    assert sp.ecu_target_deg == 40.0
    assert sp.right_wheel_deg == pytest.approx(38.5)
    assert sp.clamped
    # Gain 1.02: sensor = (true - offset) / gain.
    params = wheeled_params(calibration=WasCalibration(zero_offset_deg=0.5, gain=1.02))
    sp = wheeled_setpoint(params, -10.0, 0.3)
    assert sp.ecu_target_deg == pytest.approx((-10.519 - 0.5) / 1.02, abs=0.001)


@pytest.mark.parametrize(
    ("rate_radps", "code"),
    [(0.157, 1), (0.576, 255), (0.0, 1), (0.1, 1), (0.096, 1), (1.0, 255), (0.3665, 128)],
)
def test_rate_code_boundaries(rate_radps: float, code: int) -> None:
    # w(n) = 0.157 + (n - 1) * 0.419 / 254: code 128 is 0.157 + 127 * 0.00165 = 0.3665.
    sp = wheeled_setpoint(wheeled_params(), 0.0, rate_radps)
    assert sp.rate_code == code
    assert sp.rate_radps == rate_code_to_radps(code)


def test_status_back_to_true_and_bicycle_angle() -> None:
    steering = WheeledSteering(wheeled_params(calibration=WasCalibration(-1.5, 1.0)))
    # ECU reads 11.029 -> true 9.529 -> bicycle 10 deg left.
    assert steering.true_wheel_angle(11.029) == pytest.approx(9.529)
    assert steering.bicycle_angle(11.029) == pytest.approx(10.0, abs=0.002)


@settings(max_examples=200, deadline=None)
@given(
    bicycle=st.floats(-30.0, 30.0),
    offset=st.floats(-5.0, 5.0),
    gain=st.floats(0.9, 1.1),
)
def test_setpoint_round_trip_through_an_ecu_closing_on_its_sensor(bicycle: float, offset: float, gain: float) -> None:
    # An ideal ECU drives its sensor reading to the target; the wheel's true angle is
    # then gain * target + offset, which must be the Ackermann right-wheel angle.
    steering = WheeledSteering(wheeled_params(calibration=WasCalibration(offset, gain)))
    sp = steering.setpoint(request(bicycle), T0)
    if not sp.clamped:
        assert steering.true_wheel_angle(sp.ecu_target_deg) == pytest.approx(sp.right_wheel_deg, abs=1e-9)
        assert steering.bicycle_angle(sp.ecu_target_deg) == pytest.approx(bicycle, abs=1e-6)
    assert -40.0 <= sp.ecu_target_deg <= 40.0


def test_wheeled_command_mode_sequence_and_stale_hold() -> None:
    steering = WheeledSteering(wheeled_params(calibration=WasCalibration(-1.5, 1.0), request_timeout_s=0.5))
    first = steering.command(T0)
    # Before any request: straight ahead (true 0 = ECU 1.5) in manual.
    assert first.mode is Mode.MANUAL and first.kind is VehicleKind.WHEELED
    assert first.target_angle_deg == pytest.approx(1.5)
    assert first.seq == 0
    steering.setpoint(request(10.0, 0.576), T0 + 0.01)
    fresh = steering.command(T0 + 0.02)
    assert fresh.mode is Mode.AUTO and fresh.seq == 1
    assert fresh.target_angle_deg == pytest.approx(11.029, abs=0.001)
    assert fresh.rate_radps == pytest.approx(RATE_MAX_RADPS)
    assert steering.command(T0 + 0.51).mode is Mode.AUTO  # 0.50 s old: still fresh
    stale = steering.command(T0 + 0.52)
    assert stale.mode is Mode.MANUAL  # stale: ask for manual...
    assert stale.target_angle_deg == fresh.target_angle_deg  # ...holding the last set-point
    assert stale.seq == 3


def test_sequence_wraps() -> None:
    seq = CommandSequence()
    seq._next = (1 << 32) - 1  # white box: start near the wrap
    assert [seq.next(), seq.next()] == [(1 << 32) - 1, 0]


# -- WAS calibration --------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(offset=st.floats(-10.0, 10.0), gain=st.floats(0.5, 2.0), true_deg=st.floats(-45.0, 45.0))
def test_calibration_round_trip(offset: float, gain: float, true_deg: float) -> None:
    cal = WasCalibration(offset, gain)
    assert cal.true_from_sensor(cal.sensor_from_true(true_deg)) == pytest.approx(true_deg, abs=1e-9)


def test_fit_recovers_offset_and_gain_from_noisy_points() -> None:
    rng = random.Random(7)
    truth = WasCalibration(zero_offset_deg=-1.5, gain=1.03)
    points = []
    for step in was_calibration_plan(40.0):
        sensor = step.ecu_target_deg + rng.gauss(0.0, 0.05)  # where the ECU held the wheel
        points.append(CalibrationPoint(sensor, truth.true_from_sensor(sensor) + rng.gauss(0.0, 0.1)))
    fit = fit_was_calibration(points)
    assert fit.calibration.zero_offset_deg == pytest.approx(-1.5, abs=0.15)
    assert fit.calibration.gain == pytest.approx(1.03, abs=0.01)
    assert fit.points == 6 and fit.span_deg == pytest.approx(80.0, abs=0.5)
    assert fit.max_residual_deg < 0.5 and fit.rms_residual_deg <= fit.max_residual_deg


def test_fit_refuses_what_it_cannot_trust() -> None:
    line = [CalibrationPoint(s, s - 1.0) for s in (-30.0, 0.0, 30.0)]
    assert fit_was_calibration(line).calibration.zero_offset_deg == pytest.approx(-1.0)
    with pytest.raises(WasCalibrationError, match="at least 3"):
        fit_was_calibration(line[:2])
    with pytest.raises(WasCalibrationError, match="span"):
        fit_was_calibration([CalibrationPoint(s, s) for s in (-2.0, 0.0, 2.0)])
    with pytest.raises(WasCalibrationError, match="residual"):
        fit_was_calibration([*line, CalibrationPoint(15.0, 17.0)])  # a 3 deg outlier
    with pytest.raises(WasCalibrationError, match="gain"):
        fit_was_calibration([CalibrationPoint(s, 3.0 * s) for s in (-30.0, 0.0, 30.0)])
    with pytest.raises(WasCalibrationError, match="offset"):
        fit_was_calibration([CalibrationPoint(s, s + 20.0) for s in (-30.0, 0.0, 30.0)])


def test_turning_circle_reference() -> None:
    # tan(d) = L / R: R = 15.880 m -> 10 deg left; negative radius -> right turn.
    assert bicycle_angle_from_turn_radius_deg(15.8796, L_M) == pytest.approx(10.0, abs=1e-3)
    assert bicycle_angle_from_turn_radius_deg(-15.8796, L_M) == pytest.approx(-10.0, abs=1e-3)
    assert right_wheel_reference_from_turn_radius_deg(15.8796, L_M, B_M) == pytest.approx(9.529, abs=1e-3)
    # An antenna 1 m ahead of the rear axle traces sqrt(1 + R^2) for R = 10 m.
    assert rear_axle_radius_from_point_radius_m(math.hypot(1.0, 10.0), 1.0, 0.0, True) == pytest.approx(10.0)
    # 0.3 m left of centre in a right turn about a centre 10 m to the right: 10.3 m.
    assert rear_axle_radius_from_point_radius_m(10.3, 0.0, 0.3, False) == pytest.approx(-10.0)


def test_turning_circle_fit_to_reference_end_to_end() -> None:
    # The antenna (1.2 m ahead of the rear axle, on the centre line) draws a circle
    # while the wheel is held; RTK noise 1 cm. Rear-axle radius 8 m to the left ->
    # bicycle atan(2.8 / 8) = 19.29 deg -> right (outer) wheel 17.72 deg.
    rng = random.Random(3)
    r_antenna = math.hypot(1.2, 8.0)
    angles = [2.0 * math.pi * k / 200 for k in range(200)]
    track = [(50.0 + r_antenna * math.cos(a) + rng.gauss(0, 0.01), -20.0 + r_antenna * math.sin(a) + rng.gauss(0, 0.01))
             for a in angles]
    circle = fit_circle(track)
    assert circle.centre_east_m == pytest.approx(50.0, abs=0.01)
    assert circle.centre_north_m == pytest.approx(-20.0, abs=0.01)
    assert circle.radius_m == pytest.approx(r_antenna, abs=0.01) and circle.rms_residual_m < 0.02
    rear = rear_axle_radius_from_point_radius_m(circle.radius_m, 1.2, 0.0, turning_left=True)
    assert rear == pytest.approx(8.0, abs=0.01)
    assert right_wheel_reference_from_turn_radius_deg(rear, L_M, B_M) == pytest.approx(
        math.degrees(math.atan(2.8 / 8.8)), abs=0.05)  # right kingpin 0.8 m further out
    with pytest.raises(WasCalibrationError):
        fit_circle([(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)])


# -- heading PID --------------------------------------------------------------------------------


@settings(max_examples=300)
@given(st.floats(-1e9, 1e9))
def test_wrapped_angle_always_in_half_open_range(angle: float) -> None:
    wrapped = wrap_deg(angle)
    assert -180.0 < wrapped <= 180.0
    assert math.isclose(math.cos(math.radians(wrapped)), math.cos(math.radians(angle)), abs_tol=1e-6)
    assert 0.0 <= wrap_heading_deg(angle) < 360.0


@settings(max_examples=300)
@given(st.floats(0.0, 360.0, exclude_max=True), st.floats(0.0, 360.0, exclude_max=True))
def test_heading_error_always_in_half_open_range(target: float, measured: float) -> None:
    assert -180.0 < heading_error_left_deg(target, measured) <= 180.0


def test_heading_error_wraps_and_signs() -> None:
    # Headings are clockwise from north. 359 -> 1 is a +2 deg clockwise change: the
    # target is to the RIGHT, i.e. error -2 in the positive-left convention.
    assert heading_error_left_deg(1.0, 359.0) == pytest.approx(-2.0)
    # Target 350 while heading 0: 10 deg counter-clockwise, to the LEFT: +10.
    assert heading_error_left_deg(350.0, 0.0) == pytest.approx(10.0)
    assert heading_error_left_deg(0.0, 180.0) == 180.0
    assert wrap_deg(-180.0) == 180.0 and wrap_deg(540.0) == 180.0


def test_valve_side_follows_the_target() -> None:
    pid = HeadingPid(pid_params(kp_pct_per_deg=6.0))
    # Target 350, heading 0: target to the left -> pull the LEFT clutch (left track stops).
    left = pid.update(350.0, 0.0, 0.05)
    assert left.direction is ValveDirection.LEFT and left.flow_pct == pytest.approx(60.0)  # kp 6 * 10 deg
    pid.reset()
    right = pid.update(5.0, 355.0, 0.05)  # 10 deg clockwise across north
    assert right.direction is ValveDirection.RIGHT and right.flow_pct == pytest.approx(60.0)


def test_deadband_hysteresis_and_minimum_flow() -> None:
    pid = HeadingPid(pid_params(deadband_deg=0.5, hysteresis_deg=0.3, min_flow_pct=15.0, kd_pct_s_per_deg=0.0))
    # Inside the band, and inside band + hysteresis when coming from off: valves off.
    assert pid.update(0.0, 0.4, 0.05) == ValveOutput.off()
    assert pid.update(0.0, 0.7, 0.05) == ValveOutput.off()
    # 0.9 deg: engaged. kp * 0.9 = 5.4 % is below the engage point: minimum flow 15 %.
    engaged = pid.update(0.0, 0.9, 0.05)
    assert engaged == ValveOutput(ValveDirection.LEFT, 15.0)
    assert pid.update(0.0, 0.7, 0.05).direction is ValveDirection.LEFT  # stays on above the band
    assert pid.update(0.0, 0.5, 0.05) == ValveOutput.off()  # released at the band


def test_derivative_on_measurement_wraps_and_does_not_kick() -> None:
    params = pid_params(kp_pct_per_deg=0.0, kd_pct_s_per_deg=1.0, derivative_filter_s=0.0, min_flow_pct=0.0)
    pid = HeadingPid(params)
    assert pid.update(11.0, 359.0, 0.05) == ValveOutput.off()  # first sample: no rate yet
    # 359 -> 1 in 50 ms is +2 deg clockwise = 40 deg/s turning right; the derivative
    # term brakes it: -Kd * (-40) = +40 % -> LEFT (not a 358 deg jump).
    out = pid.update(11.0, 1.0, 0.05)
    assert out == ValveOutput(ValveDirection.LEFT, pytest.approx(40.0))
    # A new target with the heading standing still: no derivative kick.
    pid.update(11.0, 1.0, 0.05)
    assert pid.update(200.0, 1.0, 0.05) == ValveOutput.off()


def test_anti_windup_holds_integrator_in_saturation() -> None:
    params = pid_params(kp_pct_per_deg=6.0, ki_pct_per_deg_s=5.0, integral_limit_pct=50.0,
                              kd_pct_s_per_deg=0.0, min_flow_pct=15.0)
    pid = HeadingPid(params)
    for _ in range(200):  # 10 s at 90 deg error (target left): kp * e = 540 % saturates
        out = pid.update(270.0, 0.0, 0.05)
        assert out == ValveOutput(ValveDirection.LEFT, 100.0)
    assert pid.integral_pct == 0.0  # conditional integration: nothing wound up
    # 1 deg short of the target, the output is small at once instead of unwinding
    # 10 s of integral (which a naive integrator would have clamped at 50 %).
    near = pid.update(270.0, 271.0, 0.05)
    assert near.direction is ValveDirection.LEFT and near.flow_pct < 25.0
    # Without saturation the integrator does integrate, up to its clamp.
    pid.reset()
    for _ in range(400):
        pid.update(0.0, 2.0, 0.05)  # 2 deg: u = 12 % + I
    assert pid.integral_pct == pytest.approx(50.0)


def test_pid_validates() -> None:
    with pytest.raises(ValueError):
        pid_params(kp_pct_per_deg=-1.0)
    with pytest.raises(ValueError):
        pid_params(min_flow_pct=50.0, limit_pct=40.0)
    with pytest.raises(ValueError):
        HeadingPid(pid_params()).update(0.0, 0.0, 0.0)


def simulate_heading_step(pid: HeadingPid, start_deg: float, target_deg: float, seconds: float = 4.0) -> list[float]:
    """Closed loop with a second-order plant: the pulled clutch's turn rate r (CCW,
    deg/s) follows K * flow with a lag tau, heading integrates -r (clockwise heading).
    K = 0.32 deg/s per %: full flow = 32 deg/s, one track stopped at 2 km/h (v / L,
    L = 1 m, docs/paper-orchard-navigation.md); tau = 0.15 s for the cylinder and clutch."""
    gain, tau_s, h = 0.32, 0.15, 0.001
    heading, rate = start_deg, 0.0
    trace = []
    for _ in range(int(seconds / 0.05)):  # PID at the 20 Hz compass rate
        out = pid.update(target_deg, wrap_heading_deg(heading), 0.05)
        side = {ValveDirection.LEFT: 1.0, ValveDirection.RIGHT: -1.0, ValveDirection.NONE: 0.0}[out.direction]
        for _ in range(50):
            rate += (gain * side * out.flow_pct - rate) / tau_s * h
            heading -= rate * h
        trace.append(heading)
    return trace


@pytest.mark.parametrize(("start", "target"), [(0.0, 10.0), (0.0, 350.0), (355.0, 5.0), (5.0, 355.0)])
def test_closed_loop_step(start: float, target: float) -> None:
    # The paper's test: +-10 deg steps (overshoot 15.3 %, peak 0.54 s on the real
    # machine). On this plant the default gains give a well-damped response; both
    # directions and across north must behave the same.
    trace = simulate_heading_step(HeadingPid(pid_params()), start, target)
    step = wrap_deg(target - start)
    progress = [wrap_deg(h - start) / step for h in trace]  # 0 -> 1
    assert max(progress) < 1.2  # bounded overshoot
    first_within = next(i for i, p in enumerate(progress) if abs(1.0 - p) < 0.1) * 0.05
    assert first_within < 1.5  # within 1 deg of the target in under 1.5 s
    assert abs(wrap_deg(trace[-1] - target)) < 1.0  # settles inside dead band + lag
    assert all(abs(wrap_deg(h - target)) < 1.0 for h in trace[-20:])  # and stays


def test_closed_loop_step_is_mirror_symmetric() -> None:
    right = simulate_heading_step(HeadingPid(pid_params()), 0.0, 10.0)
    left = simulate_heading_step(HeadingPid(pid_params()), 0.0, 350.0)
    assert all(math.isclose(wrap_deg(r), -wrap_deg(lft), abs_tol=1e-9) for r, lft in zip(right, left, strict=True))


# -- tracked steering ------------------------------------------------------------------------------


def test_tracked_target_heading_and_valves() -> None:
    steering = TrackedSteering(tracked_params())
    assert steering.command(T0).mode is Mode.MANUAL
    steering.on_heading(5.0, T0)
    # angle_deg +10 is a heading change to the LEFT (positive left): target 5 - 10 = 355.
    assert steering.on_request(request(10.0), T0 + 0.01) == pytest.approx(355.0)
    out = steering.on_heading(5.0, T0 + 0.05)
    assert out.direction is ValveDirection.LEFT
    cmd = steering.command(T0 + 0.06)
    assert cmd.kind is VehicleKind.TRACKED and cmd.mode is Mode.AUTO
    assert cmd.target_heading_deg == pytest.approx(355.0)
    assert cmd.target_angle_deg == 10.0
    assert cmd.valve_direction is ValveDirection.LEFT and cmd.valve_flow_pct == out.flow_pct
    assert cmd.seq == 1
    # A new request re-bases on the latest heading: -4 (right) from 359 -> 3.
    steering.on_heading(359.0, T0 + 0.10)
    assert steering.on_request(request(-4.0), T0 + 0.11) == pytest.approx(3.0)


def test_tracked_request_before_heading_waits_for_compass() -> None:
    steering = TrackedSteering(tracked_params())
    assert steering.on_request(request(-20.0), T0) is None
    assert steering.command(T0 + 0.01).mode is Mode.MANUAL
    out = steering.on_heading(100.0, T0 + 0.02)
    assert steering.target_heading_deg == pytest.approx(120.0)
    assert out.direction is ValveDirection.RIGHT


def test_tracked_stale_inputs_release_both_clutches() -> None:
    params = tracked_params(request_timeout_s=0.5, heading_timeout_s=0.25)
    steering = TrackedSteering(params)
    steering.on_heading(0.0, T0)
    steering.on_request(request(30.0), T0)
    assert steering.on_heading(0.0, T0 + 0.05).direction is ValveDirection.LEFT
    # Compass silent for 0.3 s: manual, valves off.
    cmd = steering.command(T0 + 0.35)
    assert cmd.mode is Mode.MANUAL and cmd.valve_direction is ValveDirection.NONE and cmd.valve_flow_pct == 0.0
    # Compass back, request still fresh (0.4 s): the loop restarts from a reset PID.
    assert steering.on_heading(0.0, T0 + 0.40).direction is ValveDirection.LEFT
    assert steering.command(T0 + 0.41).mode is Mode.AUTO
    # Request 0.55 s old: stale.
    assert steering.on_heading(0.0, T0 + 0.55) == ValveOutput.off()
    assert steering.command(T0 + 0.56).mode is Mode.MANUAL


# -- actuator monitor ---------------------------------------------------------------------------


class EcuPlant:
    """The ECU as the spec describes it: the wheel ramps towards the target at the
    commanded angular speed (a step is a ramp). It reacts after ``delay_s`` (clutch,
    motor start; meanwhile it keeps doing what it did), reads 0.1 deg quantised
    with some noise. ``behaviour`` overrides the motion for fault cases."""

    def __init__(self, angle_deg: float = 0.0, delay_s: float = 0.1, seed: int = 1,
                 behaviour: Callable[[float, float, float, float], float] | None = None) -> None:
        self.angle_deg = angle_deg
        self._inputs: deque[tuple[float, float, float]] = deque()
        self._delay_s = delay_s
        self._rng = random.Random(seed)
        self._behaviour = behaviour

    def step(self, t: float, command_deg: float, rate_degps: float, dt: float) -> float:
        self._inputs.append((t, command_deg, rate_degps))
        while len(self._inputs) > 1 and self._inputs[1][0] <= t - self._delay_s:
            self._inputs.popleft()
        seen_t, cmd, rate = self._inputs[0]
        if seen_t > t - self._delay_s:  # nothing old enough yet: not moving
            cmd, rate = self.angle_deg, rate
        if self._behaviour is not None:
            self.angle_deg = self._behaviour(t, self.angle_deg, cmd, rate * dt)
        else:
            error = cmd - self.angle_deg
            self.angle_deg += math.copysign(min(abs(error), rate * dt), error)
        return round(self.angle_deg + self._rng.gauss(0.0, 0.05), 1)


def run_monitor(
    command: Callable[[float], float],
    rate_radps: float,
    seconds: float,
    plant: EcuPlant,
    params: ActuatorMonitorParams | None = None,
) -> dict[SteeringFault, float]:
    """50 Hz loop; returns the first time each fault was reported."""
    monitor = ActuatorMonitor(params or monitor_params())
    rate_degps = math.degrees(rate_radps)
    first: dict[SteeringFault, float] = {}
    for k in range(int(seconds * 50)):
        t = k * 0.02
        cmd = command(t)
        measured = plant.step(t, cmd, rate_degps, 0.02)
        for fault in monitor.update(cmd, rate_radps, measured, True, T0 + t):
            first.setdefault(fault, t)
    return first


@pytest.mark.parametrize("code", [1, 64, 128, 200, 255])
@pytest.mark.parametrize(("start", "target"), [(0.0, 20.0), (0.0, -20.0), (-40.0, 40.0), (40.0, -40.0)])
def test_no_false_alarm_on_normal_ramps(code: int, start: float, target: float) -> None:
    # 20 deg at code 1 (0.157 rad/s = 9.0 deg/s) takes 2.2 s; lock to lock (80 deg)
    # takes 8.9 s. The budget |e| / rate + margin allows for exactly that.
    rate = rate_code_to_radps(code)
    ramp_s = abs(target - start) / math.degrees(rate)
    faults = run_monitor(lambda t: target, rate, ramp_s + 2.0, EcuPlant(start, delay_s=0.3))
    assert faults == {}


@settings(max_examples=100, deadline=None)
@given(
    start=st.floats(-40.0, 40.0),
    target=st.floats(-40.0, 40.0),
    code=st.integers(1, 255),
    delay=st.floats(0.0, 0.3),
)
def test_no_false_alarm_property(start: float, target: float, code: int, delay: float) -> None:
    rate = rate_code_to_radps(code)
    ramp_s = abs(target - start) / math.degrees(rate)
    assert run_monitor(lambda t: target, rate, ramp_s + 1.0, EcuPlant(start, delay_s=delay)) == {}


def test_no_false_alarm_following_a_moving_command() -> None:
    # The navigator moves the target continuously (10 Hz updates, 6.3 deg/s at most).
    def command(t: float) -> float:
        return round(10.0 * math.sin(2.0 * math.pi * 0.1 * math.floor(t * 10.0) / 10.0), 1)

    assert run_monitor(command, RATE_MIN_RADPS, 20.0, EcuPlant(0.0)) == {}


def test_no_false_alarm_when_the_command_reverses_at_full_rate() -> None:
    # Ramping to +30 at 33 deg/s, the command jumps to -20 at 0.5 s; the plant keeps
    # going for its 0.15 s reaction (5 deg further away) before it turns round.
    def command(t: float) -> float:
        return 30.0 if t < 0.5 else -20.0

    assert run_monitor(command, RATE_MAX_RADPS, 4.0, EcuPlant(0.0, delay_s=0.15)) == {}
    # Without the reversal allowance the same manoeuvre would look like a runaway:
    strict = monitor_params(reversal_s=0.0)
    assert SteeringFault.RUNAWAY in run_monitor(command, RATE_MAX_RADPS, 4.0, EcuPlant(0.0, delay_s=0.15), strict)


def test_stuck_actuator_detected() -> None:
    frozen = EcuPlant(0.0, behaviour=lambda t, angle, cmd, step: angle)
    faults = run_monitor(lambda t: 20.0, RATE_MIN_RADPS, 3.0, frozen)
    assert set(faults) == {SteeringFault.STUCK}
    assert 0.95 <= faults[SteeringFault.STUCK] <= 1.1  # stuck_window_s without motion


def test_slow_actuator_detected_after_the_ramp_budget() -> None:
    # Moves at a third of the commanded 9 deg/s: 20 deg should take 2.2 s (+0.5 s
    # margin); still 10+ deg short at 2.7 s.
    def slow(t: float, angle: float, cmd: float, step: float) -> float:
        return angle + math.copysign(min(abs(cmd - angle), step / 3.0), cmd - angle)

    faults = run_monitor(lambda t: 20.0, RATE_MIN_RADPS, 4.0, EcuPlant(0.0, delay_s=0.0, behaviour=slow))
    assert set(faults) == {SteeringFault.STUCK}
    assert 2.2 < faults[SteeringFault.STUCK] < 2.9


def test_runaway_wrong_direction_detected() -> None:
    def wrong_way(t: float, angle: float, cmd: float, step: float) -> float:
        return angle - math.copysign(step, cmd - angle)

    faults = run_monitor(lambda t: 10.0, RATE_MIN_RADPS, 2.0, EcuPlant(0.0, behaviour=wrong_way))
    assert SteeringFault.RUNAWAY in faults
    assert faults[SteeringFault.RUNAWAY] < 0.7  # 3 deg away at 9 deg/s after the 0.1 s reaction
    assert SteeringFault.STUCK not in faults


def test_runaway_past_the_target_detected() -> None:
    # The motor keeps driving left at 9 deg/s: passes the 10 deg target at 1.1 s, is
    # 2 deg past at 1.3 s and 3 deg further at 1.6 s.
    faults = run_monitor(lambda t: 10.0, RATE_MIN_RADPS, 3.0,
                         EcuPlant(0.0, delay_s=0.0, behaviour=lambda t, angle, cmd, step: angle + step))
    assert SteeringFault.RUNAWAY in faults
    assert 1.3 < faults[SteeringFault.RUNAWAY] < 1.8


def test_slow_drift_away_is_a_runaway() -> None:
    # At its target, then the wheel creeps away at 1 deg/s from 1 s on (a leaking
    # steering unit with the motor not holding): 2 deg off at 3 s, late at 3.72 s.
    def drift(t: float, angle: float, cmd: float, step: float) -> float:
        return angle + (0.02 if t >= 1.0 else 0.0)

    faults = run_monitor(lambda t: 0.0, RATE_MIN_RADPS, 5.0, EcuPlant(0.0, behaviour=drift))
    assert SteeringFault.RUNAWAY in faults
    assert 3.0 < faults[SteeringFault.RUNAWAY] < 4.0


def test_faults_latch_while_auto_and_clear_in_manual() -> None:
    monitor = ActuatorMonitor(monitor_params())
    t = T0
    for _ in range(60):  # 1.2 s stuck at 0 with the command at 20
        t += 0.02
        faults = monitor.update(20.0, RATE_MIN_RADPS, 0.0, True, t)
    assert faults == {SteeringFault.STUCK}
    assert "moved" in monitor.reasons[SteeringFault.STUCK]
    assert monitor.update(20.0, RATE_MIN_RADPS, 20.0, True, t + 0.02) == {SteeringFault.STUCK}  # latched
    assert monitor.update(20.0, RATE_MIN_RADPS, 20.0, False, t + 0.04) == frozenset()
    assert monitor.faults == frozenset()
    # In manual nothing is watched at all (the driver steers).
    for k in range(100):
        assert monitor.update(20.0, RATE_MIN_RADPS, 0.0, False, t + 0.06 + 0.02 * k) == frozenset()


def test_monitor_ignores_out_of_order_samples() -> None:
    monitor = ActuatorMonitor(monitor_params())
    monitor.update(0.0, RATE_MIN_RADPS, 0.0, True, T0 + 1.0)
    assert monitor.update(20.0, RATE_MIN_RADPS, 0.0, True, T0 + 0.5) == frozenset()


# -- configuration ------------------------------------------------------------------------------------


def test_params_from_config() -> None:
    cfg = vehicle_config_from_dict({
        "vehicle": {"id": "t1", "kind": "wheeled"},
        "steering": {"was_zero_offset_deg": -1.5, "was_gain": 1.02, "request_timeout_s": 0.4,
                     "heading_kp": 5.0, "monitor_error_deg": 3.0},
    })
    wheeled = wheeled_params_from_config(cfg)
    assert wheeled.calibration == WasCalibration(-1.5, 1.02)
    assert wheeled.request_timeout_s == 0.4 and wheeled.wheelbase_m == cfg.wheeled.wheelbase_m
    tracked = tracked_params_from_config(cfg)
    assert tracked.pid.kp_pct_per_deg == 5.0 and tracked.nominal_dt_s == pytest.approx(0.05)
    assert monitor_params_from_config(cfg.steering).error_deg == 3.0
    # The defaults build valid parameter objects.
    default = VehicleConfig(id="d", kind=VehicleKind.TRACKED)
    assert tracked_params_from_config(default).pid == HeadingPidParams.from_config(default.steering)
    assert tracked_params_from_config(default).pid.kp_pct_per_deg == default.steering.heading_kp
    assert monitor_params_from_config(default.steering).stuck_window_s == default.steering.monitor_stuck_window_s
    assert (wheeled_params_from_config(default).wheelbase_m, wheeled_params_from_config(default).kingpin_track_m) \
        == (L_M, B_M)


@pytest.mark.parametrize(
    ("key", "value"),
    [("was_zero_offset_deg", 12.0), ("request_timeout_s", 0.0), ("heading_max_flow_pct", 0.0),
     ("monitor_error_deg", 0.1), ("monitor_reversal_s", -1.0)],
)
def test_config_refuses_out_of_range(key: str, value: float) -> None:
    with pytest.raises(ConfigError, match=f"steering.{key}"):
        vehicle_config_from_dict({"vehicle": {"id": "t1", "kind": "wheeled"}, "steering": {key: value}})
