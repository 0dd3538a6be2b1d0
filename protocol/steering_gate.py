"""What a steering bridge may put on the wire: the grant, the command, the frame.

The pure decision rules of ``rowpilot bridge-can`` and ``rowpilot bridge-serial``,
in the lowest layer so that the bridges and the lockstep simulator run the very
same functions (the simulator never imports the bridges). No I/O, no clocks: every
call takes the time it needs. docs/bridges.md explains the rules; in short:

* **Fail-safe by construction** (docs/design.md "Safety rules"): a bridge sends auto
  only while it holds an auto grant from ``supervisor/mode`` that it RECEIVED less
  than :data:`~rowpilot.protocol.safety.GRANT_MAX_AGE_S` ago (its own clock) and
  whose ``grant_until`` (the supervisor's clock) has not passed; otherwise manual.
  A supervisor that dies, hangs or is cut off therefore ends auto within 200 ms,
  whatever ``grant_until`` says and however the two clocks differ (:class:`GrantKeeper`).
* **Latched trips.** A local torque trip, a lost link and start-up drop the grant
  and refuse auto until a NEW engagement: a ``supervisor/mode`` in manual, or an
  auto grant whose ``seq`` differs from the tripped one (the supervisor's ``seq``
  counts mode changes, so every re-engagement has a new one).
* **Fresh commands only**: the latest ``steer/command`` younger than
  ``command_timeout_s``, of this bridge's vehicle kind, in auto, and valid for
  the wire; after a reconnect only a command received after it
  (:class:`CommandSelector`). Manual frames carry no set-point (neutral values).
* **Second line of defence** (wheeled): a 0x006 showing the column torque beyond
  the supervisor's threshold, or the ECU's DRIVER_OVERRIDE bit, trips the bridge
  itself (:func:`override_reason`).

Also here: the frames for a decision (0x005 via :mod:`rowpilot.protocol.steering_can`,
RS232 via :mod:`rowpilot.protocol.steering_serial`) and the device status as
``steer/status``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from rowpilot.protocol.grant import verify_command, verify_grant
from rowpilot.protocol.messages import Mode, SteerCommand, SteerStatus, SupervisorMode, ValveDirection, VehicleKind
from rowpilot.protocol.safety import COMMAND_TIMEOUT_MAX_S, GRANT_MAX_AGE_S
from rowpilot.protocol.steering_can import (
    ANGLE_MAX_DEG,
    ANGLE_MIN_DEG,
    RATE_CODE_MIN,
    EcuFault,
    EcuMode,
    EcuStatus,
    HostCommand,
    encode_host_command,
    fault_names,
    radps_to_rate_code,
)
from rowpilot.protocol.steering_serial import (
    ControllerFault,
    ControllerMode,
    ControllerStatus,
    SteerSetpoint,
    ValveCommand,
    ValveSide,
    heading_change_from_angle_deg,
)

__all__ = [
    "CommandSelector",
    "DEFAULT_COMMAND_TIMEOUT_S",
    "Decision",
    "DenyReason",
    "GateParams",
    "Grant",
    "GrantKeeper",
    "LocalTrip",
    "MANUAL_HOST_COMMAND",
    "MANUAL_VALVE_COMMAND",
    "SteeringGate",
    "can_frame_data",
    "command_problem",
    "link_down_status",
    "override_reason",
    "serial_message",
    "steer_status_from_controller",
    "steer_status_from_ecu",
]

DEFAULT_COMMAND_TIMEOUT_S: Final = 0.1
ISOBUS_CURVATURE_MAX_1PM: Final = 8.0
"""|curvature_1pm| an ISOBUS command may carry: inside the GSC's -8.032..8.03175 1/m."""

MANUAL_HOST_COMMAND: Final = HostCommand(EcuMode.MANUAL, 0.0, RATE_CODE_MIN)
"""What a manual 0x005 carries. The ECU reads nothing but Data[0] of a manual frame
(spec ECU rules), so the set-point is neutral: a manual frame never carries a stale
or leftover target."""

MANUAL_VALVE_COMMAND: Final = ValveCommand(ControllerMode.MANUAL, ValveSide.NONE, 0.0)
"""What a manual RS232 frame is: both 5/2 valves off, flow 0 (docs/protocol-rs232.md)."""


