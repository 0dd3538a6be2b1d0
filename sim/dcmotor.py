"""12 V brushed DC motor behind an H-bridge: pure plant model, no I/O.

Spec docs/paper-wheeled-steering.md, motor table: rated speed 1050 r/min,
max torque 1.6 N·m, rated power 130 W, rated current 25 A (over 2x rated at low
speed under load or stalled), rated voltage 12 V.

Model (SI units):

    L di/dt = v - R i - Ke w                       (armature)
    J dw/dt = Kt i - b w - Tc sign(w) + T_ext      (rotor; Coulomb friction sticks at w = 0)

with Ke = Kt (SI units, power balance). `DCMotorParams.from_datasheet` derives the
constants from the rated figures (the derivation is in its docstring and in
docs/simulation.md). The electrical time constant L / R is about 1 ms, so the
armature equation is integrated exactly over each sub-step for the speed held
constant (first-order exponential update, stable for any step), and the
mechanical part is integrated semi-implicitly on sub-steps of at most
`max_substep_s`, which keeps the coupled system stable and accurate for outer
time steps up to (and beyond) 1 ms.

H-bridge (IR2104 + AP9990GH in the spec): while enabled, the terminal voltage is
duty * supply (duty -1..1; duty 0 shorts the winding through the low sides, i.e.
dynamic braking). While disabled all switches are off: the current freewheels
through the body diodes against the supply and dies out; it cannot reverse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "RPM_PER_RADPS",
    "DCMotorParams",
    "DCMotorState",
    "armature_update",
    "coulomb_velocity_update",
    "electrical_update",
    "no_load_speed_radps",
    "step_motor",
    "steady_state",
    "terminal_voltage_v",
]

RPM_PER_RADPS = 60.0 / (2.0 * math.pi)


@dataclass(frozen=True)
class DCMotorParams:
    """Brushed DC motor constants (SI). Build with `from_datasheet` / `spec_12v_130w`."""

    armature_resistance_ohm: float
    armature_inductance_h: float
    torque_constant_nm_per_a: float  # Kt; also the back-EMF constant Ke in V·s/rad
    rotor_inertia_kgm2: float
    viscous_friction_nms_per_rad: float
    coulomb_friction_nm: float
    diode_drop_v: float = 0.7  # assumed: MOSFET body diode forward drop (freewheel while disabled)
    max_substep_s: float = 2.5e-4  # <= L/R / 4: sub-step for the coupled mechanics

    @property
    def back_emf_v_per_radps(self) -> float:
        """Ke = Kt in SI units (energy conservation in the air gap)."""
        return self.torque_constant_nm_per_a

    @property
    def electrical_time_constant_s(self) -> float:
        return self.armature_inductance_h / self.armature_resistance_ohm

    @classmethod
    def from_datasheet(
        cls,
        *,
        rated_voltage_v: float,
        rated_current_a: float,
        rated_speed_rpm: float,
        rated_power_w: float,
        max_torque_nm: float,
        coulomb_share_of_loss: float,
        electrical_time_constant_s: float,
        rotor_inertia_kgm2: float,
    ) -> DCMotorParams:
        """Derive R, Kt = Ke and friction from the rated figures.

        1. Kt: the max torque is taken as the electromagnetic torque at rated current
           (the torque the current rating allows): Kt = T_max / I_rated.
        2. R: voltage balance at the rated point, V = R I + Ke w  =>
           R = (V - Kt w_rated) / I_rated.  (Stall current V / R then comes out
           at about 2.4x rated, matching the spec's "over 2x rated when stalled".)
        3. Friction: the rated output torque is P_rated / w_rated; the difference
           Kt I_rated - P_rated / w_rated is the loss torque at rated speed, split
           into a Coulomb part (share `coulomb_share_of_loss`) and a viscous part.
        4. L = R * (electrical time constant).
        """
        rated_speed_radps = rated_speed_rpm / RPM_PER_RADPS
        kt = max_torque_nm / rated_current_a
        resistance_ohm = (rated_voltage_v - kt * rated_speed_radps) / rated_current_a
        if resistance_ohm <= 0.0:
            raise ValueError("rated figures imply non-positive armature resistance")
        rated_output_torque_nm = rated_power_w / rated_speed_radps
        loss_torque_nm = kt * rated_current_a - rated_output_torque_nm
        if loss_torque_nm < 0.0:
            raise ValueError("rated figures imply negative friction")
        coulomb_nm = coulomb_share_of_loss * loss_torque_nm
        viscous = (loss_torque_nm - coulomb_nm) / rated_speed_radps
        return cls(
            armature_resistance_ohm=resistance_ohm,
            armature_inductance_h=resistance_ohm * electrical_time_constant_s,
            torque_constant_nm_per_a=kt,
            rotor_inertia_kgm2=rotor_inertia_kgm2,
            viscous_friction_nms_per_rad=viscous,
            coulomb_friction_nm=coulomb_nm,
        )

    @classmethod
    def spec_12v_130w(cls) -> DCMotorParams:
        """The spec's steering motor (docs/paper-wheeled-steering.md motor table)."""
        return cls.from_datasheet(
            rated_voltage_v=12.0,  # spec: rated voltage 12 V
            rated_current_a=25.0,  # spec: rated current 25 A
            rated_speed_rpm=1050.0,  # spec: rated speed 1050 r/min
            rated_power_w=130.0,  # spec: rated power 130 W
            max_torque_nm=1.6,  # spec: max torque 1.6 N·m
            coulomb_share_of_loss=0.4,  # assumed: brush + bearing Coulomb friction ~40 % of rated-speed losses
            electrical_time_constant_s=1.0e-3,  # assumed: ~1 ms, typical for a 100-200 W brushed motor
            rotor_inertia_kgm2=2.0e-4,  # assumed: typical 80-90 mm 130 W brushed rotor plus worm shaft
        )


@dataclass(frozen=True)
class DCMotorState:
    current_a: float = 0.0
    speed_radps: float = 0.0
    angle_rad: float = 0.0

    @property
    def speed_rpm(self) -> float:
        return self.speed_radps * RPM_PER_RADPS

    def torque_nm(self, params: DCMotorParams) -> float:
        """Electromagnetic torque Kt i."""
        return params.torque_constant_nm_per_a * self.current_a


def _sign(value: float) -> float:
    return 1.0 if value > 0.0 else (-1.0 if value < 0.0 else 0.0)


def electrical_update(
    params: DCMotorParams, current_a: float, terminal_v: float, speed_radps: float, dt_s: float
) -> float:
    """Exact solution of L di/dt = v - R i - Ke w over dt with v and w held constant.

    i(t + dt) = i_ss + (i - i_ss) exp(-dt R / L), i_ss = (v - Ke w) / R: unconditionally stable.
    """
    r = params.armature_resistance_ohm
    steady_a = (terminal_v - params.back_emf_v_per_radps * speed_radps) / r
    decay = math.exp(-dt_s * r / params.armature_inductance_h)
    return steady_a + (current_a - steady_a) * decay


def _freewheel_update(
    params: DCMotorParams, current_a: float, supply_v: float, speed_radps: float, dt_s: float
) -> float:
    """Bridge disabled: current flows back to the supply through two body diodes until it is zero."""
    if current_a == 0.0:
        return 0.0
    clamp_v = -_sign(current_a) * (supply_v + 2.0 * params.diode_drop_v)
    updated = electrical_update(params, current_a, clamp_v, speed_radps, dt_s)
    return 0.0 if updated * current_a <= 0.0 else updated


def armature_update(
    params: DCMotorParams,
    current_a: float,
    duty: float,
    supply_v: float,
    speed_radps: float,
    dt_s: float,
    bridge_enabled: bool = True,
) -> float:
    """Armature current after dt behind the H-bridge (enabled: v = duty * supply; else freewheel)."""
    if bridge_enabled:
        return electrical_update(params, current_a, terminal_voltage_v(duty, supply_v), speed_radps, dt_s)
    return _freewheel_update(params, current_a, supply_v, speed_radps, dt_s)


def coulomb_velocity_update(
    speed: float, driving_torque: float, coulomb_torque: float, inertia: float, dt_s: float
) -> float:
    """One semi-implicit step of J dw/dt = T - Tc sign(w) with sticking at w = 0.

    `driving_torque` holds everything but the Coulomb term (viscous included). A body
    at rest stays at rest while |T| <= Tc; a moving body that would cross zero in the
    step stops exactly at zero (so friction never drives motion: no limit cycles
    and no spontaneous motion from rounding).
    """
    if speed == 0.0:
        if abs(driving_torque) <= coulomb_torque:
            return 0.0
        return (driving_torque - coulomb_torque * _sign(driving_torque)) * dt_s / inertia
    updated = speed + (driving_torque - coulomb_torque * _sign(speed)) * dt_s / inertia
    return 0.0 if updated * speed < 0.0 else updated


def terminal_voltage_v(duty: float, supply_v: float) -> float:
    """H-bridge average output: duty (clamped to -1..1) times supply."""
    return max(-1.0, min(1.0, duty)) * supply_v


def step_motor(
    params: DCMotorParams,
    state: DCMotorState,
    duty: float,
    supply_v: float,
    dt_s: float,
    *,
    external_torque_nm: float = 0.0,
    resisting_torque_nm: float = 0.0,
    bridge_enabled: bool = True,
) -> DCMotorState:
    """Advance a free motor (no gear train) by dt.

    external_torque_nm: signed torque applied to the shaft (positive accelerates positive).
    resisting_torque_nm: magnitude of an extra friction-like load (>= 0) that always
    opposes motion and holds the shaft at rest while it exceeds the drive, e.g. a
    rated-load brake or a locked rotor.
    """
    if dt_s <= 0.0:
        raise ValueError("dt_s must be positive")
    if resisting_torque_nm < 0.0:
        raise ValueError("resisting_torque_nm must be >= 0")
    substeps = max(1, math.ceil(dt_s / params.max_substep_s - 1e-9))
    h = dt_s / substeps
    current_a, speed, angle = state.current_a, state.speed_radps, state.angle_rad
    coulomb_nm = params.coulomb_friction_nm + resisting_torque_nm
    for _ in range(substeps):
        current_a = armature_update(params, current_a, duty, supply_v, speed, h, bridge_enabled)
        drive_nm = (
            params.torque_constant_nm_per_a * current_a
            - params.viscous_friction_nms_per_rad * speed
            + external_torque_nm
        )
        speed = coulomb_velocity_update(speed, drive_nm, coulomb_nm, params.rotor_inertia_kgm2, h)
        angle += speed * h
    return DCMotorState(current_a=current_a, speed_radps=speed, angle_rad=angle)


def steady_state(params: DCMotorParams, voltage_v: float, load_torque_nm: float) -> tuple[float, float]:
    """Analytic (speed_radps, current_a) for a positive voltage and a resisting load.

    Solves V = R i + K w and K i = Tc + T_load + b w (moving, w > 0). Returns
    (0, V / R) when the drive cannot overcome the static load (stall).
    """
    k, r, b = params.torque_constant_nm_per_a, params.armature_resistance_ohm, params.viscous_friction_nms_per_rad
    static_nm = params.coulomb_friction_nm + load_torque_nm
    speed = (voltage_v - r * static_nm / k) / (k + r * b / k)
    if speed <= 0.0:
        return 0.0, voltage_v / r
    return speed, (static_nm + b * speed) / k


def no_load_speed_radps(params: DCMotorParams, voltage_v: float) -> float:
    """Analytic steady speed with no external load."""
    return steady_state(params, voltage_v, 0.0)[0]
