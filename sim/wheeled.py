"""Wheeled vehicle: DC-motor auto-steering chain on a full hydraulic steering unit.

Pure plant model, no I/O. Spec docs/paper-wheeled-steering.md ("Mechanism",
"Sensors") describes the chain this module simulates:

    12 V DC motor -> electromagnetic clutch -> worm gear 20.5 (self-locking)
      -> steering column (torsion-bar torque sensor up to the steering wheel)
      -> full hydraulic steering unit (orbitrol) -> front wheels (Ackermann)
      -> right-wheel Hall angle sensor

and the vehicle under it (kinematic bicycle). Equations, parameter sources and the
modelling decisions are in docs/simulation.md; the essentials:

* Motor: sim.dcmotor (exact armature update, semi-implicit mechanics on sub-steps).
* Clutch: a coil current with first-order rise/decay and pull-in / drop-out
  thresholds (hence the engage/release delays). **Modelling decision**: the spec
  places the clutch between motor and worm, but a self-locking worm would then keep
  the column locked with the clutch open, contradicting "clutch open: the driver
  steers". We model "clutch open" as the column fully free of the drive.
* Worm, self-locking: torque passes forward with efficiency eta; column torque that
  resists the motion reaches the motor as T / (N eta); column torque that aids the
  motion (or tries to turn the drive at rest) is absorbed by the mesh. With the
  clutch closed the driver therefore cannot turn the column; the torque shows on
  the torsion bar (what the ECU's +-800 mV override detects), and to stop the
  motor the driver must overpower it.
* Column: steering wheel (hand wheel) -- torsion bar -- lower column. The torque
  sensor reads the torsion-bar torque: torque_mv = k * T_torsion.
* Orbitrol: backlash (deadband) between column and metering rotor; wheel angle
  moves by a fixed number of degrees per metering-rotor revolution; leakage lets
  the wheels drift slowly back under the aligning load; hard stops at
  +-steer_stop_deg, where the relief valve makes the column heavy.
* Vehicle: kinematic bicycle about the rear-axle centre, speed as an input, exact
  arc integration, optional lateral slip (downhill on a rolled slope plus an
  Ornstein-Uhlenbeck disturbance drawn from the caller's numpy Generator).

Angles: wheel/bicycle angles positive left (the spec and the CAN frame). Headings:
degrees clockwise from north; internally the yaw is the mathematical angle (rad,
counter-clockwise from east) and `heading_deg` converts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from rowpilot.services.steering.ackermann import right_wheel_from_bicycle
from rowpilot.sim.dcmotor import DCMotorParams, armature_update, coulomb_velocity_update
from rowpilot.sim.world import arc_pose_step, heading_deg_from_yaw_rad, yaw_rad_from_heading_deg

__all__ = [
    "BatteryParams",
    "BoardThermalParams",
    "OrbitrolParams",
    "SteeringDriveParams",
    "VehicleGeometry",
    "WheeledInputs",
    "WheeledNoiseParams",
    "WheeledParams",
    "WheeledSensorParams",
    "WheeledSensors",
    "WheeledState",
    "adc_counts",
    "bicycle_pose_step",
    "current_counts_to_a",
    "hall_counts_to_sensor_deg",
    "hall_voltage_v",
    "measure",
    "ntc_counts_to_temp_c",
    "orbitrol_meter_update",
    "step",
    "torque_signal_mv",
    "torsion_torque_nm",
]

TWO_PI = 2.0 * math.pi
KELVIN_OFFSET = 273.15


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class VehicleGeometry:
    wheelbase_m: float = 2.5  # assumed: typical tractor wheelbase 2.2..3.0 m (spec silent)
    kingpin_track_m: float = 1.6  # assumed: typical tractor front kingpin track (spec silent)
    steer_stop_deg: float = 42.0  # assumed: mechanical stops just past the CAN frame's +-40 deg range
    # assumed: downhill side-slip of a wheeled tractor on a rolled slope, lateral
    # velocity = gain * sin(roll) * |speed| (about 0.9 % of speed at 5 deg roll).
    slope_slip_gain: float = 0.1


@dataclass(frozen=True)
class SteeringDriveParams:
    worm_ratio: float = 20.5  # spec: worm gear ratio 20.5
    # derived: spec max column torque 30 N·m at the motor's stall torque
    # (Kt * V / R - Tc = 3.70 N·m for the spec motor): eta = 30 / (3.70 * 20.5) = 0.395;
    # below 0.5, consistent with a self-locking worm.
    worm_forward_efficiency: float = 0.395
    column_inertia_kgm2: float = 0.01  # assumed: worm wheel + lower column + orbitrol input
    handwheel_inertia_kgm2: float = 0.03  # assumed: typical tractor steering wheel 0.02..0.05 kg·m²
    handwheel_coulomb_nm: float = 0.3  # assumed: upper column bearings and seals
    handwheel_viscous_nms_per_rad: float = 0.05  # assumed
    torsion_bar_stiffness_nm_per_rad: float = 57.3  # assumed: 1 N·m/deg, typical torsion-bar torque sensor
    torsion_bar_damping_nms_per_rad: float = 0.8  # assumed: damps the hand-wheel mode (zeta ~ 0.3)
    clutch_coil_current_a: float = 0.8  # assumed: typical 12 V, ~10 W electromagnetic clutch coil
    clutch_on_time_constant_s: float = 0.015  # assumed: coil L/R; pull-in at 70 % -> ~18 ms engage
    clutch_off_time_constant_s: float = 0.004  # assumed: fast-release suppressor; drop-out at 30 % -> ~5 ms
    clutch_pull_in_fraction: float = 0.7  # assumed
    clutch_drop_out_fraction: float = 0.3  # assumed
    max_substep_s: float = 2.5e-4  # sub-step for the column/torsion-bar mechanics and the motor


@dataclass(frozen=True)
class OrbitrolParams:
    # assumed: 2.76 column turns lock to lock over +-40 deg (29 deg of bicycle angle per column
    # rev). Tractors use about 3..5 turns; the spec's figures force the low end: the paper
    # measured 0.581 rad/s (33 deg/s) at the motor's top speed, and the loaded motor turns
    # ~1400 r/min = 1.14 column rev/s through the 20.5 worm. Calibrated later (docs/simulation.md).
    wheel_deg_per_column_rev: float = 29.0
    deadband_column_deg: float = 4.0  # assumed: spool/sleeve play, +-4 deg of column before metering
    coulomb_nm: float = 1.0  # assumed: typical orbitrol steering torque 0.5..3 N·m
    viscous_nms_per_rad: float = 0.1  # assumed
    relief_extra_nm: float = 8.0  # assumed: extra column torque when steering into a stop (relief valve)
    # assumed: leakage past the metering gerotor under the tyres' aligning load: drift back
    # towards centre at leak * angle (0.2 deg/s at 20 deg), scaled by min(1, |v| / 1 m/s).
    leak_per_s: float = 0.01
    leak_reference_speed_mps: float = 1.0


@dataclass(frozen=True)
class WheeledSensorParams:
    adc_reference_v: float = 3.3  # spec: STM32F103 (12-bit ADC on 3.3 V)
    adc_bits: int = 12  # spec: STM32F103
    # Hall sensor LA-3006-5VV05 (spec): 5 V supply, 0..5 V over 0..360 deg, linearity 0.3 %.
    hall_full_scale_v: float = 5.0
    hall_range_deg: float = 360.0
    hall_nonlinearity_fs: float = 0.0025  # assumed: fixed sine-shaped error, 0.25 % FS, inside the 0.3 % spec
    hall_zero_deg: float = 180.0  # assumed: mounted so straight ahead reads mid-range (no wrap over +-50 deg)
    hall_mount_offset_deg: float = 1.5  # assumed: installation error the ECU has to calibrate out
    divider_5v_to_adc: float = 0.66  # assumed: 5 V sensor outputs divided to 3.3 V for the ADC
    # Torque sensor QCG-N1IL-100 (spec): 0..5 V, signal in mV about its zero.
    # assumed k = 80 mV/N·m: driver steering torque up to 5 N·m -> +-400 mV, a grab >= 10 N·m
    # -> beyond +-800 mV, the motor turning the column (torsion <= 2.5 N·m) -> within +-200 mV,
    # and the spec's max column torque 30 N·m -> 2.4 V, inside the +-2.5 V output span.
    torque_mv_per_nm: float = 80.0
    torque_span_mv: float = 2500.0  # 0..5 V output about a 2.5 V zero
    torque_zero_error_mv: float = 0.0  # assumed: zeroed at installation
    shunt_ohm: float = 0.005  # spec: 5 mΩ shunt in the H-bridge source leg
    shunt_gain: float = 51.0  # spec: amplified 51x into the ADC (saturates the 3.3 V ADC at 12.9 A)
    ntc_r25_ohm: float = 10_000.0  # spec: 10 kΩ NTC
    ntc_beta_k: float = 3950.0  # assumed: typical 10 k NTC B25/85
    ntc_series_ohm: float = 10_000.0  # spec: in series with 10 kΩ
    ntc_supply_v: float = 3.3  # spec: across 3.3 V (NTC on the low side: assumed)
    supply_divider: float = 0.18  # assumed: battery sense divider, 18.3 V full scale
    clutch_sense_ohm: float = 0.1  # assumed: clutch-coil current sense resistor
    clutch_sense_gain: float = 20.0  # assumed


@dataclass(frozen=True)
class BoardThermalParams:
    ambient_c: float = 25.0  # assumed
    mosfet_rds_on_ohm: float = 0.006  # assumed: AP9990GH class 60 V 100 A MOSFET; two conduct at a time
    standby_w: float = 1.0  # assumed: logic, gate drivers, regulators
    thermal_resistance_k_per_w: float = 4.0  # assumed: board + small heat sink to ambient
    heat_capacity_j_per_k: float = 80.0  # assumed: time constant ~5 min


@dataclass(frozen=True)
class BatteryParams:
    emf_v: float = 12.0  # spec: 12 V battery, rated voltage 12 V
    internal_resistance_ohm: float = 0.01  # assumed: lead-acid battery plus wiring


@dataclass(frozen=True)
class WheeledNoiseParams:
    """Standard deviations of every random disturbance; `none()` switches them all off."""

    hall_v: float = 0.002  # assumed: ~0.15 deg of sensor noise
    torque_mv: float = 3.0  # assumed
    current_a: float = 0.05  # assumed
    ntc_v: float = 0.002  # assumed
    supply_v: float = 0.02  # assumed
    lateral_slip_mps: float = 0.01  # assumed: random lateral slip (OU process) on rough ground
    lateral_slip_time_constant_s: float = 2.0  # assumed

    @classmethod
    def none(cls) -> WheeledNoiseParams:
        return cls(hall_v=0.0, torque_mv=0.0, current_a=0.0, ntc_v=0.0, supply_v=0.0, lateral_slip_mps=0.0)


@dataclass(frozen=True)
class WheeledParams:
    motor: DCMotorParams = field(default_factory=DCMotorParams.spec_12v_130w)
    drive: SteeringDriveParams = field(default_factory=SteeringDriveParams)
    orbitrol: OrbitrolParams = field(default_factory=OrbitrolParams)
    geometry: VehicleGeometry = field(default_factory=VehicleGeometry)
    sensors: WheeledSensorParams = field(default_factory=WheeledSensorParams)
    thermal: BoardThermalParams = field(default_factory=BoardThermalParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    noise: WheeledNoiseParams = field(default_factory=WheeledNoiseParams)

    def without_noise(self) -> WheeledParams:
        return replace(self, noise=WheeledNoiseParams.none())


# --------------------------------------------------------------------------- state, inputs


@dataclass(frozen=True)
class WheeledState:
    motor_current_a: float = 0.0
    motor_speed_radps: float = 0.0
    column_angle_rad: float = 0.0
    column_speed_radps: float = 0.0
    handwheel_angle_rad: float = 0.0
    handwheel_speed_radps: float = 0.0
    meter_angle_rad: float = 0.0  # orbitrol metering rotor (column minus backlash)
    bicycle_angle_deg: float = 0.0  # vehicle (centre) steering angle, positive left
    clutch_coil_a: float = 0.0
    clutch_closed: bool = False
    board_temp_c: float = 25.0
    supply_v: float = 12.0
    x_m: float = 0.0  # rear-axle centre, east
    y_m: float = 0.0  # rear-axle centre, north
    yaw_rad: float = math.pi / 2.0  # CCW from east; pi/2 = heading north
    lateral_slip_mps: float = 0.0  # OU lateral slip disturbance, positive left
    time_s: float = 0.0

    @classmethod
    def initial(
        cls,
        params: WheeledParams,
        *,
        x_m: float = 0.0,
        y_m: float = 0.0,
        heading_deg: float = 0.0,
        bicycle_angle_deg: float = 0.0,
    ) -> WheeledState:
        return cls(
            bicycle_angle_deg=bicycle_angle_deg,
            board_temp_c=params.thermal.ambient_c,
            supply_v=params.battery.emf_v,
            x_m=x_m,
            y_m=y_m,
            yaw_rad=yaw_rad_from_heading_deg(heading_deg),
        )

    @property
    def heading_deg(self) -> float:
        return heading_deg_from_yaw_rad(self.yaw_rad)

    def right_wheel_deg(self, geometry: VehicleGeometry) -> float:
        return right_wheel_from_bicycle(self.bicycle_angle_deg, geometry.wheelbase_m, geometry.kingpin_track_m)


@dataclass(frozen=True)
class WheeledInputs:
    pwm_duty: float = 0.0  # -1..1, H-bridge duty (positive steers left)
    clutch_closed: bool = False  # clutch command (coil energised)
    bridge_enabled: bool = True  # False: all MOSFETs off (the ECU's "disable the motor")
    driver_torque_nm: float = 0.0  # driver's torque on the steering wheel, positive left
    speed_mps: float = 0.0  # vehicle speed along its heading (negative = reversing)
    roll_deg: float = 0.0  # terrain roll, positive = right side down (slides the vehicle right)


@dataclass(frozen=True)
class WheeledSensors:
    """What the ECU's ADC sees (counts) and the same converted to engineering units."""

    hall_v: float
    hall_counts: int
    torque_mv: float
    current_counts: int
    motor_current_a: float  # magnitude only: a source-leg shunt cannot see direction
    ntc_counts: int
    board_temp_c: float
    supply_v: float
    clutch_current_a: float