class DenyReason(str, enum.Enum):
    """Why the bridge sends manual now (diagnostics; the first failing rule)."""

    NO_KEY = "no_key"  # no grant key yet: no grant can be checked
    LATCHED = "latched"  # start-up, a trip, a lost link or a lost grant: waiting for a new engagement
    NO_GRANT = "no_grant"  # supervisor/mode says manual, or nothing received yet
    GRANT_STALE = "grant_stale"  # no fresh signed grant for 200 ms (now latched)
    NO_COMMAND = "no_command"  # none yet, or none since the reconnect
    COMMAND_STALE = "command_stale"
    COMMAND_MANUAL = "command_manual"  # the steering service itself asks for manual
    COMMAND_INVALID = "command_invalid"  # outside what the wire can carry


# -- the grant -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Grant:
    """An auto grant as held, both times on the bridge's own clock: ``challenged``
    when the bridge issued the nonce it answers, ``received`` when it arrived."""

    seq: int
    challenged: float
    received: float


class GrantKeeper:
    """Holds the supervisor's auto grant: signed, bound to a fresh challenge, latched.

    A ``supervisor/mode`` counts only with a valid signature for this vehicle
    (protocol/grant.py); anything else is ignored and counted in :attr:`forged`
    (it changes nothing: a forged manual cannot unlatch, a forged auto cannot
    grant). An auto grant must answer a challenge (nonce) this bridge issued with
    :meth:`challenge` less than ``max_age_s`` before the grant arrived (so a
    recorded grant cannot be replayed), and auto is allowed while the held grant
    was received less than ``max_age_s`` ago: a supervisor that dies, hangs or is
    cut off ends auto within 200 ms, and no clock is shared with it.

    Latched: at start-up, on a trip, on a lost link and when a held grant goes
    stale or expires, auto waits for a NEW engagement: a signed manual, or a
    signed auto grant whose ``seq`` differs from the one that was lost.
    """

    def __init__(self, key: bytes | None, vehicle: str, nonces: Callable[[], int],
                 max_age_s: float = GRANT_MAX_AGE_S) -> None:
        if not 0.0 < max_age_s <= GRANT_MAX_AGE_S:
            raise ValueError(f"max_age_s must be in (0, {GRANT_MAX_AGE_S}] s (the 200 ms rule)")
        self.max_age_s = max_age_s
        self.vehicle = vehicle
        self._key = key
        self._nonces = nonces
        self._challenges: dict[int, float] = {}  # nonce -> issued; pruned at max_age_s (about 10 at 50 Hz)
        self._grant: Grant | None = None
        self._manual_floor = -math.inf  # challenge of the last signed manual: older grants are over
        self._command_floor = -math.inf  # challenge of the last genuine command: no older one is taken
        self._latched = True
        self._tripped_seq: int | None = None
        self.refused = 0  # signed auto messages refused (latched, replayed, unknown challenge)
        self.forged = 0  # messages without a valid signature
        self.commands_forged = 0  # steer/commands without the steering service's signature
        self.commands_refused = 0  # signed steer/commands answering no live challenge (replayed, late)
        self.trips = 0

    @property
    def grant(self) -> Grant | None:
        return self._grant

    @property
    def latched(self) -> bool:
        """True while auto waits for a new engagement."""
        return self._latched

    @property
    def has_key(self) -> bool:
        return self._key is not None

    def set_key(self, key: bytes) -> None:
        """The grant key became available (read from its file)."""
        self._key = key

    def challenge(self, now: float) -> int:
        """A fresh nonce for the next steer/status; the supervisor echoes it in its grants."""
        for nonce, issued in list(self._challenges.items()):
            if now - issued >= self.max_age_s:
                del self._challenges[nonce]
        nonce = self._nonces() & ((1 << 63) - 1)
        self._challenges[nonce] = now
        return nonce

    def update(self, mode: SupervisorMode, received: float) -> None:
        """One ``supervisor/mode`` message, ``received`` = its receipt time (our clock)."""
        if self._key is None or not verify_grant(self._key, self.vehicle, mode):
            self.forged += 1
            return
        if mode.mode is not Mode.AUTO:
            # The supervisor has left auto: this also acknowledges a latched trip (as
            # the host's manual frame does for the ECU). No auto grant answering an
            # older challenge counts after it (a replay of the grant it ended).
            self._grant = None
            self._latched = False
            issued = self._live_challenge(mode.nonce, received)
            if issued is not None:
                self._manual_floor = max(self._manual_floor, issued)
            return
        challenged = self._live_challenge(mode.nonce, received)
        if challenged is None or challenged <= self._manual_floor:
            self.refused += 1  # a replayed or late grant: it answers no live challenge after the last manual
            return
        if self._latched:
            if self._tripped_seq is None or mode.seq == self._tripped_seq:
                self.refused += 1
                return
            self._latched = False  # a different seq: a new engagement
        elif mode.seq == self._tripped_seq:
            # A late copy of the engagement that tripped (after a manual was seen).
            self.refused += 1
            return
        self._tripped_seq = None
        self._grant = Grant(mode.seq, challenged, received)

    def _live_challenge(self, nonce: int | None, received: float) -> float | None:
        """When ``nonce`` was issued, if it is one of ours issued less than max_age_s before ``received``."""
        issued = self._challenges.get(nonce) if nonce is not None else None
        if issued is None or not 0.0 <= received - issued < self.max_age_s:
            return None
        return issued

    def command_is_genuine(self, command: SteerCommand, received: float) -> bool:
        """A steer/command signed with the vehicle's key (the steering service's) and
        answering a live challenge of this bridge: anything else is not a command."""
        if self._key is None or not verify_command(self._key, self.vehicle, command):
            self.commands_forged += 1
            return False
        issued = self._live_challenge(command.nonce, received)
        if issued is None or issued < self._command_floor:
            self.commands_refused += 1
            return False
        self._command_floor = issued
        return True

    def trip(self) -> bool:
        """Drop the grant and latch until a new engagement. True when a grant was held."""
        grant = self._grant
        if grant is None:
            return False
        self.trips += 1
        self._grant = None
        self._latched = True
        self._tripped_seq = grant.seq
        return True

    def check(self, now: float) -> DenyReason | None:
        """None when auto is allowed at ``now``, else the first rule that fails. A
        held grant that is stale or expired is dropped and latched here."""
        if self._key is None:
            return DenyReason.NO_KEY
        grant = self._grant
        if grant is None:
            return DenyReason.LATCHED if self._latched else DenyReason.NO_GRANT
        if not 0.0 <= now - grant.received < self.max_age_s:
            self.trip()
            return DenyReason.GRANT_STALE
        return None


