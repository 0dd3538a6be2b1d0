"""Pure core of the steering service: nav/steer_request -> steer/command, and the
actuator monitor. No I/O, no clocks: every function takes the time it needs.

Wheeled (docs/paper-wheeled-steering.md, Yang et al., Trans. CSAM 2020, 51(8)): the ECU
closes a position loop on the Hall sensor of the RIGHT front wheel and ramps
towards the target at the commanded angular speed. The set-point chain is

    bicycle angle d (request, positive left)
      -> right-wheel angle (Ackermann, services.steering.ackermann)
      -> clamp to +-max_wheel_angle_deg (true wheel angle)
      -> the ECU's sensor frame (WAS calibration, see :class:`WasCalibration`)
      -> clamp to the CAN frame's +-40 deg
    rate_radps -> Data[7] code 1..255 (protocol.steering_can.radps_to_rate_code)

Tracked (docs/paper-orchard-navigation.md, Xiong et al., Trans. CSAM 2017, 48(2)): the
request is a heading change; the target heading is the heading when the request
arrived plus that change, and :class:`~services.steering.heading_pid.HeadingPid`
runs at the compass rate and drives the direction valves and the flow.

The ``mode`` of a command is what the steering service WANTS (auto while it has a
fresh request and, tracked, a fresh heading); the CAN/RS232 bridge sends auto only
while it also holds the supervisor's grant. This module decides no safety.

docs/steering.md explains every rule here.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Final

import msgspec

from rowpilot.protocol.messages import Mode, SteerCommand, SteerRequest, SteerStatus, VehicleKind
from rowpilot.protocol.steering_can import (
    ANGLE_MAX_DEG,
    ANGLE_MIN_DEG,
    RATE_MIN_RADPS,
    radps_to_rate_code,
    rate_code_to_radps,
)
from rowpilot.protocol.steering_serial import heading_change_from_angle_deg
from rowpilot.services.runtime.config import SteeringConfig, VehicleConfig
from rowpilot.services.runtime.errors import ServiceError
from rowpilot.services.steering.ackermann import (
    MAX_BICYCLE_ANGLE_DEG,
    bicycle_from_right_wheel,
    right_wheel_from_bicycle,
)
from rowpilot.protocol.angles import wrap_heading_deg
from rowpilot.services.steering.heading_pid import HeadingPid, HeadingPidParams, ValveOutput

__all__ = [
    "ActuatorMonitor",
    "ActuatorMonitorParams",
    "CalibrationPoint",
    "Circle",
    "CommandSequence",
    "CurvatureSteering",
    "CurvatureSteeringParams",
    "SteeringFault",
    "TrackedSteering",
    "TrackedSteeringParams",
    "WasCalibration",
    "WasCalibrationError",
    "WasCalibrationStep",
    "WasFit",
    "WheeledSetpoint",
    "WheeledSteering",
    "WheeledSteeringNode",
    "WheeledSteeringParams",
    "bicycle_angle_from_turn_radius_deg",
    "build_tracked_command",
    "build_wheeled_command",
    "bicycle_deg_from_curvature",
    "curvature_from_bicycle_deg",
    "curvature_params_from_config",
    "fit_circle",
    "fit_was_calibration",
    "heading_pid_params_from_config",
    "monitor_params_from_config",
    "rear_axle_radius_from_point_radius_m",
    "right_wheel_reference_from_turn_radius_deg",
    "tracked_params_from_config",
    "was_calibration_plan",
    "wheeled_params_from_config",
    "wheeled_setpoint",
]

SEQ_MODULO: Final = 1 << 32
"""steer/command ``seq`` wraps here (a uint32 on any wire that carries it)."""


class WasCalibrationError(ServiceError):
    """A wheel-angle-sensor calibration that cannot be trusted (too few points, too
    small a span, residuals too large, gain or offset out of range)."""


# -- WAS calibration ----------------------------------------------------------------------


@dataclass(frozen=True)
class WasCalibration:
    """Wheel-angle sensor calibration, stored in the vehicle config ([steering]).

    Definition: ``true_deg = gain * sensor_deg + zero_offset_deg``, where
    ``sensor_deg`` is the angle the ECU reports (and closes its loop on) and
    ``true_deg`` is the right front wheel's real angle (positive left). The ECU is
    not told about the calibration, so a set-point is sent in its sensor frame:
    ``sensor_deg = (true_deg - zero_offset_deg) / gain``.
    """

    zero_offset_deg: float = 0.0
    gain: float = 1.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.zero_offset_deg):
            raise ValueError(f"zero_offset_deg must be finite, got {self.zero_offset_deg!r}")
        if not (math.isfinite(self.gain) and self.gain > 0.0):
            raise ValueError(f"gain must be positive and finite, got {self.gain!r}")

    def true_from_sensor(self, sensor_deg: float) -> float:
        return self.gain * sensor_deg + self.zero_offset_deg

    def sensor_from_true(self, true_deg: float) -> float:
        return (true_deg - self.zero_offset_deg) / self.gain


@dataclass(frozen=True)
class CalibrationPoint:
    """One calibration measurement: what the sensor read, and the reference's true angle."""

    sensor_deg: float
    true_deg: float