# --------------------------------------------------------------------------- pure pieces


def torsion_torque_nm(params: WheeledParams, state: WheeledState) -> float:
    """Torque in the torsion bar, positive when the steering wheel leads the column (driver turning left)."""
    drive = params.drive
    return drive.torsion_bar_stiffness_nm_per_rad * (
        state.handwheel_angle_rad - state.column_angle_rad
    ) + drive.torsion_bar_damping_nms_per_rad * (state.handwheel_speed_radps - state.column_speed_radps)


def torque_signal_mv(sensors: WheeledSensorParams, torsion_nm: float) -> float:
    """Torque sensor output about its zero: k * T, clipped to the 0..5 V output span."""
    raw_mv = sensors.torque_mv_per_nm * torsion_nm + sensors.torque_zero_error_mv
    return max(-sensors.torque_span_mv, min(sensors.torque_span_mv, raw_mv))


def hall_voltage_v(sensors: WheeledSensorParams, sensor_angle_deg: float) -> float:
    """LA-3006 output for a shaft angle: linear 0..5 V over 0..360 deg plus a fixed smooth error.

    The error is a sine over the range (zero at both ends), so its deviation from the
    end-point line is at most `hall_nonlinearity_fs` of full scale (spec: 0.3 %).
    """
    fraction = (sensor_angle_deg % sensors.hall_range_deg) / sensors.hall_range_deg
    error = sensors.hall_nonlinearity_fs * math.sin(TWO_PI * fraction)
    return sensors.hall_full_scale_v * (fraction + error)


