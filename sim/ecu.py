"""Emulation of the wheeled steering ECU's firmware (STM32F103). Pure: time is passed in.

Spec: docs/paper-wheeled-steering.md ("Controller (ECU)", "CAN protocol" ECU
rules, "Driver override", "Control algorithm"); the frames are decoded and encoded
only by protocol.steering_can. docs/ecu-emulator.md describes the model, its rates
and which parameters are calibration values (the paper gives no figure for them).

The firmware sees the plant only through :class:`EcuSensors` (what its ADC reads) and
drives it only through :class:`EcuOutputs` (PWM duty, H-bridge enable, clutch coil),
so any plant can be wired to it. Call :meth:`EcuFirmware.control` once per
``control_period_s`` (1 kHz by default), :meth:`EcuFirmware.receive` for every CAN
frame, and :meth:`EcuFirmware.status_due` to collect the 50 Hz 0x006 payloads.

Rules, in the spec's words where it has them:

* 0x005 Data[0] != 2: open the clutch, disable the motor, leave auto
  (``ecu_requested_mode``; any non-2 byte is manual to the ECU).
* Data[0] == 2: read the target angle, enable the motor, close the clutch, read the
  angular speed; the set-point ramps to the target at that speed (a step is a ramp),
  and a position PID (Kp 45, Ki 0.015, Kd 0.001) turns the angle error into PWM duty.
* Auto, torque signal below -800 mV or above +800 mV: open the clutch, disable the
  motor, switch to manual, DRIVER_OVERRIDE (paper: switch time under 20 ms).
* No valid 0x005 for more than 200 ms: leave auto, manual, COMMS_TIMEOUT.
* rowpilot's additions (marked **Decision** below): over-current, over-temperature and
  sensor-fault trips; an invalid 0x005 is ignored (so the timeout still protects);
  after any trip, and at power-up, auto is accepted only after the host has sent a
  manual frame ("not intended to steer" first, as the Danfoss PVED-CL requires).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from rowpilot.protocol.errors import CanCodecError
from rowpilot.protocol.steering_can import (
    ANGLE_MAX_DEG,
    ANGLE_MIN_DEG,
    BOARD_TEMP_MAX_C,
    BOARD_TEMP_MIN_C,
    ECU_TIMEOUT_S,
    HOST_TO_ECU_ID,
    MOTOR_CURRENT_MAX_A,
    PERIOD_S,
    SUPPLY_MAX_V,
    TORQUE_MAX_MV,
    TORQUE_MIN_MV,
    EcuFault,
    EcuMode,
    EcuStatus,
    HostCommand,
    decode_host_command,
    ecu_requested_mode,
    encode_ecu_status,
    next_counter,
)

__all__ = [
    "EcuCounters",
    "EcuFirmware",
    "EcuOutputs",
    "EcuParams",
    "EcuSensors",
    "SAFE_OUTPUTS",
    "hall_voltage_for_angle",
]

# Faults that keep the ECU out of auto while present: 0x006 reports mode FAULT.
# A comms timeout or an override on its own reads MANUAL with the bit set
# (docs/protocol-can.md, "ECU modes").
_FAULT_MODE_BITS = EcuFault.OVER_CURRENT | EcuFault.OVER_TEMPERATURE | EcuFault.SENSOR_FAULT
# Faults latched until the host's next manual frame (they are events, not conditions).
_LATCHED_BITS = EcuFault.COMMS_TIMEOUT | EcuFault.DRIVER_OVERRIDE | EcuFault.OVER_CURRENT


@dataclass(frozen=True)
class EcuParams:
    """Firmware constants. ``calibration`` below marks values the paper does not give."""

    # -- loop rates --------------------------------------------------------------------
    control_period_s: float = 0.001  # calibration: 1 kHz control loop (paper: rate not given)
    status_period_s: float = PERIOD_S  # spec: 0x006 at 50 Hz
    comms_timeout_s: float = ECU_TIMEOUT_S  # spec: no 0x005 for > 200 ms

    # -- position PID (spec "Control algorithm": O = Kp e + Ki sum(e) + Kd (e(k) - e(k-1)))
    kp: float = 45.0  # spec
    ki: float = 0.015  # spec
    kd: float = 0.001  # spec
    # calibration: duty = clamp(O / output_max, -1, 1). The paper does not give its output
    # scaling. Fitted (docs/simulation.md, Calibration) to [W]'s mean steady-state error
    # under 0.1 deg with no overshoot on +-20 deg steps at code 255: 70 makes an error of
    # 70 / 45 = 1.6 deg saturate the PWM (was 100, assumed: 0.17 deg steady-state error).
    output_max: float = 70.0
    # calibration: anti-windup, |Ki sum(e)| <= this (in O units: 30 = 30 % duty).
    integral_limit: float = 30.0
    # calibration: after closing the clutch, hold the PWM at 0 this long (coil pull-in)
    # before the ramp starts, so the motor does not spin up against an open clutch.
    clutch_engage_delay_s: float = 0.02

    # -- wheel-angle sensor (spec "Sensors": LA-3006, 0-5 V over 0-360 deg, right wheel)
    hall_full_scale_v: float = 5.0  # spec
    hall_range_deg: float = 360.0  # spec
    # calibration: sensor reading (deg) at wheels straight ahead; set at installation.
    angle_zero_deg: float = 180.0
    # calibration: a reading outside these volts is a broken wire (pulled to a rail).
    hall_min_v: float = 0.1
    hall_max_v: float = 4.9
    # calibration: beyond the mechanical stops (about +-42 deg) the reading is implausible.
    angle_plausible_deg: float = 45.0

    # -- column torque (spec "Driver override") ------------------------------------------
    override_threshold_mv: float = 800.0  # spec: below -800 mV or above +800 mV
    # calibration: consecutive control samples beyond the threshold before the trip
    # (a 2-sample debounce at 1 kHz: 1..2 ms, well inside the paper's < 20 ms).
    override_debounce_samples: int = 2
    # calibration: within 50 mV of the 0 / 5 V rails (+-2.5 V about the zero) the torque
    # sensor or its wiring has failed.
    torque_fault_mv: float = 2450.0
    sensor_fault_time_s: float = 0.01  # calibration: persistence before SENSOR_FAULT

    # -- protection ------------------------------------------------------------------------
    # calibration: the spec's motor stalls at over 2x its 25 A rating; a start draws that
    # for a few ms, so the trip needs the current to persist.
    over_current_a: float = 50.0
    over_current_time_s: float = 0.1
    over_temperature_c: float = 85.0  # calibration
    over_temperature_clear_c: float = 75.0  # calibration: hysteresis

    def __post_init__(self) -> None:
        if self.control_period_s <= 0.0 or self.status_period_s <= 0.0:
            raise ValueError("periods must be positive")
        if self.output_max <= 0.0 or self.integral_limit < 0.0:
            raise ValueError("output_max must be positive and integral_limit >= 0")
        if self.override_debounce_samples < 1:
            raise ValueError("override_debounce_samples must be >= 1")
        if self.over_temperature_clear_c >= self.over_temperature_c:
            raise ValueError("over_temperature_clear_c must be below over_temperature_c")


@dataclass(frozen=True)
class EcuSensors:
    """One sample of what the ECU's ADC channels read, in engineering units."""

    wheel_sensor_v: float  # Hall sensor output, 0..5 V over 0..360 deg
    torque_mv: float  # column torque signal about its zero
    motor_current_a: float  # shunt amplifier (magnitude; a source-leg shunt has no sign)
    supply_v: float
    board_temp_c: float