@dataclass(frozen=True)
class WasFit:
    """Result of :func:`fit_was_calibration`, with the evidence for it."""

    calibration: WasCalibration
    rms_residual_deg: float
    max_residual_deg: float
    points: int
    span_deg: float  # max - min of the sensor readings used


def fit_was_calibration(
    points: Iterable[CalibrationPoint],
    *,
    max_residual_deg: float = 1.0,
    min_span_deg: float = 20.0,
    min_points: int = 3,
    gain_range: tuple[float, float] = (0.5, 2.0),
    max_abs_offset_deg: float = 10.0,
) -> WasFit:
    """Least-squares ``true = gain * sensor + zero_offset`` over the points.

    Refuses (WasCalibrationError) a fit that would be a guess: fewer than
    ``min_points`` (three, so that at least one residual checks the straight line),
    sensor readings spanning less than ``min_span_deg`` (the gain would be noise),
    any residual above ``max_residual_deg`` (a bad reference or a sensor that is
    not linear: the Hall sensor is 0.3 % linear over 360 deg, about 1 deg), and a
    gain or offset outside what the config accepts.
    """
    pts = tuple(points)
    if len(pts) < min_points:
        raise WasCalibrationError(f"need at least {min_points} calibration points, got {len(pts)}")
    for p in pts:
        if not (math.isfinite(p.sensor_deg) and math.isfinite(p.true_deg)):
            raise WasCalibrationError(f"calibration point is not finite: {p}")
    sensors = [p.sensor_deg for p in pts]
    span = max(sensors) - min(sensors)
    if span < min_span_deg:
        raise WasCalibrationError(
            f"sensor readings span {span:.2f} deg < {min_span_deg} deg: drive to both locks"
        )
    n = len(pts)
    mean_s = sum(sensors) / n
    mean_t = sum(p.true_deg for p in pts) / n
    # Centred sums: numerically stable, and sxx > 0 because span > 0.
    sxx = sum((p.sensor_deg - mean_s) ** 2 for p in pts)
    sxy = sum((p.sensor_deg - mean_s) * (p.true_deg - mean_t) for p in pts)
    gain = sxy / sxx
    offset = mean_t - gain * mean_s
    if not gain_range[0] <= gain <= gain_range[1]:
        raise WasCalibrationError(f"fitted gain {gain:.4f} outside {gain_range[0]}..{gain_range[1]}")
    if abs(offset) > max_abs_offset_deg:
        raise WasCalibrationError(f"fitted zero offset {offset:.2f} deg beyond +-{max_abs_offset_deg} deg")
    residuals = [p.true_deg - (gain * p.sensor_deg + offset) for p in pts]
    worst = max(abs(r) for r in residuals)
    rms = math.sqrt(sum(r * r for r in residuals) / n)
    if worst > max_residual_deg:
        raise WasCalibrationError(
            f"largest residual {worst:.2f} deg > {max_residual_deg} deg (rms {rms:.2f} deg):"
            " check the reference measurements"
        )
    return WasFit(WasCalibration(zero_offset_deg=offset, gain=gain), rms, worst, n, span)


def bicycle_angle_from_turn_radius_deg(radius_m: float, wheelbase_m: float) -> float:
    """Bicycle angle (deg, positive left) from the rear-axle centre's signed turn radius
    (positive = turning left): tan(d) = L / R, the kinematic bicycle."""
    if not (math.isfinite(radius_m) and radius_m != 0.0):
        raise ValueError(f"turn radius must be finite and non-zero, got {radius_m!r}")
    return math.degrees(math.atan(wheelbase_m / radius_m))


def right_wheel_reference_from_turn_radius_deg(
    radius_m: float, wheelbase_m: float, kingpin_track_m: float
) -> float:
    """True right-wheel angle for a measured rear-axle turn radius (Ackermann)."""
    d_deg = bicycle_angle_from_turn_radius_deg(radius_m, wheelbase_m)
    return right_wheel_from_bicycle(d_deg, wheelbase_m, kingpin_track_m)


def rear_axle_radius_from_point_radius_m(
    point_radius_m: float, forward_m: float, left_m: float, turning_left: bool
) -> float:
    """Signed rear-axle-centre radius from the radius of a circle traced by a point
    (e.g. the GNSS antenna) ``forward_m`` ahead of and ``left_m`` left of the
    rear-axle centre. The turn centre lies on the rear-axle line at (0, R), so the
    point's radius is sqrt(x^2 + (R - y)^2) and R = y +- sqrt(r^2 - x^2)."""
    if point_radius_m <= abs(forward_m):
        raise ValueError("the traced point's radius must exceed its forward offset")
    lateral = math.sqrt(point_radius_m**2 - forward_m**2)
    return left_m + lateral if turning_left else left_m - lateral


@dataclass(frozen=True)
class Circle:
    """A fitted circle in the local frame (metres) and its rms radial residual."""

    centre_east_m: float
    centre_north_m: float
    radius_m: float
    rms_residual_m: float