def adc_counts(sensors: WheeledSensorParams, adc_v: float) -> int:
    """12-bit quantisation on the ADC reference, saturating at both rails."""
    top = (1 << sensors.adc_bits) - 1
    return int(max(0, min(top, round(adc_v / sensors.adc_reference_v * top))))


def _counts_to_adc_v(sensors: WheeledSensorParams, counts: int) -> float:
    return counts * sensors.adc_reference_v / ((1 << sensors.adc_bits) - 1)


def hall_counts_to_sensor_deg(sensors: WheeledSensorParams, counts: int) -> float:
    """Nominal (linear) conversion the ECU applies; subtract the calibrated zero to get the wheel angle."""
    volts = _counts_to_adc_v(sensors, counts) / sensors.divider_5v_to_adc
    return volts / sensors.hall_full_scale_v * sensors.hall_range_deg


def current_counts_to_a(sensors: WheeledSensorParams, counts: int) -> float:
    return _counts_to_adc_v(sensors, counts) / (sensors.shunt_ohm * sensors.shunt_gain)


def ntc_counts_to_temp_c(sensors: WheeledSensorParams, counts: int) -> float:
    """Divider reading -> NTC resistance -> temperature by the beta equation."""
    top = (1 << sensors.adc_bits) - 1
    counts = max(1, min(top - 1, counts))
    volts = _counts_to_adc_v(sensors, counts)
    r_ntc = sensors.ntc_series_ohm * volts / (sensors.ntc_supply_v - volts)
    inv_t = 1.0 / (25.0 + KELVIN_OFFSET) + math.log(r_ntc / sensors.ntc_r25_ohm) / sensors.ntc_beta_k
    return 1.0 / inv_t - KELVIN_OFFSET