@dataclass(frozen=True)
class EcuOutputs:
    """What the firmware drives: TIM1 PWM duty (-1..1, positive steers left), the
    H-bridge enable (False = all MOSFETs off), the clutch coil."""

    pwm_duty: float
    motor_enabled: bool
    clutch_closed: bool


SAFE_OUTPUTS = EcuOutputs(pwm_duty=0.0, motor_enabled=False, clutch_closed=False)


@dataclass(frozen=True)
class EcuCounters:
    """Diagnostics the emulator exposes (the real firmware would keep the same)."""

    frames_received: int = 0  # 0x005 frames, valid or not
    frames_filtered: int = 0  # other IDs (the acceptance filter drops them)
    invalid_frames: int = 0  # 0x005 that failed decoding: ignored
    nonstandard_mode_frames: int = 0  # Data[0] neither 0 nor 2: read as manual
    auto_refused: int = 0  # auto frames not accepted (interlock, fault, torque held)
    overrides: int = 0
    comms_timeouts: int = 0
    status_frames: int = 0


def hall_voltage_for_angle(params: EcuParams, wheel_angle_deg: float) -> float:
    """Inverse of the firmware's conversion: the ideal sensor volts for a wheel angle
    (for stand-in plants and tests)."""
    sensor_deg = (params.angle_zero_deg + wheel_angle_deg) % params.hall_range_deg
    return sensor_deg / params.hall_range_deg * params.hall_full_scale_v