def fit_circle(points_en_m: Sequence[tuple[float, float]]) -> Circle:
    """Least-squares circle through (east, north) points: the track the antenna drew
    at a held wheel angle (the turning-circle reference of ``rowpilot calibrate was``).

    Algebraic (Kasa) fit, x^2 + y^2 + D x + E y + F = 0 solved linearly, about the
    points' mean for conditioning; unbiased enough for a full circle of RTK fixes.
    """
    if len(points_en_m) < 3:
        raise WasCalibrationError(f"need at least 3 points for a circle, got {len(points_en_m)}")
    import numpy as np  # the calibration tool's only: the steering service never loads numpy

    xy = np.asarray(points_en_m, dtype=float)
    mean = xy.mean(axis=0)
    x, y = (xy - mean).T
    design = np.column_stack((x, y, np.ones_like(x)))
    (d, e, f), _, rank, _ = np.linalg.lstsq(design, -(x * x + y * y), rcond=None)
    cx, cy = -d / 2.0, -e / 2.0
    r_squared = cx * cx + cy * cy - f
    if rank < 3 or not (math.isfinite(r_squared) and r_squared > 0.0):
        raise WasCalibrationError("points do not describe a circle (collinear or degenerate)")
    radius = math.sqrt(r_squared)
    residuals = np.hypot(x - cx, y - cy) - radius
    return Circle(float(cx + mean[0]), float(cy + mean[1]), radius, float(np.sqrt(np.mean(residuals**2))))


@dataclass(frozen=True)
class WasCalibrationStep:
    """One station of ``rowpilot calibrate was``: where to hold the wheel (ECU frame)."""

    name: str
    ecu_target_deg: float


def was_calibration_plan(max_wheel_angle_deg: float = ANGLE_MAX_DEG) -> tuple[WasCalibrationStep, ...]:
    """Stations in order: centre, left lock, half left, centre, half right, right lock.

    Centre twice (the hysteresis of the linkage shows as a residual); locks give
    the span; halves check linearity. Targets are in the ECU's frame, inside the
    CAN range.
    """
    lock = min(max_wheel_angle_deg, ANGLE_MAX_DEG)
    return (
        WasCalibrationStep("centre", 0.0),
        WasCalibrationStep("left lock", lock),
        WasCalibrationStep("half left", lock / 2.0),
        WasCalibrationStep("centre again", 0.0),
        WasCalibrationStep("half right", -lock / 2.0),
        WasCalibrationStep("right lock", -lock),
    )


# -- sequence numbers and command building ------------------------------------------------


class CommandSequence:
    """steer/command sequence numbers: 0, 1, 2, ... wrapping at 2**32."""

    def __init__(self) -> None:
        self._next = 0

    def next(self) -> int:
        seq = self._next
        self._next = (seq + 1) % SEQ_MODULO
        return seq


@dataclass(frozen=True)
class WheeledSetpoint:
    """A wheeled set-point, with every stage of the chain kept for diagnostics.

    ``ecu_target_deg`` (the ECU's sensor frame) is what goes on the bus as
    steer/command ``target_angle_deg``; ``right_wheel_deg`` is the true wheel angle
    it means and ``bicycle_deg`` the bicycle angle after clamping.
    """

    ecu_target_deg: float
    rate_code: int
    rate_radps: float  # what the code means (quantised), sent as steer/command rate_radps
    right_wheel_deg: float
    bicycle_deg: float
    requested_bicycle_deg: float
    clamped: bool


def build_wheeled_command(setpoint: WheeledSetpoint, mode: Mode, seq: int, now: float) -> SteerCommand:
    return SteerCommand(
        stamp=now,
        kind=VehicleKind.WHEELED,
        mode=mode,
        target_angle_deg=setpoint.ecu_target_deg,
        rate_radps=setpoint.rate_radps,
        seq=seq,
    )


def build_tracked_command(
    output: ValveOutput,
    mode: Mode,
    heading_change_deg: float,
    target_heading_deg: float | None,
    seq: int,
    now: float,
) -> SteerCommand:
    """``heading_change_deg``: the request's heading change (positive left, as in
    nav/steer_request); ``target_heading_deg``: the absolute target (None if none)."""
    return SteerCommand(
        stamp=now,
        kind=VehicleKind.TRACKED,
        mode=mode,
        target_angle_deg=heading_change_deg,
        target_heading_deg=target_heading_deg,
        valve_direction=output.direction,
        valve_flow_pct=output.flow_pct,
        seq=seq,
    )


# -- wheeled --------------------------------------------------------------------------------


@dataclass(frozen=True)
class WheeledSteeringParams:
    """Built by :func:`wheeled_params_from_config` ([wheeled] geometry, [steering] WAS
    calibration and request timeout: defaults and ranges declared once, in
    services/runtime/config.py)."""

    wheelbase_m: float
    kingpin_track_m: float
    max_wheel_angle_deg: float  # true right-wheel limit; the CAN range is +-40 too
    calibration: WasCalibration
    request_timeout_s: float

    def __post_init__(self) -> None:
        if not 0.0 < self.max_wheel_angle_deg <= ANGLE_MAX_DEG:
            raise ValueError(f"max_wheel_angle_deg must be in (0, {ANGLE_MAX_DEG}]")
        if not self.request_timeout_s > 0.0:
            raise ValueError("request_timeout_s must be positive")