def _ntc_voltage_v(sensors: WheeledSensorParams, temp_c: float) -> float:
    t_k = temp_c + KELVIN_OFFSET
    r_ntc = sensors.ntc_r25_ohm * math.exp(sensors.ntc_beta_k * (1.0 / t_k - 1.0 / (25.0 + KELVIN_OFFSET)))
    return sensors.ntc_supply_v * r_ntc / (r_ntc + sensors.ntc_series_ohm)


def orbitrol_meter_update(meter_rad: float, column_rad: float, deadband_rad: float) -> float:
    """Backlash: the metering rotor follows the column only once the column is `deadband_rad` away."""
    if column_rad - meter_rad > deadband_rad:
        return column_rad - deadband_rad
    if column_rad - meter_rad < -deadband_rad:
        return column_rad + deadband_rad
    return meter_rad


def bicycle_pose_step(
    x_m: float,
    y_m: float,
    yaw_rad: float,
    speed_mps: float,
    bicycle_angle_deg: float,
    wheelbase_m: float,
    dt_s: float,
    lateral_mps: float = 0.0,
) -> tuple[float, float, float]:
    """Kinematic bicycle about the rear-axle centre: yaw rate = v tan(d) / L, exact arc over dt.

    `lateral_mps` adds a sideways slip velocity (positive left of the heading).
    """
    yaw_rate = speed_mps * math.tan(math.radians(bicycle_angle_deg)) / wheelbase_m
    return arc_pose_step(x_m, y_m, yaw_rad, speed_mps, yaw_rate, dt_s, lateral_mps)


