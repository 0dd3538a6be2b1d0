"""Lockstep simulator: the vehicle, its devices and the real service cores in one
process on a simulated clock, deterministic per seed, as fast as the CPU allows.

What runs (the same code the services run; only the transport is left out):

* **Plant.** Tracked: :mod:`sim.tracked` (pneumatics, clutches, tracks); wheeled:
  :mod:`sim.wheeled` behind the emulated ECU firmware :class:`sim.ecu.EcuFirmware`
  at its 1 kHz control rate (:class:`sim.ecu_runner.EcuSimulation`).
* **GNSS** at 10 Hz on the UTC grid, delivered ``latency_s`` (15 ms) after the
  epoch it measures, with the error model of :class:`sim.gnss_emulator.GnssEmulator`
  (:class:`GnssErrorModel`: the same Gauss-Markov position error, the same
  dual-antenna heading noise, drawn in the same order from the same kind of
  generator). The NMEA text is bypassed for speed, so the values are free of the
  sentences' quantisation (1.9e-10 deg of latitude, 0.001 kn of speed); the gnss
  service's receipt stamp is the delivery time, so the navigator sees a fix
  ``age_s`` = 0 whose position is 15 ms old, as on the vehicle.
* **Compass** at 20 Hz with the PNI TCM's noise and 0.1 deg resolution
  (:class:`CompassModel`, the draws of :meth:`sim.compass_emulator.TcmEmulator.data_frame`).
* **Navigator**: :class:`services.navigator.core.NavigatorNode`, the object the
  navigator service drives: heading from the dual-antenna gnss/heading when fresh
  (0.3 s, quality > 0) else the compass, the antenna moved to the control point
  with the lever arm and the compass's roll and pitch, the resume on the first
  usable pose, the RTK float grace; ``measured_east/north`` = the antenna (the
  paper's lateral error D), and :meth:`Navigator.record_truth` with the true
  control point at every fix.
* **Supervisor**: :class:`services.supervisor.core.Supervisor` fed every stream
  as the supervisor service feeds it, its timer at 50 Hz (the mode rate), every
  required service alive; an :class:`Operator` asks for auto (and again after a
  trip), so a run engages, trips and re-engages by the shipped rules. Studies
  that must steer whatever the rules say use a :class:`StandingGrant` instead
  (``LockstepSettings.supervisor`` False).
* **Steering**: :class:`services.steering.core.TrackedSteering` (request per fix,
  PID per compass sample, steer/command at 50 Hz) or
  :class:`~services.steering.core.WheeledSteeringNode` (the actuator monitor on
  the ECU's 50 Hz status, a latched fault -> manual), as the steering service.
* **Actuator path**: the bridges' :class:`protocol.steering_gate.SteeringGate`
  (grant age, latch, fresh commands, the local torque trip) and their frames:
  tracked, at the serial bridge's 50 Hz tick :func:`~protocol.steering_gate.serial_message`
  -> an RS232 frame -> the emulated ATmega128
  (:class:`sim.tracked_controller.TrackedControllerEmulator`), which applies it at its
  20 Hz loop and reports at 50 Hz (-> steer/status); wheeled, the CAN bridge's
  50 Hz tick -> :func:`~protocol.steering_gate.can_frame_data` (0x005) -> the ECU
  firmware, whose 0x006 goes through the bridge's receive path.

Shortcuts, each exact for what is simulated: the serial frames the bridge sends
between two loop ticks of the tracked controller are coalesced into the last one
(the controller's loop only ever uses the latest frame; a change of mode is
delivered at once); the tracked plant is advanced only when something reads it or
changes its input (GNSS epoch, compass sample, controller loop), with
:func:`sim.tracked.step` sub-stepping at the pneumatics' 5 ms. The bus hop
(0.5 ms measured) is taken as zero. ``tests/test_decisions.py`` drives one
scenario here and through the real processes and compares the decisions.

Event times are integer microseconds (no drift, no float ties); at equal times the
sources run in a fixed order. Every random stream is spawned from the seed
(:class:`numpy.random.SeedSequence`): same seed, same run, bit for bit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from rowpilot.protocol import steering_serial as rs
from rowpilot.protocol.angles import wrap_deg
from rowpilot.protocol.errors import CanCodecError
from rowpilot.protocol.grant import GRANT_KEY_BYTES, CommandSigner, GrantSigner, StandInSupervisor
from rowpilot.protocol.messages import (
    CompassAttitude,
    GgaFixQuality,
    GnssFix,
    GnssHeading,
    Mode,
    NavEvent,
    SteerRequest,
    SteerStatus,
    SupervisorMode,
    ValveDirection,
    VehicleKind,
)
from rowpilot.protocol.steering_can import HOST_TO_ECU_ID, EcuMode, HostCommand, decode_ecu_status, encode_host_command
from rowpilot.protocol.steering_gate import (
    GateParams,
    SteeringGate,
    can_frame_data,
    serial_message,
    steer_status_from_controller,
    steer_status_from_ecu,
)
from rowpilot.services.navigator.controllers import VehicleModel, make_controller
from rowpilot.services.navigator.core import Navigator, NavigatorNode, NavigatorParams, RowStats
from rowpilot.services.navigator.paths import Path, SegmentKind
from rowpilot.services.navigator.plans import FieldPlan, PlanParams, Side, plan_field
from rowpilot.services.runtime.config import VehicleConfig, default_vehicle_config, replace_section
from rowpilot.services.steering.core import (
    ActuatorMonitor,
    TrackedSteering,
    WheeledSteering,
    WheeledSteeringNode,
    heading_pid_params_from_config,
    monitor_params_from_config,
    tracked_params_from_config,
    wheeled_params_from_config,
)
from rowpilot.services.supervisor.core import LastRun, Outputs, Supervisor, SupervisorParams
from rowpilot.sim import tracked, wheeled
from rowpilot.sim.assembly import SimSettings, antenna_position
from rowpilot.sim.compass_emulator import TcmEmulatorParams
from rowpilot.sim.ecu import EcuFirmware, EcuParams
from rowpilot.sim.ecu_runner import EcuSimulation, WheeledEcuPlant, ecu_params_for
from rowpilot.sim.gnss_emulator import GnssEmulatorParams
from rowpilot.sim.tracked_controller import TrackedControllerEmulator, TrackedControllerParams
from rowpilot.sim.world import Terrain

__all__ = [
    "CompassModel",
    "GnssErrorModel",
    "GnssMeasurement",
    "HeadingStep",
    "StepSummary",
    "LockstepSettings",
    "RowResult",
    "RunResult",
    "Trace",
    "TurnResult",
    "WheelStep",
    "field_plan",
    "heading_step_summary",
    "wheel_step_summary",
    "orchard_plan",
    "run_lockstep",
    "tracked_heading_step",
    "wheeled_angle_step",
]

US_PER_S = 1_000_000
RTK_FIXED_RMS_M = (0.008, 0.015)  # spec (CHC N71J): 8 mm + 1 ppm horizontal, 15 mm + 1 ppm vertical
HEADING_MAX_AGE_S = 0.3  # services/navigator/main.py: a dual-antenna heading is fresh for 3 periods
ATTITUDE_MAX_AGE_S = 0.25  # services/navigator/main.py: 5 compass periods
# The emulated ATmega runs its loop when ``now >= last + loop_period``; on the lockstep's
# exact 50 ms grid a float sum can land a hair above the next tick. 1 ns short keeps it due.
_LOOP_PERIOD_EPSILON_S = 1e-9


# -- plans -----------------------------------------------------------------------------------


def orchard_plan(rows: int = 3, row_length_m: float = 70.0, row_spacing_m: float = 5.0,
                 headland_offset_m: float = 2.0) -> FieldPlan:
    """The paper's test plan: ``rows`` consecutive rows 5 m apart, 70 m long, north
    from the origin, the next rows to the east, pivot turns 2 m into the headland
    (3 rows: 228 m)."""
    return plan_field(PlanParams(a_east_m=0.0, a_north_m=0.0, b_east_m=0.0, b_north_m=row_length_m,
                                 row_spacing_m=row_spacing_m, row_count=rows, side=Side.RIGHT,
                                 vehicle_kind=VehicleKind.TRACKED, headland_width_m=8.0,
                                 headland_offset_m=headland_offset_m))


def field_plan(passes: int = 4, length_m: float = 100.0, spacing_m: float = 10.0,
               min_turn_radius_m: float = 4.5) -> FieldPlan:
    """A wheeled multi-pass field plan: passes north/south, U-turns in a 12 m headland."""
    return plan_field(PlanParams(a_east_m=0.0, a_north_m=0.0, b_east_m=0.0, b_north_m=length_m,
                                 row_spacing_m=spacing_m, row_count=passes, side=Side.RIGHT,
                                 vehicle_kind=VehicleKind.WHEELED, headland_width_m=12.0,
                                 min_turn_radius_m=min_turn_radius_m))


# -- sensor error models ------------------------------------------------------------------------


@dataclass(frozen=True)
class GnssMeasurement:
    """One epoch as the gnss service would publish it (local frame, antenna)."""

    east_m: float
    north_m: float
    heading_deg: float  # dual-antenna (HDT)
    speed_mps: float
    quality: int


class GnssErrorModel:
    """The RTK-fixed error process of :class:`sim.gnss_emulator.GnssEmulator`, without NMEA.

    Per axis a first-order Gauss-Markov process whose stationary RMS is the spec's
    (horizontal 8 mm + 1 ppm split over east and north, vertical 15 mm + 1 ppm),
    correlation ``correlation_s``, discretised exactly; then the dual-antenna
    heading noise. The draws (``standard_normal(3)``, then ``normal(0, sigma_h)``)
    are the emulator's, in its order, so the same generator gives the same errors
    (``tests/test_lockstep.py`` checks it against the emulator's NMEA).
    """

    def __init__(self, params: GnssEmulatorParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng
        self._err = np.zeros(3)
        self._last_t: float | None = None
        ppm_m = params.baseline_to_base_km * 1e3 * 1e-6
        h, v = RTK_FIXED_RMS_M[0] + ppm_m, RTK_FIXED_RMS_M[1] + ppm_m
        self._sigma = np.array([h / math.sqrt(2.0), h / math.sqrt(2.0), v])

    def measure(self, t_s: float, east_m: float, north_m: float, heading_deg: float,
                speed_mps: float, quality: int = int(GgaFixQuality.RTK_FIXED)) -> GnssMeasurement:
        p = self.params
        if p.noise:
            dt_s = 1.0 / p.rate_hz if self._last_t is None else max(t_s - self._last_t, 1e-6)
            self._last_t = t_s
            phi = math.exp(-dt_s / p.correlation_s)
            self._err = phi * self._err + self._sigma * math.sqrt(1.0 - phi * phi) * self._rng.standard_normal(3)
            heading_deg += self._rng.normal(0.0, p.heading_noise_deg)
        return GnssMeasurement(east_m + float(self._err[0]), north_m + float(self._err[1]), heading_deg % 360.0,
                               max(speed_mps, 0.0), quality)


class CompassModel:
    """The PNI TCM's readings as :meth:`sim.compass_emulator.TcmEmulator.data_frame`
    draws them: heading, pitch, roll noise (0.3 / 0.2 / 0.5 deg RMS), 0.1 deg resolution."""

    def __init__(self, params: TcmEmulatorParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng

    def read(self, heading_deg: float, pitch_deg: float, roll_deg: float) -> tuple[float, float, float]:
        p, rng = self.params, self._rng
        heading = _quantise(heading_deg - p.declination_deg + rng.normal(0.0, p.heading_noise_deg),
                            p.resolution_deg) % 360.0
        pitch = min(max(_quantise(pitch_deg + rng.normal(0.0, p.pitch_noise_deg), p.resolution_deg), -90.0), 90.0)
        roll = min(max(_quantise(roll_deg + rng.normal(0.0, p.roll_noise_deg), p.resolution_deg), -180.0), 180.0)
        return heading, pitch, roll


def _quantise(value: float, step: float) -> float:
    return round(value / step) * step if step > 0 else value


# -- settings and results ----------------------------------------------------------------------


@dataclass(frozen=True)
class LockstepSettings:
    """One run. The start pose is relative to the first row: ``start_left_m`` to the
    left of its line (+ left), ``start_behind_m`` before its start, heading along it
    plus ``start_heading_deg`` (clockwise)."""

    kind: VehicleKind = VehicleKind.TRACKED
    controller: str = "rowpilot"
    speed_kmh: float = 2.0
    seed: int = 1
    noise: bool = True
    terrain_slope_deg: float = 0.0
    side_slope_deg: float = 0.0
    start_left_m: float = 0.0
    start_behind_m: float = 1.0
    start_heading_deg: float = 0.0
    # Rows' "settled" statistics leave out this much of each row (line acquisition
    # after a turn); the navigator's own statistics count every sample on the row.
    settle_m: float = 0.0
    # A headland turn is OK when it ends on the next row, the true control point
    # stayed within this of the turn's path and no deeper than the headland.
    turn_corridor_m: float = 0.5
    max_time_s: float = 0.0  # 0: twice the plan's driving time + 60 s
    # True: the supervisor's core grants auto (engage preconditions, trips) as on the
    # vehicle; False: a standing grant (StandingGrant), for studies that must steer
    # whatever the rules say (an acquisition from outside the safe distance).
    supervisor: bool = True
    trace: bool = False

    @property
    def speed_mps(self) -> float:
        return self.speed_kmh / 3.6


@dataclass(frozen=True)
class RowResult:
    row: int
    measured: RowStats  # GNSS antenna to the row line (the paper's D), the navigator's row_stats
    truth: RowStats  # true control point (Navigator.record_truth), the navigator's truth_stats
    measured_mean_abs_m: float  # mean |xte| over the same samples
    truth_mean_abs_m: float
    settled_truth: RowStats  # truth without the first settle_m of the row


@dataclass(frozen=True)
class TurnResult:
    after_row: int
    completed: bool
    max_abs_xte_m: float  # true control point to the turn's path
    max_depth_m: float  # beyond the row ends
    ok: bool


@dataclass
class Trace:
    """Sampled at every fix: time, true control point, path distance, errors."""

    t_s: list[float] = field(default_factory=list)
    east_m: list[float] = field(default_factory=list)
    north_m: list[float] = field(default_factory=list)
    s_m: list[float] = field(default_factory=list)
    true_xte_m: list[float] = field(default_factory=list)
    measured_xte_m: list[float] = field(default_factory=list)
    on_row: list[bool] = field(default_factory=list)


@dataclass(frozen=True)
class RunResult:
    settings: LockstepSettings
    completed: bool  # the navigator reported mission complete
    sim_time_s: float
    wall_time_s: float
    cpu_time_s: float  # this process's CPU time: the speed on one core, whatever else runs
    rows: tuple[RowResult, ...]
    turns: tuple[TurnResult, ...]
    path_length_m: float
    trace: Trace | None = None
    valve_switches: int = 0  # tracked: changes of the 5/2 valves' state
    pump_duty: float = 0.0  # tracked: share of the time the air pump ran
    decisions: tuple["DecisionRecord", ...] = ()  # engagements, trips, nav events, in order

    @property
    def speedup(self) -> float:
        """Simulated seconds per second of CPU time (x real time on one core)."""
        return self.sim_time_s / self.cpu_time_s if self.cpu_time_s > 0.0 else math.inf

    @property
    def trips(self) -> tuple["DecisionRecord", ...]:
        """The supervisor's drops to manual before the mission completed."""
        out = []
        for d in self.decisions:
            if d.source == "navigator" and d.what == "mission_complete":
                break
            if d.source == "supervisor" and d.what == "manual":
                out.append(d)
        return tuple(out)

    @property
    def turns_ok(self) -> bool:
        return all(t.ok for t in self.turns)

    def true_max_abs_xte_m(self) -> float:
        return max((r.truth.max_abs_m for r in self.rows), default=math.nan)

    def true_mean_abs_xte_m(self) -> float:
        return _weighted([(r.truth.count, r.truth_mean_abs_m) for r in self.rows])

    def measured_max_abs_xte_m(self) -> float:
        return max((r.measured.max_abs_m for r in self.rows), default=math.nan)

    def measured_mean_abs_xte_m(self) -> float:
        return _weighted([(r.measured.count, r.measured_mean_abs_m) for r in self.rows])


def _weighted(pairs: list[tuple[int, float]]) -> float:
    count = sum(n for n, _ in pairs)
    return sum(n * v for n, v in pairs if n) / count if count else math.nan


# -- the event clock --------------------------------------------------------------------------


class _Schedule:
    """Periodic sources on integer microseconds; at equal times, lower ``order`` first."""

    def __init__(self) -> None:
        self._sources: list[list] = []

    def every(self, period_s: float, phase_s: float, order: int, handler: Callable[[float], None]) -> None:
        self._sources.append([round(phase_s * US_PER_S), order, round(period_s * US_PER_S), handler])

    def run_until(self, stop: Callable[[], bool], end_s: float) -> float:
        end_us = round(end_s * US_PER_S)
        sources = self._sources
        t_us = 0
        while not stop():
            src = min(sources)
            t_us = src[0]
            if t_us > end_us:
                break
            src[0] = t_us + src[2]
            src[3](t_us / US_PER_S)
        return t_us / US_PER_S


def _phases(seed: int, periods_s: list[float]) -> list[float]:
    """Deterministic per-seed phases of the free-running loops (whole microseconds)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    return [math.floor(rng.uniform(0.0, p) * US_PER_S) / US_PER_S for p in periods_s]


# -- vehicles ---------------------------------------------------------------------------------


class _Rig:
    """What both vehicles share: seeds, terrain, GNSS, compass, and the pose helpers."""

    def __init__(self, settings: LockstepSettings, cfg: VehicleConfig, start: tuple[float, float, float]) -> None:
        self.settings = settings
        self.cfg = cfg
        seeds = np.random.SeedSequence(settings.seed).spawn(6)
        # The vehicle's grant key and the bridge's challenges, from the seed (deterministic runs).
        security = np.random.default_rng(seeds[5])
        self.grant_key = security.bytes(GRANT_KEY_BYTES)
        self.signer = GrantSigner(self.grant_key, cfg.id)
        self._nonce_rng = security
        self.plant_rng = np.random.default_rng(seeds[0])
        slope = settings.terrain_slope_deg
        self.terrain = (Terrain.random(np.random.default_rng(seeds[2]), slope_amplitude_deg=slope,
                                       side_slope_deg=settings.side_slope_deg)
                        if slope > 0.0 or settings.side_slope_deg != 0.0 else None)
        self.gnss = GnssErrorModel(GnssEmulatorParams(noise=settings.noise), np.random.default_rng(seeds[3]))
        compass = TcmEmulatorParams() if settings.noise else TcmEmulatorParams(
            heading_noise_deg=0.0, pitch_noise_deg=0.0, roll_noise_deg=0.0)
        self.compass = CompassModel(compass, np.random.default_rng(seeds[4]))
        a = cfg.antenna
        self.sim_settings = SimSettings(kind=cfg.kind, antenna_height_m=a.height_m, antenna_forward_m=a.forward_m,
                                        antenna_left_m=a.left_m)
        self.start = start

    def gate(self, params: GateParams) -> SteeringGate:
        """A bridge's gate with this vehicle's key, challenges from the run's seed."""
        return SteeringGate(params, self.grant_key, self.cfg.id,
                            lambda: int(self._nonce_rng.integers(0, 2**63 - 1)))

    def attitude(self, x_m: float, y_m: float, heading_deg: float) -> tuple[float, float]:
        """(roll, pitch) of the chassis; (0, 0) on flat ground."""
        if self.terrain is None:
            return 0.0, 0.0
        return self.terrain.terrain_attitude(x_m, y_m, heading_deg)

    def antenna(self, x_m: float, y_m: float, heading_deg: float) -> tuple[float, float]:
        roll, pitch = self.attitude(x_m, y_m, heading_deg)
        e, n, _ = antenna_position(x_m, y_m, heading_deg, roll, pitch, self.sim_settings)
        return e, n


class _Tracked:
    """The sprayer: plant, emulated ATmega128, steering core, serial bridge's gate."""

    kind = VehicleKind.TRACKED

    def __init__(self, rig: _Rig, params: tracked.TrackedParams | None = None) -> None:
        self.rig = rig
        s = rig.settings
        base = params if params is not None else tracked.TrackedParams()
        self.params = base if s.noise else base.without_noise()
        # Quiescent actuation (both valves off, both clutches home) is integrated in one
        # sub-step per call: with the cylinders at rest every 5 ms sub-step would be the
        # same (track speeds constant, the drive lag and the arc exact for any step; the
        # tank moves < 1 kPa in 50 ms), so only the cost changes.
        pneu = self.params.pneumatics
        self._quiet_params = replace(self.params, pneumatics=replace(pneu, max_substep_s=1.0))
        x, y, heading = rig.start
        self.state = tracked.TrackedState.initial(x_m=x, y_m=y, heading_deg=heading, speed_mps=s.speed_mps)
        self.inputs = tracked.TrackedInputs(ValveDirection.NONE, 0.0, s.speed_mps, 0.0)
        self.t_s = 0.0
        period = TrackedControllerParams().loop_period_s
        self.controller = TrackedControllerEmulator(
            TrackedControllerParams(loop_period_s=period - _LOOP_PERIOD_EPSILON_S))
        self.loop_period_s = period
        self.steering = TrackedSteering(tracked_params_from_config(rig.cfg))
        self.gate = rig.gate(GateParams(VehicleKind.TRACKED, rig.cfg.serial_steering.command_timeout_s))
        self.command_signer = CommandSigner(rig.signer)  # the steering service's
        self._framer = rs.SerialFramer()
        self._pending: tuple[rs.SteerSetpoint | rs.ValveCommand, float] | None = None
        self._delivered_mode: rs.ControllerMode | None = None
        self._seq = 0
        self.own_compass: CompassModel | None = None
        self.valve_switches = 0  # 5/2 valve changes (wear, air): the dead band's purpose
        self.on_status: Callable[[SteerStatus, float], None] | None = None  # the supervisor's steer/status
        self.last_status: SteerStatus | None = None

    # plant
    def advance(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 1e-12:
            return
        if self.rig.terrain is not None:
            st = self.state
            roll, _ = self.rig.attitude(st.x_m, st.y_m, st.heading_deg)
            self.inputs = replace(self.inputs, roll_deg=roll)
        pneu = self.state.pneumatics
        quiet = (self.inputs.direction is ValveDirection.NONE and pneu.left_travel == 0.0
                 and pneu.right_travel == 0.0)
        self.state = tracked.step(self._quiet_params if quiet else self.params, self.state, self.inputs, dt,
                                  self.rig.plant_rng)
        self.t_s = t_s

    def pose(self) -> tuple[float, float, float, float]:
        st = self.state
        return st.x_m, st.y_m, st.heading_deg, st.speed_mps

    # steering service (services/steering/main.py _run_tracked)
    def on_request(self, request: SteerRequest, now: float) -> None:
        self.steering.on_request(request, now)

    def on_compass(self, heading_deg: float, now: float) -> None:
        self.steering.on_heading(heading_deg, now)

    def steering_tick(self, now: float) -> None:
        self.gate.on_command(self.command_signer.sign(self.steering.command(now)), now)

    # serial bridge: 50 Hz, what the gate decides (docs/bridges.md)
    def bridge_tick(self, now: float) -> None:
        msg = serial_message(self.gate.decide(now))
        self._pending = (msg, now)
        if msg.mode is not self._delivered_mode:
            self._deliver()

    def send(self, msg: rs.SteerSetpoint | rs.ValveCommand, now: float) -> None:
        """A host frame straight to the controller (the paper's arrangement: the
        navigation computer sends the desired heading, the ATmega closes the PID)."""
        self._pending = (msg, now)
        self._deliver()

    def _deliver(self) -> None:
        if self._pending is None:
            return
        msg, sent = self._pending
        self._pending = None
        self._seq = (self._seq + 1) % 256
        self.controller.receive(rs.encode_frame(msg, self._seq), sent, self.state.heading_deg)
        self._delivered_mode = msg.mode

    # the ATmega's 20 Hz loop
    def controller_tick(self, now: float) -> None:
        self._deliver()
        self.advance(now)
        # The ATmega reads its own compass; only its own heading PID (SteerSetpoint) uses it.
        heading = self.state.heading_deg
        if self.own_compass is not None:
            heading = self.own_compass.read(heading, 0.0, 0.0)[0]
        drive = self.controller.control(now, heading, self.state.pneumatics.tank_mpa)
        if drive.direction is not self.inputs.direction:
            self.valve_switches += 1
        self.inputs = replace(self.inputs, direction=drive.direction, flow_pct=drive.flow_pct)

    # the controller's 50 Hz status frame -> the bridge's steer/status
    def status_tick(self, now: float) -> None:
        self.advance(now)
        pneu = self.state.pneumatics
        data = self.controller.status_due(now, self.state.heading_deg, pneu.tank_mpa, pneu.pump_on,
                                          pneu.left_travel, pneu.right_travel)
        if not data:
            return
        for frame in self._framer.feed(data):
            if isinstance(frame.message, rs.ControllerStatus):
                status = steer_status_from_controller(frame.message, now, nonce=self.gate.challenge(now))
                self.last_status = status
                self.command_signer.saw(status)
                if self.on_status is not None:
                    self.on_status(status, now)

    def schedule(self, sched: _Schedule, phases: dict[str, float]) -> None:
        period = 1.0 / self.rig.cfg.steering.rate_hz
        sched.every(period, phases["steering"], 40, self.steering_tick)
        sched.every(1.0 / self.rig.cfg.serial_steering.rate_hz, phases["bridge"], 50, self.bridge_tick)
        sched.every(self.loop_period_s, phases["controller"], 60, self.controller_tick)
        sched.every(self.controller.params.status_period_s, phases["controller"], 65, self.status_tick)


class _Wheeled:
    """The tractor: steering chain behind the ECU firmware, steering core, CAN bridge's gate."""

    kind = VehicleKind.WHEELED

    def __init__(self, rig: _Rig, ecu_params: EcuParams | None = None) -> None:
        self.rig = rig
        s, cfg = rig.settings, rig.cfg
        base = wheeled.WheeledParams()
        base = replace(base, geometry=replace(base.geometry, wheelbase_m=cfg.wheeled.wheelbase_m,
                                              kingpin_track_m=cfg.wheeled.kingpin_track_m))
        self.params = base if s.noise else base.without_noise()
        x, y, heading = rig.start
        state = wheeled.WheeledState.initial(self.params, x_m=x, y_m=y, heading_deg=heading)
        self.plant = WheeledEcuPlant(self.params, rig.plant_rng, state, wheeled.WheeledInputs(speed_mps=s.speed_mps))
        self.firmware = EcuFirmware(ecu_params_for(self.params, ecu_params))
        self.ecu = EcuSimulation(self.firmware, self.plant)
        self.steering = WheeledSteeringNode(WheeledSteering(wheeled_params_from_config(cfg)),
                                            ActuatorMonitor(monitor_params_from_config(cfg.steering)))
        self.gate = rig.gate(GateParams(VehicleKind.WHEELED, cfg.can.command_timeout_s))
        self.command_signer = CommandSigner(rig.signer)  # the steering service's
        self.torque_threshold_mv = cfg.supervisor.torque_threshold_mv
        self.t_s = 0.0
        self.on_status: Callable[[SteerStatus, float], None] | None = None  # the supervisor's steer/status
        self.last_status: SteerStatus | None = None

    @property
    def faults(self) -> list[str]:
        return self.steering.faults

    def advance(self, t_s: float) -> None:
        """The plant moves only with the ECU's ticks."""

    def pose(self) -> tuple[float, float, float, float]:
        st = self.plant.state
        return st.x_m, st.y_m, st.heading_deg, self.plant.environment.speed_mps

    def on_request(self, request: SteerRequest, now: float) -> None:
        self.steering.on_request(request, now)

    def on_compass(self, heading_deg: float, now: float) -> None:
        """The wheeled steering service does not use the compass."""

    def ecu_tick(self, now: float) -> None:
        if self.rig.terrain is not None:
            st = self.plant.state
            roll, _ = self.rig.attitude(st.x_m, st.y_m, st.heading_deg)
            self.plant.environment = replace(self.plant.environment, roll_deg=roll)
        payload = self.ecu.tick(now)
        self.t_s = now
        if payload is not None:
            self._on_status(payload, now)

    # bridge-can's receive path (bridge/can_bridge.py _on_frame), then steering's and the supervisor's
    def _on_status(self, payload: bytes, now: float) -> None:
        try:
            status = decode_ecu_status(payload)
        except CanCodecError:
            return
        trip = self.gate.on_ecu_status(status, self.torque_threshold_mv)
        if trip is not None and trip.grant_dropped:
            self.ecu.receive(HOST_TO_ECU_ID, can_frame_data(self.gate.decide(now)), now)
        steer_status = steer_status_from_ecu(status, now, nonce=self.gate.challenge(now))
        self.last_status = steer_status
        self.command_signer.saw(steer_status)
        self.steering.on_status(steer_status, now)
        if self.on_status is not None:
            self.on_status(steer_status, now)

    def steering_tick(self, now: float) -> None:
        self.gate.on_command(self.command_signer.sign(self.steering.command(now)), now)

    def bridge_tick(self, now: float) -> None:
        self.ecu.receive(HOST_TO_ECU_ID, can_frame_data(self.gate.decide(now)), now)

    def schedule(self, sched: _Schedule, phases: dict[str, float]) -> None:
        sched.every(self.firmware.params.control_period_s, 0.0, 5, self.ecu_tick)
        sched.every(1.0 / self.rig.cfg.steering.rate_hz, phases["steering"], 40, self.steering_tick)
        sched.every(1.0 / self.rig.cfg.can.rate_hz, phases["bridge"], 50, self.bridge_tick)


class StandingGrant:
    """A stand-in for the supervisor where a study must steer whatever the safety
    rules say (a heading step, an acquisition from outside the safe distance): a
    signed manual ``supervisor/mode`` at the start (a bridge starts latched), then
    a signed auto grant answering the bridge's latest challenge at every tick.
    Only a stimulus: no rule is evaluated."""

    def __init__(self, ttl_s: float, signer: GrantSigner) -> None:
        self.ttl_s = ttl_s
        self._stand_in = StandInSupervisor(signer)
        self._started = False

    def mode(self, now: float, status: SteerStatus | None) -> SupervisorMode:
        """The next supervisor/mode, answering the bridge's latest ``status`` challenge."""
        if not self._started:
            self._started = True
            return self._stand_in.manual(0, now, "start")
        if status is not None:
            self._stand_in.saw(status)
        return self._stand_in.auto(1, now, self.ttl_s, "standing grant")


# -- decisions, for comparison with the real processes ----------------------------------------


@dataclass(frozen=True)
class DecisionRecord:
    """One decision of the stack, as the real processes announce it: ``source``
    "supervisor" (a mode change: ``what`` "auto" or "manual", ``code`` the first
    alarm code of a trip or the request) or "navigator" (a nav event kind, ``row``)."""

    t_s: float
    source: str
    what: str
    code: str = ""
    row: int | None = None


def supervisor_decision(t_s: float, mode: SupervisorMode) -> DecisionRecord:
    """A supervisor/mode change as a record: a trip's first alarm code, else the reason's first word."""
    reason = mode.reason
    code = reason[len("trip: "):].split(";")[0].split(":")[0].strip() if reason.startswith("trip: ") else (
        reason.split(" ")[0] if reason else "")
    return DecisionRecord(t_s, "supervisor", mode.mode.value, code)


def navigator_decision(t_s: float, event: NavEvent) -> DecisionRecord:
    return DecisionRecord(t_s, "navigator", event.kind.value, row=event.row)


class Operator:
    """Who presses engage in a lockstep run: the person in the cab (or the demo).

    Asks for auto once the run is ``engage_after_s`` old and again every
    ``retry_s`` while the supervisor is in manual (a refused request changes
    nothing); stops when the mission is complete. Subclasses script a scenario
    with :meth:`on_nav_event` (e.g. inject a GNSS fault on a row) through
    :meth:`_Run.set_gnss_quality`.
    """

    def __init__(self, engage_after_s: float = 0.5, retry_s: float = 0.5) -> None:
        self.engage_after_s = engage_after_s
        self.retry_s = retry_s
        self._next_try = engage_after_s

    def wants_engage(self, now: float) -> bool:
        if now < self._next_try:
            return False
        self._next_try = now + self.retry_s
        return True

    def on_nav_event(self, run: "_Run", event: NavEvent, now: float) -> None:
        """A scenario hook (nothing by default)."""

    def on_tick(self, run: "_Run", now: float) -> None:
        """A scenario hook at the supervisor's 50 Hz (nothing by default)."""


# -- the run ------------------------------------------------------------------------------------

SUPERVISOR_TICK_HZ = 50.0
"""The supervisor's timer in the lockstep: its mode-publication rate (the service
checks deadlines at 200 Hz and publishes at 50; here both run at 50 Hz, which
delays a silence trip by at most 15 ms and changes no decision)."""


class _Run:
    def __init__(self, plan: FieldPlan, settings: LockstepSettings, cfg: VehicleConfig,
                 ecu_params: EcuParams | None, tracked_params: tracked.TrackedParams | None,
                 operator: Operator | None = None) -> None:
        self.plan = plan
        self.path: Path = plan.path
        self.settings = settings
        first = self.path.segments[0]
        angle = first.angle_at(0.0)
        sx, sy = first.point_at(0.0)
        x = sx - settings.start_behind_m * math.cos(angle) - settings.start_left_m * math.sin(angle)
        y = sy - settings.start_behind_m * math.sin(angle) + settings.start_left_m * math.cos(angle)
        heading = (90.0 - math.degrees(angle) + settings.start_heading_deg) % 360.0
        self.rig = _Rig(settings, cfg, (x, y, heading))
        self.vehicle = (_Tracked(self.rig, tracked_params) if cfg.kind is VehicleKind.TRACKED
                        else _Wheeled(self.rig, ecu_params))
        controller = make_controller(settings.controller, cfg.kind, VehicleModel.from_config(cfg))
        # The navigator service's core, fed as services/navigator/main.py feeds it.
        self.nav = Navigator(NavigatorParams.from_config(cfg),
                             controller, cfg.kind)
        self.node = NavigatorNode(self.nav, self.path, f"lockstep-{settings.seed}", cfg.antenna)
        self.decisions: list[DecisionRecord] = []
        self.operator = operator if operator is not None else Operator()
        self._gnss_quality = int(GgaFixQuality.RTK_FIXED)
        self._gnss: tuple[GnssMeasurement, float] | None = None
        self._abs_truth: dict[int, float] = {}
        self._abs_measured: dict[int, float] = {}
        self._settled: dict[int, RowStats] = {}
        self._turns: list[dict] = []
        self.trace = Trace() if settings.trace else None
        p = plan.params
        self._row_axis = (p.a_east_m, p.a_north_m, p.b_east_m - p.a_east_m, p.b_north_m - p.a_north_m)
        self._nav_events(self.node.start(0.0), 0.0)
        # The supervisor's core, or a standing grant (settings.supervisor False).
        self.supervisor: Supervisor | None = None
        self.standing: StandingGrant | None = None
        if settings.supervisor:
            params = SupervisorParams.from_config(cfg)
            self.supervisor = Supervisor(params, 0.0, self.rig.signer)
            self._supervise(self.supervisor.start(0.0, LastRun.NONE), 0.0)
            for name in params.required_services:  # every process is up (health/<name> tokens)
                self._supervise(self.supervisor.on_liveliness(name, True, 0.0), 0.0)
            self.vehicle.on_status = self._on_steer_status
        else:
            self.standing = StandingGrant(cfg.supervisor.grant_ttl_s, self.rig.signer)

    # scenario controls
    def set_gnss_quality(self, quality: int) -> None:
        """What ``sim/control`` ``gnss_quality`` does to the emulated receiver."""
        self._gnss_quality = int(quality)

    # the supervisor (services/supervisor/main.py: every input, a timer, the engage query)
    def _supervise(self, out: Outputs, now: float) -> None:
        if out.mode_changed:
            self.decisions.append(supervisor_decision(now, out.mode))
            self.vehicle.gate.on_mode(out.mode, now)

    def _on_steer_status(self, status: SteerStatus, now: float) -> None:
        assert self.supervisor is not None
        self._supervise(self.supervisor.on_steer_status(status, now), now)

    def supervisor_tick(self, now: float) -> None:
        self.operator.on_tick(self, now)
        if self.standing is not None:
            self.vehicle.gate.on_mode(self.standing.mode(now, self.vehicle.last_status), now)
            return
        sup = self.supervisor
        assert sup is not None
        out = sup.tick(now)
        self._supervise(out, now)
        if not out.mode_changed:
            self.vehicle.gate.on_mode(out.mode, now)  # the 50 Hz refresh of the grant
        if sup.mode is Mode.MANUAL and not self.nav.done and self.operator.wants_engage(now):
            self._supervise(sup.request(Mode.AUTO, now, "lockstep operator"), now)

    def _nav_events(self, events, now: float) -> None:
        for event in events if isinstance(events, list) else [events]:
            self.decisions.append(navigator_decision(now, event))
            self.operator.on_nav_event(self, event, now)

    # sources
    def gnss_epoch(self, t_s: float) -> None:
        v = self.vehicle
        v.advance(t_s)
        x, y, heading, speed = v.pose()
        e, n = self.rig.antenna(x, y, heading)
        self._gnss = (self.rig.gnss.measure(t_s, e, n, heading, abs(speed), self._gnss_quality), t_s)

    def gnss_deliver(self, now: float) -> None:
        """The gnss service's gnss/fix and gnss/heading (NMEA bypassed, see the module docstring)."""
        if self._gnss is None:
            return
        meas, _epoch = self._gnss
        self._gnss = None
        fix = GnssFix(stamp=now, lat_deg=0.0, lon_deg=0.0, alt_m=0.0, quality=meas.quality, sats=12,
                      east_m=meas.east_m, north_m=meas.north_m, speed_mps=meas.speed_mps)
        heading = GnssHeading(stamp=now, heading_deg=meas.heading_deg, quality=meas.quality)
        sup = self.supervisor
        if sup is not None:
            self._supervise(sup.on_fix(fix, now), now)
            self._supervise(sup.on_heading(heading, now), now)
        self.node.on_heading(heading, now)
        out = self.node.on_fix(fix, now, now)
        if out.steer_request is not None:
            self.vehicle.on_request(out.steer_request, now)
        if out.events:
            self._nav_events(out.events, now)
        if sup is not None:
            self._supervise(sup.on_nav_state(out.state, now), now)
            if out.steer_request is not None:
                self._supervise(sup.on_steer_request(now), now)
        self._record_truth(now, meas)

    def compass_sample(self, now: float) -> None:
        v = self.vehicle
        v.advance(now)
        x, y, heading, _ = v.pose()
        roll, pitch = self.rig.attitude(x, y, heading)
        reading = self.rig.compass.read(heading, pitch, roll)
        attitude = CompassAttitude(stamp=now, heading_deg=reading[0], pitch_deg=reading[1], roll_deg=reading[2])
        self.node.on_attitude(attitude, now)
        if self.supervisor is not None:
            self._supervise(self.supervisor.on_attitude(attitude, now), now)
        v.on_compass(reading[0], now)

    def _record_truth(self, now: float, fix: GnssMeasurement) -> None:
        v = self.vehicle
        v.advance(now)
        x, y, _, _ = v.pose()
        index = self.nav.segment_index
        seg = self.path.segments[index]
        self.nav.record_truth(x, y)
        proj = self.path.project_on(index, x, y)
        measured = self.path.project_on(index, fix.east_m, fix.north_m)
        on_row = seg.kind is SegmentKind.ROW and seg.row is not None
        if on_row and measured.on_segment:  # as Navigator._accumulate counts its samples
            self._abs_measured[seg.row] = self._abs_measured.get(seg.row, 0.0) + abs(measured.xte_m)
        if on_row and proj.on_segment:
            self._abs_truth[seg.row] = self._abs_truth.get(seg.row, 0.0) + abs(proj.xte_m)
            if proj.local_s_m >= self.settings.settle_m:
                self._settled[seg.row] = self._settled.get(seg.row, RowStats()).add(proj.xte_m)
        elif not on_row and not self.nav.done:
            self._turn_sample(index, x, y, abs(proj.xte_m))
        if self.trace is not None:
            tr = self.trace
            tr.t_s.append(now)
            tr.east_m.append(x)
            tr.north_m.append(y)
            tr.s_m.append(proj.s_m)
            tr.true_xte_m.append(proj.xte_m)
            tr.measured_xte_m.append(measured.xte_m)
            tr.on_row.append(on_row)

    def _turn_sample(self, index: int, x: float, y: float, abs_xte_m: float) -> None:
        previous_row = next((s.row for s in reversed(self.path.segments[:index]) if s.row is not None), None)
        if previous_row is None:
            return
        if not self._turns or self._turns[-1]["after_row"] != previous_row:
            self._turns.append({"after_row": previous_row, "xte": 0.0, "depth": 0.0})
        turn = self._turns[-1]
        ax, ay, ux, uy = self._row_axis
        length = math.hypot(ux, uy)
        along = ((x - ax) * ux + (y - ay) * uy) / length
        turn["xte"] = max(turn["xte"], abs_xte_m)
        turn["depth"] = max(turn["depth"], along - length, -along)

    def run(self) -> RunResult:
        s = self.settings
        cfg = self.rig.cfg
        gp = self.rig.gnss.params
        sched = _Schedule()
        gnss_period = 1.0 / gp.rate_hz
        compass_period = 1.0 / cfg.compass.rate_hz
        steer_period = 1.0 / cfg.steering.rate_hz
        names = ["compass", "steering", "bridge", "controller", "supervisor"]
        phases = dict(zip(names, _phases(s.seed, [compass_period, steer_period, steer_period, 0.05,
                                                  1.0 / SUPERVISOR_TICK_HZ])))
        sched.every(gnss_period, 0.0, 10, self.gnss_epoch)
        sched.every(gnss_period, gp.latency_s, 20, self.gnss_deliver)
        sched.every(compass_period, phases["compass"], 30, self.compass_sample)
        sched.every(1.0 / SUPERVISOR_TICK_HZ, phases["supervisor"], 35, self.supervisor_tick)
        self.vehicle.schedule(sched, phases)
        drive_s = self.path.length_m / max(s.speed_mps, 0.05)
        end_s = s.max_time_s if s.max_time_s > 0.0 else 2.0 * drive_s + 60.0
        wall0, cpu0 = time.perf_counter(), time.process_time()
        sim_s = sched.run_until(lambda: self.nav.done, end_s)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        switches, duty = 0, 0.0
        if isinstance(self.vehicle, _Tracked):
            switches = self.vehicle.valve_switches
            duty = self.vehicle.state.pneumatics.pump_run_s / max(sim_s, 1e-9)
        return RunResult(settings=s, completed=self.nav.done, sim_time_s=sim_s, wall_time_s=wall, cpu_time_s=cpu,
                         rows=self._rows(), turns=self._turn_results(), path_length_m=self.path.length_m,
                         trace=self.trace, valve_switches=switches, pump_duty=duty,
                         decisions=tuple(self.decisions))

    def _rows(self) -> tuple[RowResult, ...]:
        truth, measured = self.nav.truth_stats, self.nav.row_stats
        rows = sorted(set(truth) | set(measured))
        out = []
        for r in rows:
            m, t = measured.get(r, RowStats()), truth.get(r, RowStats())
            out.append(RowResult(row=r, measured=m, truth=t,
                                 measured_mean_abs_m=self._abs_measured.get(r, 0.0) / m.count if m.count else math.nan,
                                 truth_mean_abs_m=self._abs_truth.get(r, 0.0) / t.count if t.count else math.nan,
                                 settled_truth=self._settled.get(r, RowStats())))
        return tuple(out)

    def _turn_results(self) -> tuple[TurnResult, ...]:
        rows_in_plan = sorted({seg.row for seg in self.path.segments if seg.row is not None})
        reached = set(self.nav.truth_stats)
        out = []
        headland = self.plan.params.headland_width_m
        corridor = self.settings.turn_corridor_m
        by_row = {t["after_row"]: t for t in self._turns}
        for row, nxt in zip(rows_in_plan, rows_in_plan[1:]):
            t = by_row.get(row, {"xte": math.nan, "depth": math.nan})
            completed = nxt in reached
            ok = completed and t["xte"] <= corridor and t["depth"] <= headland
            out.append(TurnResult(after_row=row, completed=completed, max_abs_xte_m=t["xte"],
                                  max_depth_m=t["depth"], ok=ok))
        return tuple(out)


def default_config(kind: VehicleKind) -> VehicleConfig:
    """The defaults every service would run with (deploy/ has no lockstep vehicle)."""
    return default_vehicle_config("lockstep", kind)


def run_lockstep(plan: FieldPlan, settings: LockstepSettings, cfg: VehicleConfig | None = None,
                 ecu_params: EcuParams | None = None, tracked_params: tracked.TrackedParams | None = None,
                 operator: Operator | None = None) -> RunResult:
    """Drive ``plan`` once; see the module docstring for what runs. ``cfg``: the
    vehicle config every service would load (default: the defaults); ``ecu_params``
    / ``tracked_params``: plant and firmware variants (calibration studies);
    ``operator``: who engages, and the scenario's faults (default :class:`Operator`)."""
    cfg = cfg if cfg is not None else default_config(settings.kind)
    if cfg.kind is not settings.kind:
        cfg = replace_section(cfg, kind=settings.kind)
    if plan.params.vehicle_kind is not settings.kind:
        raise ValueError(f"plan is for a {plan.params.vehicle_kind.value} vehicle, settings for {settings.kind.value}")
    return _Run(plan, settings, cfg, ecu_params, tracked_params, operator).run()


# -- calibration experiments --------------------------------------------------------------------


@dataclass(frozen=True)
class HeadingStep:
    """One heading step: overshoot of the step (%), time from the request to the peak."""

    step_deg: float
    overshoot_pct: float
    peak_time_s: float
    final_error_deg: float


def tracked_heading_step(step_deg: float = 10.0, speed_kmh: float = 2.0, seed: int = 1, noise: bool = True,
                         cfg: VehicleConfig | None = None, settle_s: float = 3.0, hold_s: float = 3.0,
                         params: tracked.TrackedParams | None = None, host_pid: bool = False) -> HeadingStep:
    """The paper's step test ([O]: ±10 deg at walking speed).

    The vehicle drives straight (heading 0) for ``settle_s``; then, at 10 Hz with
    every GNSS fix, the host asks for the fixed target ``step_deg`` clockwise of
    the start heading. ``host_pid`` False is the paper's arrangement: an RS232
    SteerSetpoint carrying the absolute target, the ATmega's own PID (the steering
    service's HeadingPid with the config's gains) on its own compass at 20 Hz.
    ``host_pid`` True is rowpilot's: a request Δψ = target - dual-antenna heading
    to the steering core, whose PID output goes as ValveCommand through the serial
    bridge. Overshoot and peak time are read on the true heading every 5 ms.
    """
    cfg = cfg if cfg is not None else default_config(VehicleKind.TRACKED)
    settings = LockstepSettings(kind=VehicleKind.TRACKED, speed_kmh=speed_kmh, seed=seed, noise=noise)
    rig = _Rig(settings, cfg, (0.0, 0.0, 0.0))
    vehicle = _Tracked(rig, params)
    if not host_pid:
        pid = heading_pid_params_from_config(cfg.steering)
        vehicle.controller = TrackedControllerEmulator(
            TrackedControllerParams(pid=pid, loop_period_s=vehicle.loop_period_s - _LOOP_PERIOD_EPSILON_S))
        vehicle.own_compass = CompassModel(rig.compass.params, np.random.default_rng(
            np.random.SeedSequence([seed, 11])))
    target = step_deg % 360.0
    samples: list[tuple[float, float]] = []
    state: dict[str, float | None] = {"heading": None, "step_at": None}

    def gnss_epoch(t_s: float) -> None:
        vehicle.advance(t_s)
        x, y, heading, speed = vehicle.pose()
        state["heading"] = rig.gnss.measure(t_s, x, y, heading, speed).heading_deg

    def request(now: float) -> None:
        heading = state["heading"]
        if now < settle_s or heading is None:
            change = 0.0
        else:
            if state["step_at"] is None:
                state["step_at"] = now
            change = wrap_deg(target - heading)
        if not host_pid:
            absolute = None if state["step_at"] is None else target
            vehicle.send(rs.SteerSetpoint(rs.ControllerMode.AUTO, change, target_heading_deg=absolute), now)
            return
        # SteerRequest angles are positive LEFT: a clockwise (right) change is negative.
        vehicle.on_request(SteerRequest(stamp=now, angle_deg=-change, rate_radps=0.5, controller="step"), now)

    def compass(now: float) -> None:
        vehicle.advance(now)
        vehicle.on_compass(rig.compass.read(vehicle.state.heading_deg, 0.0, 0.0)[0], now)

    def probe(now: float) -> None:
        vehicle.advance(now)
        samples.append((now, wrap_deg(vehicle.state.heading_deg)))

    sched = _Schedule()
    phases = dict(zip(["compass", "steering", "bridge", "controller"], _phases(seed, [0.05, 0.02, 0.02, 0.05])))
    latency_s = rig.gnss.params.latency_s
    sched.every(0.1, 0.0, 10, gnss_epoch)
    sched.every(0.1, latency_s, 20, request)
    if host_pid:
        sched.every(0.05, phases["compass"], 30, compass)
        grant = StandingGrant(cfg.supervisor.grant_ttl_s, rig.signer)  # a step test steers whatever the rules say
        sched.every(1.0 / SUPERVISOR_TICK_HZ, 0.0, 35,
                    lambda now: vehicle.gate.on_mode(grant.mode(now, vehicle.last_status), now))
        vehicle.schedule(sched, phases)
    else:
        sched.every(vehicle.loop_period_s, phases["controller"], 60, vehicle.controller_tick)
    sched.every(0.005, 0.0, 70, probe)
    sched.run_until(lambda: False, settle_s + hold_s)
    t0 = state["step_at"]
    assert t0 is not None
    start_heading = next(h for t, h in reversed(samples) if t <= t0)
    return _step_figures(samples, t0, start_heading, wrap_deg(step_deg), hold_s)


def _step_figures(samples: list[tuple[float, float]], t0: float, from_deg: float, to_deg: float,
                  hold_s: float) -> HeadingStep:
    """Overshoot and peak time of the FIRST peak: the largest value between the first
    crossing of the target and the next return below it (a second-order response's
    peak; without a crossing, the largest value and no overshoot)."""
    size = to_deg - from_deg
    direction = math.copysign(1.0, size)
    after = [(t - t0, direction * (h - to_deg)) for t, h in samples if t >= t0]  # > 0: beyond the target
    first = next((i for i, (_, d) in enumerate(after) if d >= 0.0), None)
    if first is None:
        peak_t, peak_d = max(after, key=lambda td: td[1])
    else:
        episode = []
        for t, d in after[first:]:
            if d < 0.0:
                break
            episode.append((t, d))
        peak_t, peak_d = max(episode, key=lambda td: td[1])
    tail = [d for t, d in after if t >= after[-1][0] - 0.5]
    final = direction * sum(tail) / len(tail) if tail else math.nan
    return HeadingStep(step_deg=size, overshoot_pct=max(peak_d, 0.0) / abs(size) * 100.0, peak_time_s=peak_t,
                       final_error_deg=final)


@dataclass(frozen=True)
class WheelStep:
    """One wheel-angle step as bench/steering measures it (on the ECU's own reading)."""

    from_deg: float
    to_deg: float
    response_time_s: float  # until within 2 % of the step of the target
    overshoot_pct: float
    steady_error_deg: float  # |mean angle - target| over the last second of the hold (the offset)
    steady_error_mean_abs_deg: float  # mean |error| there (includes the Hall sensor's noise)


def wheeled_angle_step(from_deg: float = -20.0, to_deg: float = 20.0, rate_code: int = 255, seed: int = 1,
                       noise: bool = True, ecu_params: EcuParams | None = None, hold_s: float = 2.5,
                       speed_kmh: float = 4.0, cfg: VehicleConfig | None = None) -> WheelStep:
    """[W]'s step test: the wheel held at ``from_deg``, then 0x005 frames at 50 Hz
    asking for ``to_deg`` at angular speed code ``rate_code``, through the ECU
    firmware (1 kHz) on the steering-chain plant. Angles in the ECU's frame."""
    cfg = cfg if cfg is not None else default_config(VehicleKind.WHEELED)
    settings = LockstepSettings(kind=VehicleKind.WHEELED, speed_kmh=speed_kmh, seed=seed, noise=noise)
    rig = _Rig(settings, cfg, (0.0, 0.0, 0.0))
    vehicle = _Wheeled(rig, ecu_params)
    fw = vehicle.firmware
    prep_s = 3.0
    samples: list[tuple[float, float]] = []

    def host(now: float) -> None:
        if now < 0.05:
            cmd = HostCommand(EcuMode.MANUAL, 0.0, 1)
        else:
            cmd = HostCommand(EcuMode.AUTO, from_deg if now < prep_s else to_deg, rate_code)
        vehicle.ecu.receive(HOST_TO_ECU_ID, encode_host_command(cmd), now)

    def tick(now: float) -> None:
        vehicle.ecu.tick(now)
        if now >= prep_s:
            samples.append((now - prep_s, fw.wheel_angle_deg))

    sched = _Schedule()
    sched.every(fw.params.control_period_s, 0.0, 5, tick)
    sched.every(0.02, 0.0, 1, host)
    sched.run_until(lambda: False, prep_s + hold_s)
    size = to_deg - from_deg
    direction = math.copysign(1.0, size)
    band = 0.02 * abs(size)
    response = next((t for t, a in samples if abs(a - to_deg) <= band), math.nan)
    beyond = max((direction * (a - to_deg) for _, a in samples), default=0.0)
    steady = [a - to_deg for t, a in samples if t >= hold_s - 1.0]
    return WheelStep(from_deg=from_deg, to_deg=to_deg, response_time_s=response,
                     overshoot_pct=max(beyond, 0.0) / abs(size) * 100.0,
                     steady_error_deg=abs(sum(steady) / len(steady)),
                     steady_error_mean_abs_deg=sum(abs(e) for e in steady) / len(steady))


@dataclass(frozen=True)
class StepSummary:
    """Means over a set of steps (the paper reports means)."""

    steps: int
    overshoot_pct: float
    peak_or_response_s: float  # tracked: peak time; wheeled: response time
    steady_error_deg: float


def heading_step_summary(seeds: range = range(1, 11), step_deg: float = 10.0, speed_kmh: float = 2.0,
                         cfg: VehicleConfig | None = None, params: tracked.TrackedParams | None = None,
                         noise: bool = True) -> StepSummary:
    """±``step_deg`` steps (both signs, every seed) in the paper's arrangement."""
    steps = [tracked_heading_step(sign * step_deg, speed_kmh=speed_kmh, seed=seed, noise=noise, cfg=cfg,
                                  params=params) for seed in seeds for sign in (1.0, -1.0)]
    n = len(steps)
    return StepSummary(n, sum(s.overshoot_pct for s in steps) / n, sum(s.peak_time_s for s in steps) / n,
                       sum(abs(s.final_error_deg) for s in steps) / n)


def wheel_step_summary(seeds: range = range(1, 4), step_deg: float = 20.0, rate_code: int = 255,
                       ecu_params: EcuParams | None = None, noise: bool = True) -> StepSummary:
    """-step -> +step and back, every seed, at ``rate_code`` (the paper's top speed: 255)."""
    steps = [wheeled_angle_step(a, b, rate_code, seed=seed, noise=noise, ecu_params=ecu_params)
             for seed in seeds for a, b in ((-step_deg, step_deg), (step_deg, -step_deg))]
    n = len(steps)
    return StepSummary(n, sum(s.overshoot_pct for s in steps) / n, sum(s.response_time_s for s in steps) / n,
                       sum(s.steady_error_deg for s in steps) / n)