def wheeled_setpoint(params: WheeledSteeringParams, bicycle_deg: float, rate_radps: float) -> WheeledSetpoint:
    """The set-point chain (module docstring) for one bicycle angle and angular speed."""
    geometry = (params.wheelbase_m, params.kingpin_track_m)
    # The Ackermann map is defined within +-89 deg of bicycle angle; anything beyond
    # is far past the wheel limit anyway and is clamped there next.
    d_deg = _clamp(bicycle_deg, -MAX_BICYCLE_ANGLE_DEG, MAX_BICYCLE_ANGLE_DEG)
    right_deg = right_wheel_from_bicycle(d_deg, *geometry)
    limit = params.max_wheel_angle_deg
    right_limited = _clamp(right_deg, -limit, limit)
    # The CAN frame carries -40..+40 in the ECU's frame; with a zero offset that
    # range can bite before the physical limit does.
    sensor_deg = params.calibration.sensor_from_true(right_limited)
    sensor_limited = _clamp(sensor_deg, ANGLE_MIN_DEG, ANGLE_MAX_DEG)
    if sensor_limited != sensor_deg:
        right_limited = params.calibration.true_from_sensor(sensor_limited)
    code = radps_to_rate_code(rate_radps)
    return WheeledSetpoint(
        ecu_target_deg=sensor_limited,
        rate_code=code,
        rate_radps=rate_code_to_radps(code),
        right_wheel_deg=right_limited,
        bicycle_deg=bicycle_from_right_wheel(right_limited, *geometry) if right_limited != right_deg else d_deg,
        requested_bicycle_deg=bicycle_deg,
        clamped=d_deg != bicycle_deg or right_limited != right_deg,
    )


class WheeledSteering:
    """Wheeled steering state: the last set-point and when its request arrived.

    A request older than ``request_timeout_s`` (by receipt time) is stale: the
    command keeps the last set-point (so the wheel does not jump if the ECU stays
    in auto for its last 200 ms) but asks for manual. Before any request the
    set-point is straight ahead, in manual.
    """

    def __init__(self, params: WheeledSteeringParams) -> None:
        self._params = params
        self._seq = CommandSequence()
        self._setpoint = wheeled_setpoint(params, 0.0, RATE_MIN_RADPS)
        self._received_at: float | None = None

    @property
    def params(self) -> WheeledSteeringParams:
        return self._params

    @property
    def last_setpoint(self) -> WheeledSetpoint:
        return self._setpoint

    def setpoint(self, request: SteerRequest, now: float) -> WheeledSetpoint:
        """Convert a request received at ``now`` and keep it as the current set-point."""
        self._setpoint = wheeled_setpoint(self._params, request.angle_deg, request.rate_radps)
        self._received_at = now
        return self._setpoint

    def request_fresh(self, now: float) -> bool:
        return self._received_at is not None and now - self._received_at <= self._params.request_timeout_s

    def desired_mode(self, now: float) -> Mode:
        return Mode.AUTO if self.request_fresh(now) else Mode.MANUAL

    def command(self, now: float) -> SteerCommand:
        """The 50 Hz steer/command."""
        return build_wheeled_command(self._setpoint, self.desired_mode(now), self._seq.next(), now)

    def true_wheel_angle(self, sensor_deg: float) -> float:
        """The right wheel's true angle from the ECU's reading (steer/status wheel_angle_deg)."""
        return self._params.calibration.true_from_sensor(sensor_deg)

    def bicycle_angle(self, sensor_deg: float) -> float:
        """The bicycle angle the ECU's reading means (inverse Ackermann of the true angle)."""
        return bicycle_from_right_wheel(
            self.true_wheel_angle(sensor_deg), self._params.wheelbase_m, self._params.kingpin_track_m
        )


# -- tracked ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackedSteeringParams:
    """Built by :func:`tracked_params_from_config` ([steering] heading_* and timeouts,
    the compass period: defaults and ranges declared once, in services/runtime/config.py)."""

    pid: HeadingPidParams
    request_timeout_s: float
    heading_timeout_s: float
    nominal_dt_s: float  # first PID step after (re)engaging: one compass period

    def __post_init__(self) -> None:
        if not (self.request_timeout_s > 0.0 and self.heading_timeout_s > 0.0 and self.nominal_dt_s > 0.0):
            raise ValueError("TrackedSteeringParams: timeouts and nominal_dt_s must be positive")