def _sign(value: float) -> float:
    return 1.0 if value > 0.0 else (-1.0 if value < 0.0 else 0.0)


# --------------------------------------------------------------------------- dynamics


def _clutch_update(
    drive: SteeringDriveParams, coil_a: float, closed: bool, command: bool, h: float
) -> tuple[float, bool]:
    """Coil current first-order towards its target; the clutch engages/releases at thresholds."""
    target = drive.clutch_coil_current_a if command else 0.0
    tau = drive.clutch_on_time_constant_s if target > coil_a else drive.clutch_off_time_constant_s
    coil_a = target + (coil_a - target) * math.exp(-h / tau)
    if not closed and coil_a >= drive.clutch_pull_in_fraction * drive.clutch_coil_current_a:
        closed = True
    elif closed and coil_a <= drive.clutch_drop_out_fraction * drive.clutch_coil_current_a:
        closed = False
    return coil_a, closed


def _column_resistance_nm(orbitrol: OrbitrolParams, bicycle_deg: float, stop_deg: float, direction: float) -> float:
    """Coulomb resistance of the orbitrol, heavier when steering further into a stop."""
    into_stop = abs(bicycle_deg) >= stop_deg and direction * bicycle_deg > 0.0
    return orbitrol.coulomb_nm + (orbitrol.relief_extra_nm if into_stop else 0.0)