# -- the command -----------------------------------------------------------------------------


def command_problem(command: SteerCommand) -> str | None:
    """Why ``command`` cannot go on the wire as auto (None if it can).

    Out-of-range values are refused, never clamped: a bad command must not become a
    plausible one (docs/protocol-can.md, "Codec rules").
    """
    if command.kind is VehicleKind.WHEELED:
        if not ANGLE_MIN_DEG <= command.target_angle_deg <= ANGLE_MAX_DEG:
            return f"target_angle_deg {command.target_angle_deg:+.1f} outside the ECU's +-40 deg"
        if command.rate_radps is None:
            return "rate_radps missing (the ECU needs an angular speed)"
        return None
    if command.kind is VehicleKind.ISOBUS:
        # The wire carries -8032..8031.75 km^-1 (protocol/isobus_guidance.py): any
        # curvature a tractor can drive is far inside; a missing one is no command.
        if command.curvature_1pm is None:
            return "curvature_1pm missing (the steering controller takes a curvature)"
        if not -ISOBUS_CURVATURE_MAX_1PM <= command.curvature_1pm <= ISOBUS_CURVATURE_MAX_1PM:
            return f"curvature_1pm {command.curvature_1pm:+.3f} outside the wire's +-{ISOBUS_CURVATURE_MAX_1PM} 1/m"
        return None
    if (command.valve_direction is None) != (command.valve_flow_pct is None):
        return "valve_direction and valve_flow_pct must come together"
    return None


class CommandSelector:
    """The latest ``steer/command`` of one vehicle kind, while fresh."""

    def __init__(self, kind: VehicleKind, timeout_s: float = DEFAULT_COMMAND_TIMEOUT_S) -> None:
        if not 0.0 < timeout_s <= COMMAND_TIMEOUT_MAX_S:
            raise ValueError(f"timeout_s must be in (0, {COMMAND_TIMEOUT_MAX_S}] s")
        self.kind = kind
        self.timeout_s = timeout_s
        self._command: SteerCommand | None = None
        self._received = -math.inf
        self._not_before = -math.inf
        self.wrong_kind = 0

    def update(self, command: SteerCommand, received: float) -> bool:
        """Take a command; False (and ignored) when it is for another vehicle kind."""
        if command.kind is not self.kind:
            self.wrong_kind += 1
            return False
        self._command = command
        self._received = received
        return True

    def require_after(self, now: float) -> None:
        """Forget the held command; only one received at or after ``now`` counts
        (after a reconnect: never send a set-point from before the outage)."""
        self._command = None
        self._not_before = now

    def deny_reason(self, now: float) -> DenyReason | None:
        command = self._command
        if command is None or self._received < self._not_before:
            return DenyReason.NO_COMMAND
        if not 0.0 <= now - self._received < self.timeout_s:
            return DenyReason.COMMAND_STALE
        if command.mode is not Mode.AUTO:
            return DenyReason.COMMAND_MANUAL
        if command_problem(command) is not None:
            return DenyReason.COMMAND_INVALID
        return None

    def current(self, now: float) -> SteerCommand | None:
        """The command an auto frame may carry at ``now``, else None."""
        return self._command if self.deny_reason(now) is None else None


