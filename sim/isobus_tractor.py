"""A steer-ready tractor: its steering controller on ISOBUS, emulated, on the wheeled plant.

Pure (time passed in, frames returned), like the ECU emulator (sim/ecu.py). The
controller behaves as docs/isobus.md describes a PVED-CL-like steering
controller (facts from the PVED-CL communication protocol and ISO 11783-7 as
AgIsoStack++ implements it):

* **Address claim** at power-up (its NAME, address 0x13 by default); it answers
  requests for Address Claimed; no GMI before the claim holds.
* **States**: ``RESET_REQUIRED`` (power-up, and after every exit: GMI asks for a
  reset and says "not ready"; one "not intended" GSC from the guidance system
  ends it, after ``reset_hold_s``), ``READY`` (ready, waiting for "intended"),
  ``ENGAGED`` (following the commanded curvature). A "not intended" while
  engaged is an ordinary disengagement (back to ``READY``).
* **Exits** (to ``RESET_REQUIRED``, the exit/reason code held until the reset):
  no GSC for ``command_timeout_s`` (200 ms: remote command timeout), the
  operator turning the wheel (|torque| beyond ``override_torque_nm``: operator
  override), a GSC in error / not available or without a curvature (remote
  command out of range), speed below ``min_speed_mps`` when set.
* **The valve** (curvature controller): the curvature follows its set-point with
  a first-order lag ``valve_time_constant_s``, at most ``max_curvature_rate_1pms``,
  within ``max_curvature_1pm`` (beyond it the command is clamped and GMI says
  limited high / low). Curvature is positive LEFT here; the wire's is positive
  RIGHT (the controller turns left on a negative GSC curvature).
* **GMI** every ``gmi_period_s``: the estimated curvature (the actual one),
  readiness, reset request, limit status, exit/reason code.

:class:`IsobusAssembly` puts it on the wheeled plant's kinematic bicycle
(sim.wheeled.bicycle_pose_step) with the GNSS receiver and compass of every
simulated vehicle.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

from rowpilot.protocol.isobus_guidance import (
    GLOBAL_ADDRESS,
    PGN_ADDRESS_CLAIMED,
    PGN_GSC,
    PGN_REQUEST,
    AddressClaimer,
    CurvatureCommandStatus,
    ExitReason,
    GuidanceLimitStatus,
    GuidanceMachineInfo,
    IsoName,
    J1939Frame,
    MechanicalLockout,
    ResetRequest,
    TwoBit,
    curvature_1pm_from_wire,
    decode_gsc,
    decode_id,
    gmi_frame,
    wire_curvature_km,
)
from rowpilot.protocol.errors import CanCodecError
from rowpilot.sim import wheeled
from rowpilot.sim.assembly import SimSettings, VehicleAssembly
from rowpilot.sim.world import heading_deg_from_yaw_rad, yaw_rad_from_heading_deg

__all__ = ["IsobusAssembly", "SteerReadyParams", "SteerReadyTractor", "TractorState"]


class TractorState(str, enum.Enum):
    BOOT = "boot"  # claiming its address
    RESET_REQUIRED = "reset_required"
    READY = "ready"
    ENGAGED = "engaged"


@dataclass(frozen=True)
class SteerReadyParams:
    address: int = 0x13  # the PVED-CL's usual address
    name: IsoName = IsoName(identity_number=0x01313, function=16, device_class=1)  # 16: steering control
    guidance_address: int = 0x1C  # the guidance system it takes commands from; 255 = any
    wheelbase_m: float = 2.8
    max_curvature_1pm: float = 0.25  # the mechanical/hydraulic limit: a 4 m radius
    valve_time_constant_s: float = 0.12  # assumed: an electro-hydraulic valve's closed loop
    max_curvature_rate_1pms: float = 0.3  # assumed: about 40 deg/s of bicycle angle at 2.8 m
    command_timeout_s: float = 0.2  # PVED-CL: no curvature request for 200 ms
    gmi_period_s: float = 0.1
    override_torque_nm: float = 2.0  # a hand on the wheel: the PVED's steering-wheel sensor
    driver_rate_1pms_per_nm: float = 0.02  # in manual, the driver's wheel moves the curvature
    min_speed_mps: float = 0.0  # 0: no speed rule
    reset_hold_s: float = 0.0  # how long the reset request outlives the first "not intended"


@dataclass
class SteerReadyTractor:
    """The steering controller (module docstring). ``curvature_1pm``: the actual
    curvature, positive left."""

    params: SteerReadyParams = field(default_factory=SteerReadyParams)
    state: TractorState = TractorState.BOOT
    curvature_1pm: float = 0.0
    setpoint_1pm: float = 0.0
    exit_reason: int = int(ExitReason.ALL_CLEAR)
    limit_status: GuidanceLimitStatus = GuidanceLimitStatus.NOT_LIMITED
    transitions: list[tuple[float, TractorState, int]] = field(default_factory=list)  # (time, state, exit)
    commands_ignored: int = 0  # GSCs from another source
    _claimer: AddressClaimer | None = None
    _last_gsc_at: float = -math.inf
    _reset_seen_at: float | None = None
    _next_gmi_at: float = 0.0

    def __post_init__(self) -> None:
        self._claimer = AddressClaimer(self.params.name, self.params.address)

    @property
    def bicycle_angle_deg(self) -> float:
        return math.degrees(math.atan(self.curvature_1pm * self.params.wheelbase_m))

    @property
    def claimed(self) -> bool:
        return self._claimer is not None and self._claimer.can_send

    # -- the bus -------------------------------------------------------------------------------

    def start(self, now: float) -> list[J1939Frame]:
        """Power-up: claim the address (then RESET_REQUIRED, as a PVED-CL starts)."""
        self._set_state(TractorState.BOOT, now)
        self._next_gmi_at = now
        return self._claimer.start(now)

    def receive(self, can_id: int, data: bytes, now: float) -> list[J1939Frame]:
        """One extended frame from the bus; returns what to answer."""
        try:
            ident = decode_id(can_id)
        except CanCodecError:
            return []
        if ident.pgn in (PGN_ADDRESS_CLAIMED, PGN_REQUEST):
            return self._claimer.on_frame(can_id, data, now)
        if ident.pgn != PGN_GSC or not self.claimed:
            return []
        if ident.destination not in (GLOBAL_ADDRESS, self._claimer.address):
            return []
        p = self.params
        if p.guidance_address != GLOBAL_ADDRESS and ident.source != p.guidance_address:
            self.commands_ignored += 1
            return []
        try:
            gsc = decode_gsc(data)
        except CanCodecError:
            gsc = None
        self._last_gsc_at = now
        status = gsc.status if gsc is not None else CurvatureCommandStatus.ERROR
        if self.state is TractorState.RESET_REQUIRED:
            if status is CurvatureCommandStatus.NOT_INTENDED and self._reset_seen_at is None:
                self._reset_seen_at = now
        elif self.state is TractorState.READY:
            if status is CurvatureCommandStatus.INTENDED and gsc.curvature_km_right is not None:
                self._set_state(TractorState.ENGAGED, now)
                self._take_setpoint(gsc.curvature_km_right)
        elif self.state is TractorState.ENGAGED:
            if status is CurvatureCommandStatus.NOT_INTENDED:
                self._set_state(TractorState.READY, now)
            elif status is not CurvatureCommandStatus.INTENDED or gsc.curvature_km_right is None:
                self._exit(ExitReason.REMOTE_COMMAND_OUT_OF_RANGE, now)
            else:
                self._take_setpoint(gsc.curvature_km_right)
        return []

    def step(self, now: float, dt_s: float, driver_torque_nm: float = 0.0, speed_mps: float = 1.0) -> list[J1939Frame]:
        """One control period: exits, the valve, the claim's timers and a due GMI."""
        out = self._claimer.poll(now)
        p = self.params
        if self.state is TractorState.BOOT and self.claimed:
            self._set_state(TractorState.RESET_REQUIRED, now)
            self._reset_seen_at = None
        if self.state is TractorState.RESET_REQUIRED and self._reset_seen_at is not None \
                and now - self._reset_seen_at >= p.reset_hold_s:
            self._set_state(TractorState.READY, now)
            self.exit_reason = int(ExitReason.ALL_CLEAR)
        if self.state is TractorState.ENGAGED:
            if now - self._last_gsc_at > p.command_timeout_s:
                self._exit(ExitReason.REMOTE_COMMAND_TIMEOUT, now)
            elif abs(driver_torque_nm) > p.override_torque_nm:
                self._exit(ExitReason.OPERATOR_OVERRIDE, now)
            elif p.min_speed_mps > 0.0 and speed_mps < p.min_speed_mps:
                self._exit(ExitReason.VEHICLE_SPEED_TOO_LOW, now)
        self._valve(dt_s, driver_torque_nm)
        if self.claimed and now >= self._next_gmi_at:
            self._next_gmi_at += p.gmi_period_s  # on its own grid; after a stall, from now
            if self._next_gmi_at <= now:
                self._next_gmi_at = now + p.gmi_period_s
            out.append(gmi_frame(self.gmi(), self._claimer.address))
        return out

    def gmi(self) -> GuidanceMachineInfo:
        ready = self.state in (TractorState.READY, TractorState.ENGAGED)
        limit = self.limit_status if self.state is TractorState.ENGAGED else GuidanceLimitStatus.NOT_LIMITED
        km = max(-8032.0, min(8031.75, wire_curvature_km(self.curvature_1pm)))
        return GuidanceMachineInfo(
            estimated_curvature_km_right=round(km * 4.0) / 4.0,
            lockout=MechanicalLockout.NOT_ACTIVE,
            readiness=TwoBit.ON if ready else TwoBit.OFF,
            steering_input_position=TwoBit.ON,
            reset_request=ResetRequest.REQUIRED if self.state is TractorState.RESET_REQUIRED
            else ResetRequest.NOT_REQUIRED,
            limit_status=limit,
            exit_reason=self.exit_reason,
            remote_engage_switch=TwoBit.NOT_AVAILABLE,
        )

    # -- inside -----------------------------------------------------------------------------------

    def _take_setpoint(self, curvature_km_right: float) -> None:
        wanted = curvature_1pm_from_wire(curvature_km_right)
        limit = self.params.max_curvature_1pm
        self.setpoint_1pm = max(-limit, min(limit, wanted))
        # Positive left here: "high" is the leftmost command the machine takes.
        if wanted > limit:
            self.limit_status = GuidanceLimitStatus.LIMITED_HIGH
        elif wanted < -limit:
            self.limit_status = GuidanceLimitStatus.LIMITED_LOW
        else:
            self.limit_status = GuidanceLimitStatus.NOT_LIMITED

    def _valve(self, dt_s: float, driver_torque_nm: float) -> None:
        p = self.params
        if self.state is TractorState.ENGAGED:
            rate = (self.setpoint_1pm - self.curvature_1pm) / p.valve_time_constant_s
            rate = max(-p.max_curvature_rate_1pms, min(p.max_curvature_rate_1pms, rate))
        else:  # hydrostatic steering holds; the driver's wheel moves it
            rate = p.driver_rate_1pms_per_nm * driver_torque_nm
        self.curvature_1pm = max(-p.max_curvature_1pm, min(p.max_curvature_1pm, self.curvature_1pm + rate * dt_s))

    def _exit(self, reason: ExitReason, now: float) -> None:
        self.exit_reason = int(reason)
        self._reset_seen_at = None
        self._set_state(TractorState.RESET_REQUIRED, now)

    def _set_state(self, state: TractorState, now: float) -> None:
        if state is not self.state or not self.transitions:
            self.transitions.append((now, state, self.exit_reason))
        self.state = state
        if state is not TractorState.ENGAGED:
            self.setpoint_1pm = self.curvature_1pm
            self.limit_status = GuidanceLimitStatus.NOT_LIMITED