def _drive_speed_closed(
    params: WheeledParams, motor_speed: float, motor_torque_nm: float, torsion_nm: float, bicycle_deg: float, h: float
) -> float:
    """Motor speed update with the clutch closed (motor, worm and column move as one).

    Self-locking worm: the direction of motion is the motor's (or, at rest, the
    direction the motor pushes); column torque along that direction reaches the
    motor only when it resists, as T / (N eta); aiding torque is absorbed.
    """
    motor, drive, orbitrol = params.motor, params.drive, params.orbitrol
    ratio = drive.worm_ratio
    direction = _sign(motor_speed) if motor_speed != 0.0 else _sign(motor_torque_nm)
    if direction == 0.0:
        return 0.0  # nothing drives the worm: locked
    column_speed = motor_speed / ratio
    column_along_nm = (
        direction * torsion_nm
        - _column_resistance_nm(orbitrol, bicycle_deg, params.geometry.steer_stop_deg, direction)
        - orbitrol.viscous_nms_per_rad * abs(column_speed)
    )
    reflected_nm = column_along_nm / (ratio * drive.worm_forward_efficiency) if column_along_nm < 0.0 else 0.0
    drive_along_nm = (
        direction * motor_torque_nm
        - motor.coulomb_friction_nm
        - motor.viscous_friction_nms_per_rad * abs(motor_speed)
        + reflected_nm
    )
    inertia = motor.rotor_inertia_kgm2 + drive.column_inertia_kgm2 / (ratio * ratio)
    if motor_speed == 0.0 and drive_along_nm <= 0.0:
        return 0.0
    updated = motor_speed + direction * drive_along_nm * h / inertia
    return 0.0 if updated * direction < 0.0 else updated


def _column_speed_open(
    params: WheeledParams, column_speed: float, torsion_nm: float, bicycle_deg: float, h: float
) -> float:
    """Free column (clutch open): torsion bar against the orbitrol's friction."""
    orbitrol = params.orbitrol
    direction = _sign(column_speed) if column_speed != 0.0 else _sign(torsion_nm)
    resistance = _column_resistance_nm(orbitrol, bicycle_deg, params.geometry.steer_stop_deg, direction)
    drive_nm = torsion_nm - orbitrol.viscous_nms_per_rad * column_speed
    return coulomb_velocity_update(column_speed, drive_nm, resistance, params.drive.column_inertia_kgm2, h)


def _motor_speed_free(motor: DCMotorParams, speed: float, current_a: float, h: float) -> float:
    drive_nm = motor.torque_constant_nm_per_a * current_a - motor.viscous_friction_nms_per_rad * speed
    return coulomb_velocity_update(speed, drive_nm, motor.coulomb_friction_nm, motor.rotor_inertia_kgm2, h)


def _sync_on_engage(drive: SteeringDriveParams, motor: DCMotorParams, motor_speed: float, column_speed: float) -> float:
    """Clutch closing: common speed from conserved momentum (in motor coordinates)."""
    ratio = drive.worm_ratio
    momentum = motor.rotor_inertia_kgm2 * motor_speed + drive.column_inertia_kgm2 * column_speed / ratio
    return momentum / (motor.rotor_inertia_kgm2 + drive.column_inertia_kgm2 / (ratio * ratio))


def _orbitrol_update(
    params: WheeledParams, meter_rad: float, column_rad: float, bicycle_deg: float, speed_mps: float, h: float
) -> tuple[float, float]:
    """Metering rotor through the deadband; wheels follow it, leak back, and stop at the stops."""
    orbitrol = params.orbitrol
    new_meter = orbitrol_meter_update(meter_rad, column_rad, math.radians(orbitrol.deadband_column_deg))
    bicycle_deg += (new_meter - meter_rad) / TWO_PI * orbitrol.wheel_deg_per_column_rev
    load_factor = min(1.0, abs(speed_mps) / orbitrol.leak_reference_speed_mps)
    bicycle_deg -= orbitrol.leak_per_s * load_factor * bicycle_deg * h
    stop = params.geometry.steer_stop_deg
    return new_meter, max(-stop, min(stop, bicycle_deg))