class TrackedSteering:
    """Tracked steering: target heading from the request, heading PID at the compass rate.

    Xiong et al. 2017: Δψ = ψ2 - ψ1 = θ, so a request θ1 (here ``angle_deg``,
    positive left, i.e. -Δψ in the compass's clockwise sense) received while the
    compass reads ψ sets ψ_target = ψ + Δψ. Each request (10 Hz) re-bases the target
    on the latest heading; the PID (20 Hz, per compass sample) closes on it.

    Stale request or stale heading: both clutches released (holding a valve open
    would keep the vehicle turning), the PID reset, mode manual.
    """

    def __init__(self, params: TrackedSteeringParams) -> None:
        self._params = params
        self._pid = HeadingPid(params.pid)
        self._seq = CommandSequence()
        self._request: SteerRequest | None = None
        self._request_at: float | None = None
        self._rebase_pending = False
        self._target_heading_deg: float | None = None
        self._heading_deg: float | None = None
        self._heading_at: float | None = None
        self._running = False
        self._output = ValveOutput.off()

    @property
    def params(self) -> TrackedSteeringParams:
        return self._params

    @property
    def target_heading_deg(self) -> float | None:
        return self._target_heading_deg

    @property
    def pid(self) -> HeadingPid:
        return self._pid

    @property
    def output(self) -> ValveOutput:
        return self._output

    def on_request(self, request: SteerRequest, now: float) -> float | None:
        """A heading-change request received at ``now``; returns the target heading
        (None until a heading is known: the next compass sample sets it)."""
        self._request, self._request_at = request, now
        if self._heading_fresh(now):
            self._rebase(self._heading_deg)  # type: ignore[arg-type]  # fresh implies known
        else:
            self._rebase_pending = True
        return self._target_heading_deg

    def on_heading(self, heading_deg: float, now: float) -> ValveOutput:
        """A compass sample (compass/attitude heading_deg) taken at ``now``: one PID step."""
        previous_at = self._heading_at
        if previous_at is not None and now <= previous_at:
            return self._output  # duplicate or out of order: no new information
        self._heading_deg, self._heading_at = heading_deg, now
        if self._rebase_pending:
            self._rebase(heading_deg)
        if not self._request_fresh(now) or self._target_heading_deg is None:
            self._stop()
            return self._output
        if not self._running or previous_at is None or now - previous_at > self._params.heading_timeout_s:
            self._pid.reset()
            dt_s = self._params.nominal_dt_s
        else:
            dt_s = now - previous_at
        self._running = True
        self._output = self._pid.update(self._target_heading_deg, heading_deg, dt_s)
        return self._output

    def desired_mode(self, now: float) -> Mode:
        ok = self._request_fresh(now) and self._heading_fresh(now) and self._target_heading_deg is not None
        return Mode.AUTO if ok else Mode.MANUAL

    def command(self, now: float) -> SteerCommand:
        """The 50 Hz steer/command (the latest PID output; the PID itself runs per compass sample)."""
        mode = self.desired_mode(now)
        if mode is Mode.MANUAL:
            self._stop()
        change = self._request.angle_deg if self._request is not None else 0.0
        return build_tracked_command(self._output, mode, change, self._target_heading_deg, self._seq.next(), now)

    # -- helpers ----------------------------------------------------------------------------

    def _rebase(self, heading_deg: float) -> None:
        assert self._request is not None
        change_cw_deg = heading_change_from_angle_deg(self._request.angle_deg)  # paper's Δψ, clockwise
        self._target_heading_deg = wrap_heading_deg(heading_deg + change_cw_deg)
        self._rebase_pending = False

    def _stop(self) -> None:
        self._running = False
        self._pid.reset()
        self._output = ValveOutput.off()

    def _request_fresh(self, now: float) -> bool:
        return self._request_at is not None and now - self._request_at <= self._params.request_timeout_s

    def _heading_fresh(self, now: float) -> bool:
        return self._heading_at is not None and now - self._heading_at <= self._params.heading_timeout_s


# -- actuator monitor --------------------------------------------------------------------------


class SteeringFault(str, enum.Enum):
    """Actuator faults the steering service reports (the supervisor trips on them)."""

    STUCK = "actuator_stuck"
    RUNAWAY = "actuator_runaway"


@dataclass(frozen=True)
class ActuatorMonitorParams:
    """Thresholds of :class:`ActuatorMonitor` (docs/steering.md, "Actuator monitor"),
    built by :func:`monitor_params_from_config` from ``[steering] monitor_*`` (defaults
    and ranges declared once, in services/runtime/config.py SteeringConfig)."""

    error_deg: float  # |command - measured| above this is "off target"
    stuck_motion_deg: float  # less motion than this over stuck_window_s is "not moving"
    stuck_window_s: float  # the slowest ECU rate (0.157 rad/s = 9 deg/s) moves 9 deg in 1 s
    ramp_margin_s: float  # start-up allowance on top of |error| / rate (clutch, motor)
    runaway_away_deg: float  # motion away from the command within runaway_window_s
    runaway_window_s: float
    # After the command jumps across the measured angle the ECU needs a moment to
    # reverse (reaction, motor deceleration); motion away from the new command in
    # this time is not counted (33 deg/s for 0.1 s would already be 3.3 deg).
    reversal_s: float
    # A healthy ECU following a moving command lags it by about its reaction time
    # times the command's speed; that much more error is not "off target".
    tracking_lag_s: float

    def __post_init__(self) -> None:
        for name in ("error_deg", "stuck_motion_deg", "stuck_window_s", "runaway_away_deg", "runaway_window_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ActuatorMonitorParams.{name} must be positive")
        if not (self.ramp_margin_s >= 0.0 and self.reversal_s >= 0.0 and self.tracking_lag_s >= 0.0):
            raise ValueError("ActuatorMonitorParams: ramp_margin_s, reversal_s, tracking_lag_s must be >= 0")


@dataclass
class _Episode:
    """One stretch off target: its start, time budget and net away motion."""

    start_s: float
    deadline_s: float
    away_deg: float = 0.0


@dataclass(frozen=True)
class _Sample:
    time_s: float
    command_deg: float
    measured_deg: float
    error_deg: float
    rate_degps: float