# -- grant + command: what to send --------------------------------------------------------


@dataclass(frozen=True)
class GateParams:
    kind: VehicleKind
    command_timeout_s: float = DEFAULT_COMMAND_TIMEOUT_S
    grant_max_age_s: float = GRANT_MAX_AGE_S


@dataclass(frozen=True)
class Decision:
    """One frame's worth of decision: auto with ``command``, or manual because ``reason``."""

    auto: bool
    command: SteerCommand | None = None
    reason: DenyReason | None = None


@dataclass(frozen=True)
class LocalTrip:
    """A 0x006 ended auto: why, and whether a grant was held (False: already manual)."""

    reason: str
    grant_dropped: bool


class SteeringGate:
    """Everything a bridge decides, fed with what it receives."""

    def __init__(self, params: GateParams, key: bytes | None, vehicle: str, nonces: Callable[[], int]) -> None:
        self.params = params
        self.grants = GrantKeeper(key, vehicle, nonces, params.grant_max_age_s)
        self.commands = CommandSelector(params.kind, params.command_timeout_s)

    def challenge(self, now: float) -> int:
        """The nonce the next steer/status carries."""
        return self.grants.challenge(now)

    def counters(self) -> dict[str, int]:
        """What was refused and why, for the bridge's diagnostics."""
        g = self.grants
        return {
            "grant_refused": g.refused,  # signed, but latched, replayed or late
            "grant_trips": g.trips,
            "grant_forged": g.forged,  # supervisor/mode without a valid signature
            "commands_forged": g.commands_forged,
            "commands_refused": g.commands_refused,
            "commands_wrong_kind": self.commands.wrong_kind,
        }

    def on_mode(self, mode: SupervisorMode, received: float) -> None:
        self.grants.update(mode, received)

    def on_command(self, command: SteerCommand, received: float) -> bool:
        """Take a steer/command: only a genuine one (signed, on a live challenge) counts."""
        if not self.grants.command_is_genuine(command, received):
            return False
        return self.commands.update(command, received)

    def trip(self) -> bool:
        """Local trip (torque / override): drop and latch the grant."""
        return self.grants.trip()

    def on_ecu_status(self, status: EcuStatus, threshold_mv: float) -> LocalTrip | None:
        """The second line of defence on every 0x006: an override trips the gate at
        once (the caller sends the manual frame from the same callback)."""
        reason = override_reason(status, threshold_mv)
        if reason is None:
            return None
        return LocalTrip(reason, self.grants.trip())

    def link_lost(self) -> None:
        """The adapter or port failed: what was granted before is not resumed."""
        self.grants.trip()

    def link_restored(self, now: float) -> None:
        """Reconnected: manual until a new engagement and a command received from now."""
        self.grants.trip()
        self.commands.require_after(now)

    def decide(self, now: float) -> Decision:
        reason = self.grants.check(now) or self.commands.deny_reason(now)
        if reason is not None:
            return Decision(auto=False, reason=reason)
        return Decision(auto=True, command=self.commands.current(now))


def can_frame_data(decision: Decision) -> bytes:
    """The 8 data bytes of 0x005 for a decision (mode 2 only for an auto decision)."""
    command = decision.command
    if not decision.auto or command is None:
        return encode_host_command(MANUAL_HOST_COMMAND)
    assert command.rate_radps is not None  # command_problem() refused it otherwise
    return encode_host_command(
        HostCommand(EcuMode.AUTO, command.target_angle_deg, radps_to_rate_code(command.rate_radps))
    )


def serial_message(decision: Decision) -> SteerSetpoint | ValveCommand:
    """The RS232 host message for a decision.

    A command with valve fields is a :class:`ValveCommand` (the steering service runs
    the heading PID itself); otherwise a :class:`SteerSetpoint` whose Δψ is positive
    CLOCKWISE (the paper's ψ2 - ψ1) while rowpilot's angles are positive left.
    """
    command = decision.command
    if not decision.auto or command is None:
        return MANUAL_VALVE_COMMAND
    if command.valve_direction is not None and command.valve_flow_pct is not None:
        return ValveCommand(ControllerMode.AUTO, ValveSide[command.valve_direction.name],
                            command.valve_flow_pct)
    return SteerSetpoint(
        ControllerMode.AUTO,
        heading_change_from_angle_deg(command.target_angle_deg),
        target_heading_deg=command.target_heading_deg,
    )