def _board_temp_update(params: WheeledParams, temp_c: float, mean_square_current_a2: float, dt_s: float) -> float:
    thermal = params.thermal
    power_w = thermal.standby_w + mean_square_current_a2 * (2.0 * thermal.mosfet_rds_on_ohm + params.sensors.shunt_ohm)
    tau_s = thermal.thermal_resistance_k_per_w * thermal.heat_capacity_j_per_k
    steady_c = thermal.ambient_c + power_w * thermal.thermal_resistance_k_per_w
    return steady_c + (temp_c - steady_c) * math.exp(-dt_s / tau_s)


def _lateral_slip_update(params: WheeledParams, slip_mps: float, dt_s: float, rng: np.random.Generator) -> float:
    """Ornstein-Uhlenbeck lateral slip disturbance (exact discretisation)."""
    noise = params.noise
    if noise.lateral_slip_mps == 0.0:
        return 0.0
    decay = math.exp(-dt_s / noise.lateral_slip_time_constant_s)
    return slip_mps * decay + noise.lateral_slip_mps * math.sqrt(1.0 - decay * decay) * float(rng.standard_normal())


def step(
    params: WheeledParams, state: WheeledState, inputs: WheeledInputs, dt_s: float, rng: np.random.Generator
) -> WheeledState:
    """Advance the whole wheeled plant by dt_s (any step; internal sub-steps <= max_substep_s)."""
    if dt_s <= 0.0:
        raise ValueError("dt_s must be positive")
    drive = params.drive
    ratio = drive.worm_ratio
    substeps = max(1, math.ceil(dt_s / drive.max_substep_s - 1e-9))
    h = dt_s / substeps

    current_a, motor_speed = state.motor_current_a, state.motor_speed_radps
    column_rad, column_speed = state.column_angle_rad, state.column_speed_radps
    hand_rad, hand_speed = state.handwheel_angle_rad, state.handwheel_speed_radps
    meter_rad, bicycle_deg = state.meter_angle_rad, state.bicycle_angle_deg
    coil_a, closed = state.clutch_coil_a, state.clutch_closed
    battery = params.battery
    square_current_sum = 0.0
    supply_v = state.supply_v

    for _ in range(substeps):
        supply_v = battery.emf_v - battery.internal_resistance_ohm * abs(current_a)
        was_closed = closed
        coil_a, closed = _clutch_update(drive, coil_a, closed, inputs.clutch_closed, h)
        if closed and not was_closed:
            motor_speed = _sync_on_engage(drive, params.motor, motor_speed, column_speed)
            column_speed = motor_speed / ratio

        current_a = armature_update(
            params.motor, current_a, inputs.pwm_duty, supply_v, motor_speed, h, inputs.bridge_enabled
        )
        square_current_sum += current_a * current_a
        torsion_nm = drive.torsion_bar_stiffness_nm_per_rad * (
            hand_rad - column_rad
        ) + drive.torsion_bar_damping_nms_per_rad * (hand_speed - column_speed)

        hand_drive_nm = inputs.driver_torque_nm - torsion_nm - drive.handwheel_viscous_nms_per_rad * hand_speed
        hand_speed = coulomb_velocity_update(
            hand_speed, hand_drive_nm, drive.handwheel_coulomb_nm, drive.handwheel_inertia_kgm2, h
        )
        motor_torque_nm = params.motor.torque_constant_nm_per_a * current_a
        if closed:
            motor_speed = _drive_speed_closed(params, motor_speed, motor_torque_nm, torsion_nm, bicycle_deg, h)
            column_speed = motor_speed / ratio
        else:
            motor_speed = _motor_speed_free(params.motor, motor_speed, current_a, h)
            column_speed = _column_speed_open(params, column_speed, torsion_nm, bicycle_deg, h)

        hand_rad += hand_speed * h
        column_rad += column_speed * h
        meter_rad, bicycle_deg = _orbitrol_update(params, meter_rad, column_rad, bicycle_deg, inputs.speed_mps, h)

    board_temp_c = _board_temp_update(params, state.board_temp_c, square_current_sum / substeps, dt_s)
    slip_mps = _lateral_slip_update(params, state.lateral_slip_mps, dt_s, rng)
    downhill_mps = -params.geometry.slope_slip_gain * math.sin(math.radians(inputs.roll_deg)) * abs(inputs.speed_mps)
    # The bicycle angle varies slowly next to dt: integrate the pose with its end-of-step value.
    x_m, y_m, yaw_rad = bicycle_pose_step(
        state.x_m,
        state.y_m,
        state.yaw_rad,
        inputs.speed_mps,
        bicycle_deg,
        params.geometry.wheelbase_m,
        dt_s,
        lateral_mps=slip_mps + downhill_mps,
    )
    return WheeledState(
        motor_current_a=current_a,
        motor_speed_radps=motor_speed,
        column_angle_rad=column_rad,
        column_speed_radps=column_speed,
        handwheel_angle_rad=hand_rad,
        handwheel_speed_radps=hand_speed,
        meter_angle_rad=meter_rad,
        bicycle_angle_deg=bicycle_deg,
        clutch_coil_a=coil_a,
        clutch_closed=closed,
        board_temp_c=board_temp_c,
        supply_v=supply_v,
        x_m=x_m,
        y_m=y_m,
        yaw_rad=yaw_rad,
        lateral_slip_mps=slip_mps,
        time_s=state.time_s + dt_s,
    )