class ActuatorMonitor:
    """Commanded versus achieved wheel angle (both in the ECU's frame), at 50 Hz.

    The ECU ramps at the commanded rate (spec "Control algorithm"), e = command -
    measured. "Off target" is |e| > error_deg + tracking_lag_s * (mean command
    speed over stuck_window_s): following a moving command, a healthy ECU lags it.
    Rules:

    * STUCK, not moving: off target for the whole of stuck_window_s while the
      measured angle moved less than stuck_motion_deg.
    * STUCK, late: an off-target episode gets the time a ramp needs,
      |e| / rate + ramp_margin_s at its start, plus |Δcommand| / rate for every
      later command change (a slower rate re-derives it); still off target after
      that is a fault. Late AND having moved away from the command during the
      episode (net, by more than stuck_motion_deg, the noise allowance) is RUNAWAY
      instead: a drift, or a wheel that went past the target and stays there.
    * RUNAWAY, moving away: the measured angle moved away from the command by more
      than runaway_away_deg within runaway_window_s, counting motion only while
      |e| > error_deg and not in the reversal_s after the command jumps across the
      measured angle (the ECU has to turn round).

    Faults latch until auto ends (``auto`` False), when everything resets: the
    supervisor drops to manual on the first report and a new engage starts clean.
    """

    def __init__(self, params: ActuatorMonitorParams) -> None:
        self._params = params
        self.reset()

    @property
    def params(self) -> ActuatorMonitorParams:
        return self._params

    @property
    def faults(self) -> frozenset[SteeringFault]:
        return frozenset(self._reasons)

    @property
    def reasons(self) -> dict[SteeringFault, str]:
        """Why each latched fault was raised (for the alarm message)."""
        return dict(self._reasons)

    def reset(self) -> None:
        self._last: _Sample | None = None
        self._episode: _Episode | None = None
        # (time, measured, command) over stuck_window_s
        self._history: deque[tuple[float, float, float]] = deque()
        # (time, cumulative away motion) over runaway_window_s
        self._away: deque[tuple[float, float]] = deque()
        self._away_total_deg = 0.0
        self._reasons: dict[SteeringFault, str] = {}
        self._reversal_until_s = -math.inf

    def update(
        self, command_deg: float, rate_radps: float, measured_deg: float, auto: bool, now: float
    ) -> frozenset[SteeringFault]:
        """One steer/status sample; returns the latched faults.

        ``command_deg``/``rate_radps``: what steer/command asks for;
        ``measured_deg``: steer/status wheel_angle_deg; ``auto``: the ECU is in auto
        and being commanded (otherwise the monitor resets and reports nothing).
        """
        if not auto:
            self.reset()
            return frozenset()
        last = self._last
        if last is not None and now <= last.time_s:
            return self.faults
        # The ECU cannot ramp slower than code 1; a zero rate would make budgets infinite.
        rate_degps = math.degrees(max(rate_radps, RATE_MIN_RADPS))
        sample = _Sample(now, command_deg, measured_deg, command_deg - measured_deg, rate_degps)
        away_deg = self._away_increment(last, sample)
        self._push_history(sample, away_deg)
        self._track_episode(last, sample, away_deg)
        self._check(sample)
        self._last = sample
        return self.faults

    # -- steps of update -----------------------------------------------------------------------

    def _away_increment(self, last: _Sample | None, s: _Sample) -> float:
        """Motion of the measured angle away from the command since the last sample (deg,
        negative = towards). Counted only while off target both before and after, so
        sensor noise about a reached target (whose error sign flips) counts nothing."""
        if last is None:
            return 0.0
        moved_deg = s.measured_deg - last.measured_deg
        flipped = (s.error_deg > 0.0) != (last.error_deg > 0.0)
        if flipped and abs(s.command_deg - last.command_deg) > abs(moved_deg):
            # The command jumped across the measured angle: the ECU must turn round,
            # which takes reversal_s (reaction, motor deceleration).
            self._reversal_until_s = s.time_s + self._params.reversal_s
        threshold = self._params.error_deg
        if abs(s.error_deg) <= threshold or abs(last.error_deg) <= threshold:
            return 0.0
        if s.time_s < self._reversal_until_s:
            return 0.0
        return -math.copysign(1.0, s.error_deg) * moved_deg

    def _off_target_deg(self) -> float:
        """error_deg plus the lag a healthy ECU shows behind a moving command: the mean
        command speed over stuck_window_s times tracking_lag_s."""
        p = self._params
        first_t, _, first_cmd = self._history[0]
        last_t, _, last_cmd = self._history[-1]
        if last_t <= first_t:
            return p.error_deg
        speed_degps = abs(last_cmd - first_cmd) / (last_t - first_t)
        return p.error_deg + p.tracking_lag_s * speed_degps

    def _track_episode(self, last: _Sample | None, s: _Sample, away_deg: float) -> None:
        p = self._params
        if abs(s.error_deg) <= self._off_target_deg():
            self._episode = None
            return
        episode = self._episode
        if episode is None:
            self._episode = _Episode(s.time_s, s.time_s + abs(s.error_deg) / s.rate_degps + p.ramp_margin_s)
            return
        if last is not None:
            # The ECU needs |Δcommand| / rate more to follow a moved target...
            episode.deadline_s += abs(s.command_deg - last.command_deg) / s.rate_degps
            # ...and a slower rate stretches what is left.
            if s.rate_degps < last.rate_degps:
                episode.deadline_s = max(
                    episode.deadline_s, s.time_s + abs(s.error_deg) / s.rate_degps + p.ramp_margin_s
                )
        episode.away_deg += away_deg

    def _push_history(self, s: _Sample, away_deg: float) -> None:
        p = self._params
        self._history.append((s.time_s, s.measured_deg, s.command_deg))
        while self._history and self._history[0][0] < s.time_s - p.stuck_window_s:
            self._history.popleft()
        self._away_total_deg += away_deg
        self._away.append((s.time_s, self._away_total_deg))
        while self._away and self._away[0][0] < s.time_s - p.runaway_window_s:
            self._away.popleft()

    def _check(self, s: _Sample) -> None:
        p = self._params
        # Away motion since the closest approach within the window: earlier motion
        # towards the command must not mask a wheel that has now turned away.
        away_recent = self._away_total_deg - min(a for _, a in self._away)
        if away_recent > p.runaway_away_deg:
            self._raise(
                SteeringFault.RUNAWAY,
                f"wheel moved {away_recent:.1f} deg away from the command in {p.runaway_window_s} s",
            )
        episode = self._episode
        if episode is None:
            return
        off_for_s = s.time_s - episode.start_s
        if off_for_s >= p.stuck_window_s:
            measured = [m for _, m, _ in self._history]
            moved = max(measured) - min(measured)
            if moved < p.stuck_motion_deg:
                self._raise(
                    SteeringFault.STUCK,
                    f"wheel moved {moved:.2f} deg in {p.stuck_window_s} s, {s.error_deg:+.1f} deg off target",
                )
        if s.time_s > episode.deadline_s:
            if episode.away_deg > p.stuck_motion_deg:
                self._raise(
                    SteeringFault.RUNAWAY,
                    f"wheel drifted {episode.away_deg:.1f} deg away from the command,"
                    f" {s.error_deg:+.1f} deg off target",
                )
            else:
                self._raise(
                    SteeringFault.STUCK,
                    f"still {s.error_deg:+.1f} deg off target {off_for_s:.2f} s after the command"
                    f" (a ramp at {s.rate_degps:.1f} deg/s would have arrived)",
                )

    def _raise(self, fault: SteeringFault, reason: str) -> None:
        self._reasons.setdefault(fault, reason)


