"""Electro-pneumatic clutch actuation of the tracked orchard sprayer: pure plant model.

Spec docs/paper-orchard-navigation.md, "Electro-pneumatic steering":
two cylinders pull the steering-clutch cables, springs return the clutches when
the cylinders are vented; two 5/2 solenoid valves choose which cylinder acts;
proportional valves set the air flow, hence how fast the clutch is pulled; a DC
twin-cylinder pump fills a 6 L tank under a pressure switch (on below 0.2 MPa,
off above 0.55 MPa); a relief valve protects the circuit; the cylinders need more
than 0.15 MPa to pull a clutch.

Model (pressures are gauge, MPa; air is an isothermal ideal gas):

* Tank: p_abs V_tank = n R T. Pump delivery (free air, litres/min at atmospheric
  pressure) falls linearly with pressure; dp/dt = p_atm Q_fad / V_tank.
* Consumption: filling a cylinder by dx of its stroke takes the volume A S dx at
  tank pressure out of the tank: dp = -p_abs A S dx / V_tank. Vented air is lost.
* Cylinder travel x (0 = released, 1 = full pull): when pressurised it moves
  towards the spring-balanced travel x_eq(p) (0 below `break_mpa`, linear up to 1 at
  `full_pull_mpa`), filling at a rate set by the proportional valve
  (flow-limited: flow_pct / 100 / full-stroke time); when vented the spring returns
  it at a fixed rate through the valve exhaust.
* Pressure switch: hysteresis, pump on once p < switch_on, off once p > switch_off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rowpilot.protocol.messages import ValveDirection

__all__ = [
    "PneumaticParams",
    "PneumaticState",
    "ValveDirection",
    "cylinder_equilibrium_travel",
    "pressure_switch",
    "pump_free_air_lpm",
    "step_pneumatics",
    "stroke_free_air_l",
]


# ValveDirection (protocol.messages) says which cylinder the 5/2 valves
# pressurise: LEFT = left clutch pulled, the left track slows/stops and the
# vehicle turns left.


@dataclass(frozen=True)
class PneumaticParams:
    tank_volume_l: float = 6.0  # spec: 6 L tank
    switch_on_mpa: float = 0.2  # spec: pressure switch turns the pump on below 0.2 MPa
    switch_off_mpa: float = 0.55  # spec: and off above 0.55 MPa
    relief_mpa: float = 0.65  # assumed: relief valve set just above the switch-off pressure
    atmospheric_mpa: float = 0.101325  # standard atmosphere (gauge pressures are relative to it)
    pump_free_air_lpm_at_zero: float = 40.0  # assumed: typical 12 V twin-cylinder pump, free air delivery
    pump_free_air_lpm_at_switch_off: float = 25.0  # assumed: delivery falls with back pressure
    leak_free_air_lpm_at_switch_off: float = 0.05  # assumed: fittings leak, scales with gauge pressure
    cylinder_bore_mm: float = 32.0  # assumed: typical ISO 6432 / 15552 small cylinder for a cable pull
    cylinder_stroke_mm: float = 50.0  # assumed
    break_mpa: float = 0.15  # spec: the cylinders need more than 0.15 MPa to pull the clutch
    full_pull_mpa: float = 0.18  # assumed: spring preload dominates, full travel a little above break
    # fitted (docs/simulation.md, Calibration): full stroke at 100 % flow, so that the paper's
    # +-10 deg step test (15.3 % overshoot, 0.54 s peak time at 2 km/h) is reproduced; was 0.25 s assumed.
    pull_full_stroke_s: float = 0.11
    return_full_stroke_s: float = 0.15  # assumed: spring return through the 5/2 exhaust
    max_substep_s: float = 0.005  # integration sub-step

    @property
    def cylinder_volume_l(self) -> float:
        area_m2 = math.pi / 4.0 * (self.cylinder_bore_mm / 1000.0) ** 2
        return area_m2 * self.cylinder_stroke_mm / 1000.0 * 1000.0


@dataclass(frozen=True)
class PneumaticState:
    tank_mpa: float = 0.4  # gauge
    pump_on: bool = False
    left_travel: float = 0.0  # 0..1 of the cylinder stroke (= clutch travel)
    right_travel: float = 0.0
    pump_run_s: float = 0.0  # accumulated pump running time (the pump must not run continuously)


def pressure_switch(params: PneumaticParams, pump_on: bool, tank_mpa: float) -> bool:
    """Hysteresis: on below switch_on, off above switch_off, otherwise unchanged."""
    if tank_mpa < params.switch_on_mpa:
        return True
    if tank_mpa > params.switch_off_mpa:
        return False
    return pump_on


def pump_free_air_lpm(params: PneumaticParams, tank_mpa: float) -> float:
    """Free-air delivery, linear in back pressure, never negative."""
    slope = (params.pump_free_air_lpm_at_switch_off - params.pump_free_air_lpm_at_zero) / params.switch_off_mpa
    return max(0.0, params.pump_free_air_lpm_at_zero + slope * max(0.0, tank_mpa))


def cylinder_equilibrium_travel(params: PneumaticParams, pressure_mpa: float) -> float:
    """Travel where cylinder force balances the return spring; 0 at or below break_mpa."""
    if pressure_mpa <= params.break_mpa:
        return 0.0
    return min(1.0, (pressure_mpa - params.break_mpa) / (params.full_pull_mpa - params.break_mpa))


def stroke_free_air_l(params: PneumaticParams, tank_mpa: float) -> float:
    """Free air (at atmospheric pressure) one full stroke takes at the given tank pressure."""
    return params.cylinder_volume_l * (tank_mpa + params.atmospheric_mpa) / params.atmospheric_mpa


def _travel_update(
    params: PneumaticParams, travel: float, pressurised: bool, flow_pct: float, tank_mpa: float, h: float
) -> float:
    """Cylinder travel after h: flow-limited fill towards x_eq(p), spring return when vented."""
    return_rate = h / params.return_full_stroke_s
    if not pressurised:
        return max(0.0, travel - return_rate)
    target = cylinder_equilibrium_travel(params, tank_mpa)
    if travel > target:
        return max(target, travel - return_rate)  # pressure too low to hold: the spring wins
    fill_rate = max(0.0, min(100.0, flow_pct)) / 100.0 * h / params.pull_full_stroke_s
    return min(target, travel + fill_rate)


def step_pneumatics(
    params: PneumaticParams, state: PneumaticState, direction: ValveDirection, flow_pct: float, dt_s: float
) -> PneumaticState:
    """Advance tank, pump switch and both cylinders by dt_s."""
    if dt_s <= 0.0:
        raise ValueError("dt_s must be positive")
    substeps = max(1, math.ceil(dt_s / params.max_substep_s - 1e-9))
    h = dt_s / substeps
    tank, pump_on = state.tank_mpa, state.pump_on
    left, right, run_s = state.left_travel, state.right_travel, state.pump_run_s
    atm, volume_l = params.atmospheric_mpa, params.tank_volume_l
    for _ in range(substeps):
        pump_on = pressure_switch(params, pump_on, tank)
        free_air_lpm = pump_free_air_lpm(params, tank) if pump_on else 0.0
        free_air_lpm -= params.leak_free_air_lpm_at_switch_off * max(0.0, tank) / params.switch_off_mpa
        tank += atm * free_air_lpm / 60.0 * h / volume_l
        run_s += h if pump_on else 0.0

        new_left = _travel_update(params, left, direction is ValveDirection.LEFT, flow_pct, tank, h)
        new_right = _travel_update(params, right, direction is ValveDirection.RIGHT, flow_pct, tank, h)
        filled_l = params.cylinder_volume_l * (max(0.0, new_left - left) + max(0.0, new_right - right))
        tank -= (tank + atm) * filled_l / volume_l
        tank = min(tank, params.relief_mpa)  # relief valve vents any excess
        left, right = new_left, new_right
    return PneumaticState(tank_mpa=tank, pump_on=pump_on, left_travel=left, right_travel=right, pump_run_s=run_s)