# --------------------------------------------------------------------------- sensors


def _noisy(sigma: float, rng: np.random.Generator) -> float:
    return sigma * float(rng.standard_normal()) if sigma > 0.0 else 0.0


def measure(params: WheeledParams, state: WheeledState, rng: np.random.Generator) -> WheeledSensors:
    """Sample every ECU sensor channel once (noise from `rng`, ADC quantisation)."""
    sensors, noise = params.sensors, params.noise
    sensor_deg = sensors.hall_zero_deg + sensors.hall_mount_offset_deg + state.right_wheel_deg(params.geometry)
    hall_v = hall_voltage_v(sensors, sensor_deg) + _noisy(noise.hall_v, rng)
    hall_counts = adc_counts(sensors, hall_v * sensors.divider_5v_to_adc)

    torque_mv = torque_signal_mv(sensors, torsion_torque_nm(params, state)) + _noisy(noise.torque_mv, rng)
    lsb_mv = 1000.0 * sensors.adc_reference_v / ((1 << sensors.adc_bits) - 1) / sensors.divider_5v_to_adc
    torque_mv = round(torque_mv / lsb_mv) * lsb_mv

    shunt_adc_v = (abs(state.motor_current_a) + _noisy(noise.current_a, rng)) * sensors.shunt_ohm * sensors.shunt_gain
    current_counts = adc_counts(sensors, shunt_adc_v)

    ntc_counts = adc_counts(sensors, _ntc_voltage_v(sensors, state.board_temp_c) + _noisy(noise.ntc_v, rng))

    supply_counts = adc_counts(sensors, (state.supply_v + _noisy(noise.supply_v, rng)) * sensors.supply_divider)
    clutch_v_per_a = sensors.clutch_sense_ohm * sensors.clutch_sense_gain
    clutch_counts = adc_counts(sensors, state.clutch_coil_a * clutch_v_per_a)
    return WheeledSensors(
        hall_v=hall_v,
        hall_counts=hall_counts,
        torque_mv=torque_mv,
        current_counts=current_counts,
        motor_current_a=current_counts_to_a(sensors, current_counts),
        ntc_counts=ntc_counts,
        board_temp_c=ntc_counts_to_temp_c(sensors, ntc_counts),
        supply_v=_counts_to_adc_v(sensors, supply_counts) / sensors.supply_divider,
        clutch_current_a=_counts_to_adc_v(sensors, clutch_counts) / clutch_v_per_a,
    )