# -- the second line of defence -----------------------------------------------------------


def override_reason(status: EcuStatus, threshold_mv: float) -> str | None:
    """Why this 0x006 must end auto at once (None if it need not).

    docs/paper-wheeled-steering.md "Driver override": beyond ±800 mV (strictly, as the
    supervisor reads it) the driver is steering; the ECU's DRIVER_OVERRIDE bit says
    it has already left auto. Either way the bridge stops sending auto itself, so the
    override does not wait for the supervisor's round trip.
    """
    if EcuFault.DRIVER_OVERRIDE in status.faults:
        return "ECU reports driver override"
    if abs(status.torque_mv) > threshold_mv:
        return f"column torque {status.torque_mv:+.0f} mV beyond ±{threshold_mv:.0f} mV"
    return None


# -- status translation --------------------------------------------------------------------


def steer_status_from_ecu(status: EcuStatus, received: float, alarm: str = "",
                          nonce: int | None = None) -> SteerStatus:
    """A decoded 0x006 as ``steer/status`` (stamped with its receipt time).

    ECU mode FAULT reads as manual (the clutch is open) with the fault bits listed;
    a FAULT without bits is reported as ``fault_mode`` so it can never look healthy.
    """
    faults = list(fault_names(status.faults))
    if status.mode is EcuMode.FAULT and not faults:
        faults.append("fault_mode")
    return SteerStatus(
        stamp=received,
        mode=Mode.AUTO if status.mode is EcuMode.AUTO else Mode.MANUAL,
        link_ok=True,
        wheel_angle_deg=status.wheel_angle_deg,
        torque_mv=status.torque_mv,
        motor_current_a=status.motor_current_a,
        board_temp_c=status.board_temp_c,
        supply_v=status.supply_v,
        clutch_closed=status.clutch_closed,
        faults=faults,
        counter=status.counter,
        alarm=alarm,
        nonce=nonce,
    )


_KNOWN_CONTROLLER_FAULTS: Final = int(
    ControllerFault.COMMS_TIMEOUT
    | ControllerFault.LOW_AIR_PRESSURE
    | ControllerFault.COMPASS_FAULT
    | ControllerFault.VALVE_FAULT
    | ControllerFault.OVERPRESSURE
)


def _controller_fault_names(faults: ControllerFault) -> list[str]:
    # Iterating a Flag yields its single-bit members only (NONE is skipped).
    names = [f.name.lower() for f in ControllerFault if f in faults and f.name]
    unknown = int(faults) & ~_KNOWN_CONTROLLER_FAULTS
    # protocol-rs232.md: reserved bits are kept, never dropped: any nonzero value is a fault.
    names += [f"unknown_0x{bit:04x}" for bit in (1 << i for i in range(16)) if unknown & bit]
    return names


def steer_status_from_controller(status: ControllerStatus, received: float,
                                 alarm: str = "", nonce: int | None = None) -> SteerStatus:
    """A tracked controller's ControllerStatus as ``steer/status``.

    Both 5/2 valves on at once is not a direction: reported as a fault
    ``both_valves_on`` with no valve_direction.
    """
    faults = _controller_fault_names(status.faults)
    direction: ValveDirection | None
    if status.left_valve_on and status.right_valve_on:
        direction = None
        faults.append("both_valves_on")
    elif status.left_valve_on:
        direction = ValveDirection.LEFT
    elif status.right_valve_on:
        direction = ValveDirection.RIGHT
    else:
        direction = ValveDirection.NONE
    return SteerStatus(
        stamp=received,
        mode=Mode.AUTO if status.mode is ControllerMode.AUTO else Mode.MANUAL,
        link_ok=True,
        heading_deg=status.heading_deg,
        air_pressure_mpa=status.air_pressure_mpa,
        valve_direction=direction,
        valve_flow_pct=status.flow_pct,
        faults=faults,
        counter=status.loop_counter,
        alarm=alarm,
        nonce=nonce,
    )


def link_down_status(now: float, alarm: str, nonce: int | None = None) -> SteerStatus:
    """What the bridge publishes while it cannot hear the ECU / controller."""
    return SteerStatus(stamp=now, mode=Mode.MANUAL, link_ok=False, alarm=alarm, nonce=nonce)
