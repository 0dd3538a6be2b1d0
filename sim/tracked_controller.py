"""Emulated steering controller of the tracked orchard sprayer (the paper's ATmega128).

It speaks rowpilot's RS232 protocol (protocol/steering_serial.py), reads the
compass (the true heading plus the TCM's noise, passed in), closes the heading
PID itself when it receives a ``SteerSetpoint`` (the paper's arrangement), or
drives the valves directly from a ``ValveCommand`` (when the host closes the
loop), and reports ``ControllerStatus`` at 50 Hz. The PID is the steering
service's own :class:`~services.steering.heading_pid.HeadingPid`, not a copy.

Safety rules it enforces like the real firmware would: no valid host frame for
200 ms -> manual (both valves off) with COMMS_TIMEOUT; air below 0.15 MPa ->
LOW_AIR_PRESSURE (the cylinders cannot pull the clutches); auto again only
after the host has sent a manual frame (it must see "not intended to steer"
first, as the Danfoss PVED-CL does).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rowpilot.protocol import steering_serial as rs
from rowpilot.protocol.messages import ValveDirection
from rowpilot.protocol.angles import wrap_heading_deg
from rowpilot.services.runtime.config import SteeringConfig
from rowpilot.services.steering.heading_pid import HeadingPid, HeadingPidParams


@dataclass(frozen=True)
class TrackedControllerParams:
    # The firmware's gains: the vehicle config's defaults unless given.
    pid: HeadingPidParams = field(default_factory=lambda: HeadingPidParams.from_config(SteeringConfig()))
    loop_period_s: float = 0.05  # the compass rate (20 Hz), spec
    status_period_s: float = 0.02  # 50 Hz status
    comms_timeout_s: float = rs.COMMS_TIMEOUT_S
    low_air_mpa: float = rs.LOW_AIR_PRESSURE_MPA
    overpressure_mpa: float = rs.OVERPRESSURE_MPA


_SIDE_TO_DIRECTION = {rs.ValveSide.NONE: ValveDirection.NONE, rs.ValveSide.LEFT: ValveDirection.LEFT,
                      rs.ValveSide.RIGHT: ValveDirection.RIGHT}


@dataclass
class ValveDrive:
    direction: ValveDirection = ValveDirection.NONE
    flow_pct: float = 0.0


class TrackedControllerEmulator:
    def __init__(self, params: TrackedControllerParams) -> None:
        self.params = params
        self._framer = rs.SerialFramer()
        self._pid = HeadingPid(params.pid)
        self.mode = rs.ControllerMode.MANUAL
        self.faults = rs.ControllerFault.NONE
        self.valves = ValveDrive()
        self._last_rx = -1e9
        self._target_heading: float | None = None
        self._direct: rs.ValveCommand | None = None
        self._max_flow_pct = 100.0
        self._armed = True  # a manual frame seen since the last trip
        self._echo_seq = 0
        self._seq = 0
        self._loop_counter = 0
        self._next_loop = 0.0
        self._next_status = 0.0
        self._last_loop_t: float | None = None
        self.frames_rx = 0

    # -- host side ------------------------------------------------------------

    def receive(self, data: bytes, now: float, heading_deg: float) -> None:
        for frame in self._framer.feed(data):
            self.frames_rx += 1
            self._echo_seq = frame.seq
            self._last_rx = now
            msg = frame.message
            if isinstance(msg, (rs.SteerSetpoint, rs.ValveCommand)):
                self._command(msg, heading_deg)

    def _command(self, msg: rs.SteerSetpoint | rs.ValveCommand, heading_deg: float) -> None:
        if msg.mode is rs.ControllerMode.MANUAL:
            self._enter_manual()
            self._armed = True
            self.faults &= ~rs.ControllerFault.COMMS_TIMEOUT
            return
        if not self._armed:
            return  # auto refused until the host has said manual once
        if self.mode is not rs.ControllerMode.AUTO:
            self._pid.reset()
        self.mode = rs.ControllerMode.AUTO
        if isinstance(msg, rs.ValveCommand):
            self._direct = msg
            self._target_heading = None
        else:
            self._direct = None
            self._max_flow_pct = msg.max_flow_pct
            # Δψ on the wire is clockwise-positive: ψ2 = ψ1 + Δψ (paper).
            self._target_heading = (msg.target_heading_deg if msg.target_heading_deg is not None
                                    else wrap_heading_deg(heading_deg + msg.heading_change_deg))

    def _enter_manual(self) -> None:
        self.mode = rs.ControllerMode.MANUAL
        self.valves = ValveDrive()
        self._direct = None
        self._target_heading = None
        self._pid.reset()

    # -- firmware loop -------------------------------------------------------------

    def control(self, now: float, heading_deg: float, air_mpa: float) -> ValveDrive:
        """Run the firmware loop if due (20 Hz); returns the valve drive in force."""
        if now < self._next_loop:
            return self.valves
        self._next_loop = now + self.params.loop_period_s
        self._loop_counter = (self._loop_counter + 1) % 256
        dt = self.params.loop_period_s if self._last_loop_t is None else max(now - self._last_loop_t, 1e-3)
        self._last_loop_t = now
        faults = self.faults & ~(rs.ControllerFault.LOW_AIR_PRESSURE | rs.ControllerFault.OVERPRESSURE)
        if air_mpa < self.params.low_air_mpa:
            faults |= rs.ControllerFault.LOW_AIR_PRESSURE
        if air_mpa > self.params.overpressure_mpa:
            faults |= rs.ControllerFault.OVERPRESSURE
        self.faults = faults
        if self.mode is rs.ControllerMode.AUTO and now - self._last_rx > self.params.comms_timeout_s:
            self._enter_manual()
            self._armed = False
            self.faults |= rs.ControllerFault.COMMS_TIMEOUT
        if self.mode is rs.ControllerMode.AUTO:
            if self._direct is not None:
                self.valves = ValveDrive(_SIDE_TO_DIRECTION[self._direct.direction], self._direct.flow_pct)
            elif self._target_heading is not None:
                out = self._pid.update(self._target_heading, heading_deg, dt)
                self.valves = ValveDrive(out.direction, min(out.flow_pct, self._max_flow_pct))
        return self.valves

    def status_due(self, now: float, heading_deg: float | None, air_mpa: float, pump_on: bool,
                   left_pull: float, right_pull: float) -> bytes | None:
        if now < self._next_status:
            return None
        self._next_status = max(self._next_status + self.params.status_period_s, now)
        status = rs.ControllerStatus(
            mode=self.mode,
            heading_deg=None if heading_deg is None else round(wrap_heading_deg(heading_deg), 2) % 360.0,
            left_valve_on=self.valves.direction is ValveDirection.LEFT,
            right_valve_on=self.valves.direction is ValveDirection.RIGHT,
            flow_pct=round(self.valves.flow_pct, 1),
            air_pressure_mpa=round(min(max(air_mpa, 0.0), 1.0), 3),
            pump_on=pump_on,
            faults=self.faults,
            left_clutch_pull_pct=round(min(max(left_pull, 0.0), 1.0) * 100.0),
            right_clutch_pull_pct=round(min(max(right_pull, 0.0), 1.0) * 100.0),
            echo_seq=self._echo_seq,
            loop_counter=self._loop_counter,
        )
        self._seq = (self._seq + 1) % 256
        return rs.encode_frame(status, self._seq)