# -- from the vehicle config ---------------------------------------------------------------


def heading_pid_params_from_config(steering: SteeringConfig) -> HeadingPidParams:
    return HeadingPidParams.from_config(steering)


def monitor_params_from_config(steering: SteeringConfig) -> ActuatorMonitorParams:
    return ActuatorMonitorParams(
        error_deg=steering.monitor_error_deg,
        stuck_motion_deg=steering.monitor_stuck_motion_deg,
        stuck_window_s=steering.monitor_stuck_window_s,
        ramp_margin_s=steering.monitor_ramp_margin_s,
        runaway_away_deg=steering.monitor_runaway_away_deg,
        runaway_window_s=steering.monitor_runaway_window_s,
        reversal_s=steering.monitor_reversal_s,
        tracking_lag_s=steering.monitor_tracking_lag_s,
    )


def wheeled_params_from_config(cfg: VehicleConfig) -> WheeledSteeringParams:
    return WheeledSteeringParams(
        wheelbase_m=cfg.wheeled.wheelbase_m,
        kingpin_track_m=cfg.wheeled.kingpin_track_m,
        max_wheel_angle_deg=cfg.wheeled.max_wheel_angle_deg,
        calibration=WasCalibration(cfg.steering.was_zero_offset_deg, cfg.steering.was_gain),
        request_timeout_s=cfg.steering.request_timeout_s,
    )


def tracked_params_from_config(cfg: VehicleConfig) -> TrackedSteeringParams:
    return TrackedSteeringParams(
        pid=heading_pid_params_from_config(cfg.steering),
        request_timeout_s=cfg.steering.request_timeout_s,
        heading_timeout_s=cfg.steering.heading_timeout_s,
        nominal_dt_s=1.0 / cfg.compass.rate_hz,
    )


def _clamp(value: float, low: float, high: float) -> float:
    return max(low, min(high, value))


# -- the wheeled service's decisions ------------------------------------------------------


class WheeledSteeringNode:
    """Everything ``rowpilot steering`` decides on a wheeled vehicle, fed with what it
    receives (the service shell and the lockstep simulator drive this one object).

    Requests set the ECU set-point (:class:`WheeledSteering`); every ``steer/status``
    with a wheel angle goes to the actuator monitor; a latched actuator fault turns
    every command manual, with the faults named (docs/steering.md "Actuator monitor").
    """

    def __init__(self, steering: WheeledSteering, monitor: ActuatorMonitor) -> None:
        self.steering = steering
        self.monitor = monitor
        self._faults: list[str] = []

    @property
    def faults(self) -> list[str]:
        return list(self._faults)

    def on_request(self, request: SteerRequest, received: float) -> None:
        self.steering.setpoint(request, received)

    def on_status(self, status: SteerStatus, received: float) -> list[str] | None:
        """Returns the new fault list when it changed, else None."""
        if status.wheel_angle_deg is None:
            return None
        sp = self.steering.last_setpoint
        found = self.monitor.update(sp.ecu_target_deg, sp.rate_radps, status.wheel_angle_deg,
                                    status.mode is Mode.AUTO, received)
        new = sorted(f.value for f in found)
        if new == self._faults:
            return None
        self._faults = new
        return list(new)

    def command(self, now: float) -> SteerCommand:
        cmd = self.steering.command(now)
        if self._faults:
            cmd = msgspec.structs.replace(cmd, mode=Mode.MANUAL, faults=list(self._faults))
        return cmd