# -- on the wheeled plant -----------------------------------------------------------------------------


class IsobusAssembly(VehicleAssembly):
    """The steer-ready tractor: the emulated steering controller, the wheeled plant's
    kinematic bicycle about the rear axle, GNSS and compass."""

    def __init__(self, settings: SimSettings, wheelbase_m: float, params: SteerReadyParams | None = None) -> None:
        super().__init__(settings)
        base = params if params is not None else SteerReadyParams()
        self.tractor = SteerReadyTractor(replace(base, wheelbase_m=wheelbase_m))
        self.wheelbase_m = wheelbase_m
        self.x_m = settings.start_east_m
        self.y_m = settings.start_north_m
        self.yaw_rad = yaw_rad_from_heading_deg(settings.start_heading_deg)
        self.dt_s = settings.dt_s

    def pose(self) -> tuple[float, float, float, float]:
        return self.x_m, self.y_m, heading_deg_from_yaw_rad(self.yaw_rad), self.speed_cmd_mps

    def wheel_angle_deg(self) -> float | None:
        return self.tractor.bicycle_angle_deg

    def start(self, now: float) -> list[J1939Frame]:
        return [] if self.faults.steering_silent else self.tractor.start(now)

    def can_input(self, can_id: int, data: bytes, now: float) -> list[J1939Frame]:
        if self.faults.steering_silent:
            return []
        return self.tractor.receive(can_id, data, now)

    def step(self, now: float) -> list[J1939Frame]:
        """One plant step (``dt_s``); returns the controller's frames."""
        frames = self.tractor.step(now, self.dt_s, self.faults.driver_torque_nm, self.speed_cmd_mps)
        self.x_m, self.y_m, self.yaw_rad = wheeled.bicycle_pose_step(
            self.x_m, self.y_m, self.yaw_rad, self.speed_cmd_mps, self.tractor.bicycle_angle_deg, self.wheelbase_m,
            self.dt_s)
        self.time_s += self.dt_s
        return [] if self.faults.steering_silent else frames