def _clamp(value: float, low: float, high: float) -> float:
    return min(max(value, low), high)


@dataclass
class _Pid:
    """Discrete position PID in the paper's form, per sample (not per second)."""

    integral: float = 0.0
    previous_error: float = 0.0

    def reset(self) -> None:
        self.integral = 0.0
        self.previous_error = 0.0

    def step(self, params: EcuParams, error: float, integrate: bool) -> float:
        # Anti-windup (calibration, the paper gives none): the sum is clamped, and it
        # only accumulates while ``integrate`` (the ramp has arrived; see _drive).
        if integrate and params.ki > 0.0:
            limit = params.integral_limit / params.ki
            self.integral = _clamp(self.integral + error, -limit, limit)
        output = (
            params.kp * error
            + params.ki * self.integral
            + params.kd * (error - self.previous_error)
        )
        self.previous_error = error
        return output


class EcuFirmware:
    """The ECU's state machine, controllers and protection. Not thread-safe (one loop)."""

    def __init__(self, params: EcuParams | None = None) -> None:
        self.params = params if params is not None else EcuParams()
        self._auto = False
        self._faults = EcuFault.NONE
        # Power-up counts as a trip: auto needs a manual frame first (Decision).
        self._awaiting_manual = True
        self._last_frame_s: float | None = None
        self._booted_s: float | None = None
        self._command: HostCommand | None = None  # latest valid auto command
        self._engage_requested = False
        self._engaged_s = 0.0
        self._setpoint_deg = 0.0
        self._last_control_s: float | None = None
        self._pid = _Pid()
        self._torque_over_count = 0
        self._over_current_since: float | None = None
        self._sensor_bad_since: float | None = None
        self._sensor_good_since: float | None = None
        self._sensors: EcuSensors | None = None
        self._wheel_angle_deg = 0.0
        self._outputs = SAFE_OUTPUTS
        self._next_status_s: float | None = None
        self._last_reported: tuple[EcuMode, EcuFault] | None = None  # (mode, faults) last sent
        self._counter = 0
        self._counts = EcuCounters()

    # -- public read-only view ---------------------------------------------------------

    @property
    def mode(self) -> EcuMode:
        if self._faults & _FAULT_MODE_BITS:
            return EcuMode.FAULT
        return EcuMode.AUTO if self._auto else EcuMode.MANUAL

    @property
    def faults(self) -> EcuFault:
        return self._faults

    @property
    def setpoint_deg(self) -> float:
        """The ramped internal set-point the PID follows."""
        return self._setpoint_deg

    @property
    def wheel_angle_deg(self) -> float:
        """The wheel angle the firmware last computed from the Hall sensor."""
        return self._wheel_angle_deg

    @property
    def outputs(self) -> EcuOutputs:
        return self._outputs

    @property
    def counters(self) -> EcuCounters:
        return self._counts

    @property
    def awaiting_manual(self) -> bool:
        """True while auto is refused until the host sends a manual frame."""
        return self._awaiting_manual

    # -- CAN receive -------------------------------------------------------------------

    def receive(self, can_id: int, data: bytes, now: float) -> None:
        """One received CAN frame (standard ID). Never raises on any frame content."""
        if can_id != HOST_TO_ECU_ID:
            self._count("frames_filtered")
            return
        self._count("frames_received")
        data = bytes(data)
        if len(data) >= 1 and ecu_requested_mode(data[0]) is EcuMode.MANUAL:
            self._receive_manual(data, now)
            return
        try:
            command = decode_host_command(data)
        except CanCodecError:
            # Decision: an invalid frame is ignored (it does not refresh the timeout), so
            # a host sending garbage is caught by the 200 ms timeout, not by a crash.
            self._count("invalid_frames")
            return
        self._receive_auto(command, now)

    def _receive_manual(self, data: bytes, now: float) -> None:
        # Spec: Data[0] != 2 -> open the clutch, disable the motor, leave auto. The ECU
        # reads nothing else of a manual frame, so only its length must be right.
        if len(data) != 8:
            self._count("invalid_frames")
            return
        if data[0] != EcuMode.MANUAL:
            self._count("nonstandard_mode_frames")
        self._last_frame_s = now
        self._leave_auto()
        # "Not intended to steer": a manual frame acknowledges latched trips (Decision).
        self._awaiting_manual = False
        self._faults &= ~_LATCHED_BITS
        self._command = None
        self._engage_requested = False

    def _receive_auto(self, command: HostCommand, now: float) -> None:
        self._last_frame_s = now
        self._command = command
        if not self._auto:
            self._engage_requested = True  # control() decides, it has the sensors

    # -- control loop ------------------------------------------------------------------

    def control(self, sensors: EcuSensors, now: float) -> EcuOutputs:
        """One control-loop tick at ``now``: protection, mode logic, ramp, PID."""
        dt = self._tick_dt(now)
        self._sensors = sensors
        angle = self._angle_from_sensor(sensors.wheel_sensor_v)
        if math.isfinite(angle):  # a dead channel keeps the last good sample (and trips below)
            self._wheel_angle_deg = angle
        self._check_comms(now)
        self._check_sensors(sensors, now)
        self._check_temperature(sensors)
        self._check_current(sensors, now)
        self._check_override(sensors)
        if self._engage_requested:
            self._engage_requested = False
            self._try_engage(sensors, now)
        self._outputs = self._drive(now, dt) if self._auto else SAFE_OUTPUTS
        return self._outputs

    def _tick_dt(self, now: float) -> float:
        previous, self._last_control_s = self._last_control_s, now
        if self._booted_s is None:
            self._booted_s = now
        if previous is None:
            return self.params.control_period_s
        # A late or repeated tick must not jump or reverse the ramp.
        return _clamp(now - previous, 0.0, 5.0 * self.params.control_period_s)

    def _angle_from_sensor(self, volts: float) -> float:
        p = self.params
        sensor_deg = volts / p.hall_full_scale_v * p.hall_range_deg
        # Wrap into -180..180 about the calibrated zero.
        return (sensor_deg - p.angle_zero_deg + 180.0) % 360.0 - 180.0

    def _check_comms(self, now: float) -> None:
        # Spec: no CAN frame for more than 200 ms -> leave auto, manual, alarm. Also
        # raised in manual (the host is gone either way); timed from power-up if no
        # frame ever came.
        reference = self._last_frame_s if self._last_frame_s is not None else self._booted_s
        if reference is None or now - reference <= self.params.comms_timeout_s:
            return
        if not self._faults & EcuFault.COMMS_TIMEOUT:
            self._count("comms_timeouts")
        self._trip(EcuFault.COMMS_TIMEOUT)
        self._command = None
        self._engage_requested = False

    def _check_override(self, sensors: EcuSensors) -> None:
        # Spec "Driver override": in auto, beyond +-800 mV -> clutch open, motor off,
        # manual. The ADC samples the channel every control tick; N consecutive
        # samples beyond the threshold (debounce against a single spike) trip it.
        beyond = abs(sensors.torque_mv) > self.params.override_threshold_mv
        self._torque_over_count = self._torque_over_count + 1 if beyond else 0
        if self._auto and self._torque_over_count >= self.params.override_debounce_samples:
            self._count("overrides")
            self._trip(EcuFault.DRIVER_OVERRIDE)

    def _check_current(self, sensors: EcuSensors, now: float) -> None:
        if sensors.motor_current_a <= self.params.over_current_a:
            self._over_current_since = None
            return
        if self._over_current_since is None:
            self._over_current_since = now
        if now - self._over_current_since >= self.params.over_current_time_s:
            self._trip(EcuFault.OVER_CURRENT)

    def _check_temperature(self, sensors: EcuSensors) -> None:
        p = self.params
        if sensors.board_temp_c > p.over_temperature_c:
            self._trip(EcuFault.OVER_TEMPERATURE)
        elif sensors.board_temp_c < p.over_temperature_clear_c:
            self._faults &= ~EcuFault.OVER_TEMPERATURE

    def _sensor_out_of_range(self, sensors: EcuSensors) -> bool:
        p = self.params
        return (
            not p.hall_min_v <= sensors.wheel_sensor_v <= p.hall_max_v
            or abs(self._wheel_angle_deg) > p.angle_plausible_deg
            or abs(sensors.torque_mv) >= p.torque_fault_mv
            or not all(math.isfinite(v) for v in (sensors.wheel_sensor_v, sensors.torque_mv))
        )

    def _check_sensors(self, sensors: EcuSensors, now: float) -> None:
        persist = self.params.sensor_fault_time_s
        if self._sensor_out_of_range(sensors):
            self._sensor_good_since = None
            self._sensor_bad_since = self._sensor_bad_since if self._sensor_bad_since is not None else now
            if now - self._sensor_bad_since >= persist:
                self._trip(EcuFault.SENSOR_FAULT)
            return
        self._sensor_bad_since = None
        self._sensor_good_since = self._sensor_good_since if self._sensor_good_since is not None else now
        if now - self._sensor_good_since >= persist:
            self._faults &= ~EcuFault.SENSOR_FAULT

    def _trip(self, fault: EcuFault) -> None:
        """Set a fault, leave auto, and refuse auto until the host sends a manual frame."""
        self._faults |= fault
        self._awaiting_manual = True
        if self._auto:
            self._leave_auto()

    def _leave_auto(self) -> None:
        self._auto = False
        self._pid.reset()
        self._outputs = SAFE_OUTPUTS

    def _try_engage(self, sensors: EcuSensors, now: float) -> None:
        held = abs(sensors.torque_mv) > self.params.override_threshold_mv
        # Auto needs: the host's manual frame since the last trip, no fault bit at all
        # (latched ones clear on that manual frame, live ones when their cause goes),
        # and the driver's hands off the wheel (else the override would trip at once).
        if self._awaiting_manual or self._faults or held or self._command is None:
            self._count("auto_refused")
            return
        # Spec: enable the motor, close the clutch. Bumpless: the ramp starts at the
        # wheel's present angle, so the motor never jumps to a distant target.
        self._auto = True
        self._engaged_s = now
        self._setpoint_deg = self._wheel_angle_deg
        self._pid.reset()

    def _drive(self, now: float, dt: float) -> EcuOutputs:
        command = self._command
        if command is None or now - self._engaged_s < self.params.clutch_engage_delay_s:
            self._setpoint_deg = self._wheel_angle_deg
            return EcuOutputs(0.0, motor_enabled=True, clutch_closed=True)
        self._setpoint_deg = self._ramp(command, dt)
        error = self._setpoint_deg - self._wheel_angle_deg
        # The integral only removes the steady-state error once the set-point sits on
        # the target; summing the tracking lag of a ramp winds it up and overshoots
        # (the paper reports < 1 % overshoot). Calibration decision.
        arrived = self._setpoint_deg == command.target_angle_deg
        output = self._pid.step(self.params, error, integrate=arrived)
        duty = _clamp(output / self.params.output_max, -1.0, 1.0)
        return EcuOutputs(duty, motor_enabled=True, clutch_closed=True)

    def _ramp(self, command: HostCommand, dt: float) -> float:
        # Spec outer loop: the wheel moves towards the target at the commanded angular
        # speed (Data[7]); the set-point moves at that speed, so a step becomes a ramp.
        step_deg = math.degrees(command.rate_radps) * dt
        delta = command.target_angle_deg - self._setpoint_deg
        return command.target_angle_deg if abs(delta) <= step_deg else self._setpoint_deg + math.copysign(step_deg, delta)

    # -- 0x006 status --------------------------------------------------------------------

    def status_due(self, now: float) -> bytes | None:
        """The 0x006 payload when one is due (every status_period_s), else None.

        A change of mode or fault bits is reported at once, off the 50 Hz grid
        (event-driven status): a host waiting for the ECU to confirm that it has
        left auto (torque override, timeout) learns it within a control tick
        instead of up to one status period later.
        """
        period = self.params.status_period_s
        if self._next_status_s is None:
            self._next_status_s = now
        reported = (self.mode, self.faults)
        changed = self._last_reported is not None and reported != self._last_reported
        self._last_reported = reported
        # Due within half a control tick: the firmware counts ticks, so a frame is never
        # put off by one tick because k * period rounded below n * status_period.
        if not changed and now < self._next_status_s - 0.5 * self.params.control_period_s:
            return None
        # Fixed schedule; after a stall of more than a period, resynchronise rather
        # than sending a burst of stale frames.
        self._next_status_s += period
        if self._next_status_s <= now:
            self._next_status_s = now + period
        payload = encode_ecu_status(self.status())
        self._counter = next_counter(self._counter)
        self._count("status_frames")
        return payload

    def status(self) -> EcuStatus:
        """The present status, saturated into 0x006's ranges as firmware would."""
        sensors = self._sensors
        torque = sensors.torque_mv if sensors else 0.0
        current = sensors.motor_current_a if sensors else 0.0
        temp = sensors.board_temp_c if sensors else 25.0
        supply = sensors.supply_v if sensors else 0.0
        return EcuStatus(
            mode=self.mode,
            wheel_angle_deg=_finite_clamp(self._wheel_angle_deg, ANGLE_MIN_DEG, ANGLE_MAX_DEG),
            torque_mv=_finite_clamp(torque, TORQUE_MIN_MV, TORQUE_MAX_MV),
            motor_current_a=_finite_clamp(current, 0.0, MOTOR_CURRENT_MAX_A),
            board_temp_c=_finite_clamp(temp, BOARD_TEMP_MIN_C, BOARD_TEMP_MAX_C),
            supply_v=_finite_clamp(supply, 0.0, SUPPLY_MAX_V),
            clutch_closed=self._outputs.clutch_closed,
            faults=self._faults,
            counter=self._counter,
        )

    def _count(self, name: str) -> None:
        self._counts = replace(self._counts, **{name: getattr(self._counts, name) + 1})


def _finite_clamp(value: float, low: float, high: float) -> float:
    """Saturate a reading into a field's range; a NaN (dead ADC channel) reads low."""
    if not math.isfinite(value):
        return high if value > 0 else low
    return _clamp(value, low, high)
