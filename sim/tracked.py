"""Tracked orchard sprayer with pneumatic clutch steering: pure plant model, no I/O.

Spec docs/paper-orchard-navigation.md, "Vehicle" and "Electro-pneumatic
steering": two tracks L = 1 m apart; pulling a steering clutch disconnects that
track from the drive shaft so it stops and the vehicle pivots about it (turn
radius of the control point R = L / 2 = 0.5 m); pulling both stops the vehicle;
travel speed 0.5..6.1 km/h.

Model:

* Drive shaft speed v_d follows the speed command with a first-order lag.
* Clutch travel x (the cylinder travel, sim.pneumatics): up to the engage point the
  clutch still grips fully; beyond it the clutch slips and that track's speed falls
  linearly to zero at full travel: f(x) = 1 - clamp((x - x_e) / (1 - x_e), 0, 1).
* Track ground speed v_i = v_d f(x_i) (1 - s_i), longitudinal slip s_i = a mean
  slip plus an Ornstein-Uhlenbeck disturbance (seeded Generator).
* Differential-drive kinematics of the control point C midway between the tracks:
  v = (v_l + v_r) / 2, yaw rate (CCW) = (v_r - v_l) / L; exact arc integration.
  With one track stopped: R = v / yaw rate = L / 2.

Heading is degrees clockwise from north (the spec's psi); the internal yaw is the
mathematical angle (rad, CCW from east). `heading_rate_degps` is d(heading)/dt
(clockwise positive); `yaw_rate_radps` is the CCW rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from rowpilot.sim.pneumatics import PneumaticParams, PneumaticState, ValveDirection, step_pneumatics
from rowpilot.sim.world import arc_pose_step, heading_deg_from_yaw_rad, yaw_rad_from_heading_deg

__all__ = [
    "KMH_PER_MPS",
    "TrackedInputs",
    "TrackedNoiseParams",
    "TrackedParams",
    "TrackedState",
    "ValveDirection",
    "clutch_speed_factor",
    "step",
]

KMH_PER_MPS = 3.6


@dataclass(frozen=True)
class TrackedNoiseParams:
    track_slip: float = 0.01  # assumed: random longitudinal slip ratio (1 sigma) per track
    track_slip_time_constant_s: float = 1.0  # assumed
    lateral_slip_mps: float = 0.005  # assumed: random sideways creep on uneven turf
    lateral_slip_time_constant_s: float = 2.0  # assumed

    @classmethod
    def none(cls) -> TrackedNoiseParams:
        return cls(track_slip=0.0, lateral_slip_mps=0.0)


@dataclass(frozen=True)
class TrackedParams:
    track_centre_distance_m: float = 1.0  # spec: track centre distance L = 1 m
    length_m: float = 1.9  # spec: length 1.9 m
    width_m: float = 1.8  # spec: overall width 1.8 m
    min_speed_mps: float = 0.5 / KMH_PER_MPS  # spec: travel speed 0.5..6.1 km/h
    max_speed_mps: float = 6.1 / KMH_PER_MPS  # spec
    drive_time_constant_s: float = 0.5  # assumed: petrol engine + manual gearbox response
    clutch_engage_point: float = 0.3  # assumed: cable and clutch free travel before the clutch slips
    track_slip_mean: float = 0.03  # assumed: typical 2..5 % longitudinal slip of rubber tracks on turf
    # assumed: downhill creep on a rolled slope, lateral velocity = gain * sin(roll) * |speed|
    slope_slip_gain: float = 0.05
    pneumatics: PneumaticParams = field(default_factory=PneumaticParams)
    noise: TrackedNoiseParams = field(default_factory=TrackedNoiseParams)

    def without_noise(self) -> TrackedParams:
        return replace(self, noise=TrackedNoiseParams.none())


@dataclass(frozen=True)
class TrackedState:
    pneumatics: PneumaticState = field(default_factory=PneumaticState)
    drive_speed_mps: float = 0.0  # drive-shaft speed expressed as track speed
    x_m: float = 0.0  # control point (midway between the tracks), east
    y_m: float = 0.0  # control point, north
    yaw_rad: float = math.pi / 2.0  # CCW from east; pi/2 = heading north
    speed_mps: float = 0.0  # control-point speed
    yaw_rate_radps: float = 0.0  # CCW positive
    left_slip: float = 0.0  # random part of the longitudinal slip ratio
    right_slip: float = 0.0
    lateral_slip_mps: float = 0.0
    time_s: float = 0.0

    @classmethod
    def initial(
        cls,
        *,
        x_m: float = 0.0,
        y_m: float = 0.0,
        heading_deg: float = 0.0,
        tank_mpa: float = 0.4,
        speed_mps: float = 0.0,
    ) -> TrackedState:
        return cls(
            pneumatics=PneumaticState(tank_mpa=tank_mpa),
            drive_speed_mps=speed_mps,
            x_m=x_m,
            y_m=y_m,
            yaw_rad=yaw_rad_from_heading_deg(heading_deg),
            speed_mps=speed_mps,
        )

    @property
    def heading_deg(self) -> float:
        return heading_deg_from_yaw_rad(self.yaw_rad)

    @property
    def heading_rate_degps(self) -> float:
        return -math.degrees(self.yaw_rate_radps)


@dataclass(frozen=True)
class TrackedInputs:
    direction: ValveDirection = ValveDirection.NONE
    flow_pct: float = 0.0  # proportional valve opening 0..100 %
    speed_cmd_mps: float = 0.0  # travel speed command, clamped to 0..6.1 km/h
    roll_deg: float = 0.0  # terrain roll, positive = right side down


def clutch_speed_factor(travel: float, engage_point: float) -> float:
    """Fraction of drive speed a track keeps at clutch travel 0..1 (slipping beyond the engage point)."""
    slip = (travel - engage_point) / (1.0 - engage_point)
    return 1.0 - max(0.0, min(1.0, slip))


def _ou_update(value: float, sigma: float, tau_s: float, dt_s: float, rng: np.random.Generator) -> float:
    """Ornstein-Uhlenbeck process, exact discretisation; identically zero when sigma is 0."""
    if sigma == 0.0:
        return 0.0
    decay = math.exp(-dt_s / tau_s)
    return value * decay + sigma * math.sqrt(1.0 - decay * decay) * float(rng.standard_normal())


def step(
    params: TrackedParams, state: TrackedState, inputs: TrackedInputs, dt_s: float, rng: np.random.Generator
) -> TrackedState:
    """Advance pneumatics, drive and pose by dt_s (internal sub-steps <= the pneumatic sub-step)."""
    if dt_s <= 0.0:
        raise ValueError("dt_s must be positive")
    noise = params.noise
    left_slip = _ou_update(state.left_slip, noise.track_slip, noise.track_slip_time_constant_s, dt_s, rng)
    right_slip = _ou_update(state.right_slip, noise.track_slip, noise.track_slip_time_constant_s, dt_s, rng)
    lateral = _ou_update(state.lateral_slip_mps, noise.lateral_slip_mps, noise.lateral_slip_time_constant_s, dt_s, rng)
    downhill = -params.slope_slip_gain * math.sin(math.radians(inputs.roll_deg)) * abs(state.speed_mps)
    left_ratio = 1.0 - max(0.0, min(0.5, params.track_slip_mean + left_slip))
    right_ratio = 1.0 - max(0.0, min(0.5, params.track_slip_mean + right_slip))
    speed_cmd = max(0.0, min(params.max_speed_mps, inputs.speed_cmd_mps))

    substeps = max(1, math.ceil(dt_s / params.pneumatics.max_substep_s - 1e-9))
    h = dt_s / substeps
    lag = math.exp(-h / params.drive_time_constant_s)
    pneu, drive = state.pneumatics, state.drive_speed_mps
    x_m, y_m, yaw = state.x_m, state.y_m, state.yaw_rad
    speed, yaw_rate = state.speed_mps, state.yaw_rate_radps
    for _ in range(substeps):
        pneu = step_pneumatics(params.pneumatics, pneu, inputs.direction, inputs.flow_pct, h)
        drive = speed_cmd + (drive - speed_cmd) * lag
        left_mps = drive * clutch_speed_factor(pneu.left_travel, params.clutch_engage_point) * left_ratio
        right_mps = drive * clutch_speed_factor(pneu.right_travel, params.clutch_engage_point) * right_ratio
        speed = 0.5 * (left_mps + right_mps)
        yaw_rate = (right_mps - left_mps) / params.track_centre_distance_m
        x_m, y_m, yaw = arc_pose_step(x_m, y_m, yaw, speed, yaw_rate, h, lateral + downhill)
    return TrackedState(
        pneumatics=pneu,
        drive_speed_mps=drive,
        x_m=x_m,
        y_m=y_m,
        yaw_rad=yaw,
        speed_mps=speed,
        yaw_rate_radps=yaw_rate,
        left_slip=left_slip,
        right_slip=right_slip,
        lateral_slip_mps=lateral,
        time_s=state.time_s + dt_s,
    )