# -- ISOBUS: a curvature-commanded vehicle (docs/isobus.md) -----------------------------------------


@dataclass(frozen=True)
class CurvatureSteeringParams:
    """Built by :func:`curvature_params_from_config`: the bicycle's wheelbase
    ([wheeled]) and the tractor's limits ([curvature]). No wheel-angle sensor: the
    steering controller closes its own loop on the curvature."""

    wheelbase_m: float
    max_curvature_1pm: float
    curvature_rate_1pms: float
    request_timeout_s: float

    def __post_init__(self) -> None:
        if not (self.wheelbase_m > 0.0 and self.max_curvature_1pm > 0.0 and self.curvature_rate_1pms > 0.0
                and self.request_timeout_s > 0.0):
            raise ValueError("CurvatureSteeringParams: every value must be positive")


def curvature_from_bicycle_deg(bicycle_deg: float, wheelbase_m: float) -> float:
    """The kinematic bicycle's curvature (1/m, positive left) for a bicycle angle
    (deg, positive left): kappa = tan(d) / L."""
    d_deg = _clamp(bicycle_deg, -MAX_BICYCLE_ANGLE_DEG, MAX_BICYCLE_ANGLE_DEG)
    return math.tan(math.radians(d_deg)) / wheelbase_m


def bicycle_deg_from_curvature(curvature_1pm: float, wheelbase_m: float) -> float:
    return math.degrees(math.atan(curvature_1pm * wheelbase_m))


class CurvatureSteering:
    """nav/steer_request -> an ISOBUS curvature command, 50 Hz.

    The request's bicycle angle becomes the curvature tan(d) / L, clamped to
    +-``max_curvature_1pm``; the command moves towards it at no more than
    ``curvature_rate_1pms``. While the bridge reports manual, the command sits on
    the machine's own estimated curvature (steer/status), so that "intended to
    steer" starts where the wheels are (bumpless). A request older than
    ``request_timeout_s`` asks for manual and holds the last curvature, as the
    wheeled path holds its set-point.
    """

    def __init__(self, params: CurvatureSteeringParams) -> None:
        self._params = params
        self._seq = CommandSequence()
        self._target = 0.0
        self._commanded = 0.0
        self._received_at: float | None = None
        self._last_tick: float | None = None
        self._engaged = False
        self.clamped = False

    @property
    def params(self) -> CurvatureSteeringParams:
        return self._params

    @property
    def target_1pm(self) -> float:
        return self._target

    @property
    def commanded_1pm(self) -> float:
        return self._commanded

    def on_request(self, request: SteerRequest, now: float) -> float:
        """Take a request received at ``now``; returns the (clamped) target curvature."""
        p = self._params
        wanted = curvature_from_bicycle_deg(request.angle_deg, p.wheelbase_m)
        self._target = _clamp(wanted, -p.max_curvature_1pm, p.max_curvature_1pm)
        self.clamped = self._target != wanted
        self._received_at = now
        return self._target

    def on_status(self, status: SteerStatus) -> None:
        """The bridge's steer/status: the machine's estimated curvature, and whether it steers."""
        self._engaged = status.mode is Mode.AUTO
        if not self._engaged and status.curvature_1pm is not None:
            limit = self._params.max_curvature_1pm
            self._commanded = _clamp(status.curvature_1pm, -limit, limit)

    def request_fresh(self, now: float) -> bool:
        return self._received_at is not None and now - self._received_at <= self._params.request_timeout_s

    def command(self, now: float) -> SteerCommand:
        """The 50 Hz steer/command."""
        p = self._params
        dt = 0.0 if self._last_tick is None else max(0.0, now - self._last_tick)
        self._last_tick = now
        fresh = self.request_fresh(now)
        if fresh:
            step = p.curvature_rate_1pms * dt
            self._commanded += _clamp(self._target - self._commanded, -step, step)
        return SteerCommand(
            stamp=now,
            kind=VehicleKind.ISOBUS,
            mode=Mode.AUTO if fresh else Mode.MANUAL,
            target_angle_deg=bicycle_deg_from_curvature(self._commanded, p.wheelbase_m),
            curvature_1pm=self._commanded,
            seq=self._seq.next(),
        )


def curvature_params_from_config(cfg: VehicleConfig) -> CurvatureSteeringParams:
    return CurvatureSteeringParams(
        wheelbase_m=cfg.wheeled.wheelbase_m,
        max_curvature_1pm=cfg.curvature.max_1pm,
        curvature_rate_1pms=cfg.curvature.rate_1pms,
        request_timeout_s=cfg.steering.request_timeout_s,
    )
