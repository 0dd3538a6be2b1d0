"""What ``rowpilot bridge-isobus`` may put on the wire: "intended to steer" or not.

The grant, the command and the latch are :class:`~rowpilot.protocol.steering_gate.SteeringGate`'s,
the very rules of the other bridges (docs/bridges.md): a signed supervisor grant
bound to this bridge's fresh challenge and younger than 200 ms, a fresh signed
``steer/command``, latched after any trip until a new engagement. On top of that
the steering controller has its own say (ISO 11783-7, docs/isobus.md), and
:class:`IsobusGate` adds it:

* **Machine exit.** A Guidance Machine Info (GMI) that shows the machine has left
  guidance (it asks for a reset, is no longer ready, its lockout is on, it is
  operator-limited or faulty, or it reports a new exit/reason code such as
  operator override or command timeout) while the bridge holds a grant or was
  sending "intended" trips the gate at once (:meth:`IsobusGate.on_gmi` returns the
  reason; the bridge sends "not intended" from the same callback, latched).
* **Reset handshake.** After the machine asks for a reset, and after every exit,
  "intended" waits until at least one "not intended" command has gone out since
  and a later GMI no longer asks for a reset (the PVED-CL: "it waits for at least
  one GuidanceSystemCommand message not intended for steering").
* **Machine silence.** No GMI for ``machine_timeout_s`` is a lost machine: a trip
  (latched) and "not intended".

Pure: no I/O, every call takes the time it needs.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from rowpilot.protocol.isobus_guidance import (
    CurvatureCommandStatus,
    ExitReason,
    GuidanceLimitStatus,
    GuidanceMachineInfo,
    GuidanceSystemCommand,
    MechanicalLockout,
    ResetRequest,
    TwoBit,
    curvature_1pm_from_wire,
    exit_reason_name,
    wire_curvature_km,
)
from rowpilot.protocol.messages import Mode, SteerCommand, SteerStatus, SupervisorMode, VehicleKind
from rowpilot.protocol.safety import GRANT_MAX_AGE_S
from rowpilot.protocol.steering_gate import DEFAULT_COMMAND_TIMEOUT_S, GateParams, SteeringGate

__all__ = [
    "DEFAULT_MACHINE_TIMEOUT_S",
    "GscDecision",
    "IsobusDeny",
    "IsobusGate",
    "MANUAL_GSC",
    "gsc_for",
    "machine_accepting",
    "machine_exit_reason",
    "steer_status_from_gmi",
]

DEFAULT_MACHINE_TIMEOUT_S: Final = 0.3  # three GMI periods of 100 ms

MANUAL_GSC: Final = GuidanceSystemCommand(0.0, CurvatureCommandStatus.NOT_INTENDED)
"""What "not intended to steer" carries: a neutral (straight) curvature, so that no
stale or leftover set-point is ever on the bus (the machine ignores it anyway)."""

_CLEAR_EXIT_CODES: Final = frozenset({int(ExitReason.ALL_CLEAR), int(ExitReason.NOT_AVAILABLE)})


class IsobusDeny(str, enum.Enum):
    """Why "not intended" when the grant and the command would allow steering."""

    RESET_PENDING = "reset_pending"  # the machine's reset handshake is not done
    MACHINE_SILENT = "machine_silent"  # no GMI for machine_timeout_s (or none yet)
    MACHINE_NOT_READY = "machine_not_ready"  # the machine says it cannot execute commands


@dataclass(frozen=True)
class GscDecision:
    """One GSC's worth of decision: intended with ``command``, or not because ``reason``
    (a :class:`~rowpilot.protocol.steering_gate.DenyReason` or :class:`IsobusDeny` value)."""

    intended: bool
    command: SteerCommand | None = None
    reason: str | None = None


def gsc_for(decision: GscDecision) -> GuidanceSystemCommand:
    """The GSC for a decision: "intended" only for an intended decision."""
    command = decision.command
    if not decision.intended or command is None or command.curvature_1pm is None:
        return MANUAL_GSC
    return GuidanceSystemCommand(wire_curvature_km(command.curvature_1pm), CurvatureCommandStatus.INTENDED)


def machine_exit_reason(previous: GuidanceMachineInfo | None, info: GuidanceMachineInfo) -> str | None:
    """Why this GMI means the machine has left (or cannot take) guidance, None if it
    has not. Fields a machine reports as "not available" say nothing."""
    if info.reset_request is ResetRequest.REQUIRED:
        return "machine requests a reset"
    if info.readiness in (TwoBit.OFF, TwoBit.ERROR):
        return "machine cannot execute commands" + ("" if info.readiness is TwoBit.OFF else " (error)")
    if info.lockout is MechanicalLockout.ACTIVE:
        return "mechanical lockout active"
    if info.limit_status in (GuidanceLimitStatus.OPERATOR_LIMITED, GuidanceLimitStatus.NON_RECOVERABLE_FAULT):
        return f"limit status {info.limit_status.name.lower()}"
    code = int(info.exit_reason)
    if code not in _CLEAR_EXIT_CODES and (previous is None or int(previous.exit_reason) != code):
        return f"exit reason {exit_reason_name(code)}"
    return None


def machine_accepting(info: GuidanceMachineInfo) -> bool:
    """The machine says it can take "intended" now (unreported fields do not count against it)."""
    return (info.reset_request is not ResetRequest.REQUIRED
            and info.readiness not in (TwoBit.OFF, TwoBit.ERROR)
            and info.lockout is not MechanicalLockout.ACTIVE
            and info.limit_status not in (GuidanceLimitStatus.OPERATOR_LIMITED,
                                          GuidanceLimitStatus.NON_RECOVERABLE_FAULT))


@dataclass(frozen=True)
class MachineTrip:
    """A GMI (or its absence) ended guidance: why, and whether a grant was held."""

    reason: str
    grant_dropped: bool


class IsobusGate:
    """:class:`SteeringGate` plus the steering controller's state (module docstring)."""

    def __init__(self, key: bytes | None, vehicle: str, nonces: Callable[[], int], *,
                 command_timeout_s: float = DEFAULT_COMMAND_TIMEOUT_S,
                 machine_timeout_s: float = DEFAULT_MACHINE_TIMEOUT_S,
                 grant_max_age_s: float = GRANT_MAX_AGE_S) -> None:
        if not machine_timeout_s > 0.0:
            raise ValueError("machine_timeout_s must be positive")
        self.gate = SteeringGate(GateParams(VehicleKind.ISOBUS, command_timeout_s, grant_max_age_s),
                                 key, vehicle, nonces)
        self.machine_timeout_s = machine_timeout_s
        self.gmi: GuidanceMachineInfo | None = None
        self.gmi_at = -math.inf
        self.reset_pending = False
        self._not_intended_since_reset = 0
        self.intending = False  # the last GSC that went out said "intended"
        self.machine_trips = 0
        self.resets_done = 0
        self._silence_tripped = False

    # -- what the bridge receives ----------------------------------------------------------

    def challenge(self, now: float) -> int:
        return self.gate.challenge(now)

    def on_mode(self, mode: SupervisorMode, received: float) -> None:
        self.gate.on_mode(mode, received)

    def on_command(self, command: SteerCommand, received: float) -> bool:
        return self.gate.on_command(command, received)

    def on_gmi(self, info: GuidanceMachineInfo, received: float) -> MachineTrip | None:
        """A GMI from the steering controller. Returns a trip when it ends guidance
        that was granted or being sent (the caller sends "not intended" at once)."""
        previous, self.gmi, self.gmi_at = self.gmi, info, received
        self._silence_tripped = False
        why = machine_exit_reason(previous, info)
        trip = None
        if why is not None and (self.intending or self.gate.grants.grant is not None):
            trip = MachineTrip(why, self.gate.trip())
            self.machine_trips += 1
        if info.reset_request is ResetRequest.REQUIRED or trip is not None:
            self._await_reset()
        elif self.reset_pending and self._not_intended_since_reset > 0:
            self.reset_pending = False  # a "not intended" went out since, and the machine is content
            self.resets_done += 1
        return trip

    def link_lost(self) -> None:
        self.gate.link_lost()
        self._forget_machine()

    def link_restored(self, now: float) -> None:
        self.gate.link_restored(now)
        self._forget_machine()

    def trip(self) -> bool:
        """A local trip (address lost, shutdown): drop and latch the grant."""
        return self.gate.trip()

    # -- what goes out -----------------------------------------------------------------------

    def check(self, now: float) -> MachineTrip | None:
        """Machine silence: a trip when a grant was held or "intended" was going out."""
        if self.machine_fresh(now) or not (self.intending or self.gate.grants.grant is not None):
            return None
        if self._silence_tripped and not self.gate.grants.grant:
            return None  # this silence has tripped already (and "not intended" is on its way)
        self._silence_tripped = True
        dropped = self.gate.trip()
        self.machine_trips += 1
        self._await_reset()
        age = now - self.gmi_at
        what = "no GMI yet" if not math.isfinite(age) else f"no GMI for {age * 1000.0:.0f} ms"
        return MachineTrip(f"steering controller silent: {what}", dropped)

    def machine_fresh(self, now: float) -> bool:
        return 0.0 <= now - self.gmi_at < self.machine_timeout_s

    def decide(self, now: float) -> GscDecision:
        d = self.gate.decide(now)
        if not d.auto:
            return GscDecision(False, reason=d.reason.value if d.reason is not None else None)
        if self.reset_pending:
            return GscDecision(False, reason=IsobusDeny.RESET_PENDING.value)
        if not self.machine_fresh(now) or self.gmi is None:
            return GscDecision(False, reason=IsobusDeny.MACHINE_SILENT.value)
        if not machine_accepting(self.gmi):
            return GscDecision(False, reason=IsobusDeny.MACHINE_NOT_READY.value)
        return GscDecision(True, command=d.command)

    def sent(self, decision: GscDecision) -> None:
        """A GSC for ``decision`` went on the bus (or may have: a failed send counts too)."""
        self.intending = decision.intended
        if not decision.intended and self.reset_pending:
            self._not_intended_since_reset += 1

    def counters(self) -> dict[str, int]:
        return {**self.gate.counters(), "machine_trips": self.machine_trips, "machine_resets": self.resets_done}

    def _await_reset(self) -> None:
        self.reset_pending = True
        self._not_intended_since_reset = 0

    def _forget_machine(self) -> None:
        """A new connection: nothing heard before counts, and the handshake starts over."""
        self.gmi = None
        self.gmi_at = -math.inf
        self.intending = False
        self._await_reset()


# -- status translation -----------------------------------------------------------------------------


def steer_status_from_gmi(info: GuidanceMachineInfo, received: float, *, intending: bool, reset_pending: bool,
                          alarm: str = "", nonce: int | None = None) -> SteerStatus:
    """A GMI as ``steer/status``: ``mode`` auto while "intended" goes out and the
    machine accepts it. ``faults`` name what keeps the machine from steering now:
    its exit reason while it cannot accept commands (asking for a reset or not
    ready), a lockout, an error or a non-recoverable fault, and ``reset_pending``
    while the bridge's handshake is not done (so the supervisor neither keeps nor
    starts an engagement the machine would refuse)."""
    accepting = machine_accepting(info)
    code = int(info.exit_reason)
    faults: list[str] = []
    if code not in _CLEAR_EXIT_CODES and not accepting:
        faults.append(exit_reason_name(code))
    if info.lockout is MechanicalLockout.ACTIVE:
        faults.append("mechanical_lockout")
    if TwoBit.ERROR in (info.readiness, info.steering_input_position) or info.lockout is MechanicalLockout.ERROR:
        faults.append("machine_error")
    if info.limit_status is GuidanceLimitStatus.NON_RECOVERABLE_FAULT:
        faults.append("non_recoverable_fault")
    if reset_pending:
        faults.append("reset_pending")
    curvature = info.estimated_curvature_km_right
    return SteerStatus(
        stamp=received,
        mode=Mode.AUTO if intending and accepting and not reset_pending else Mode.MANUAL,
        link_ok=True,
        curvature_1pm=None if curvature is None else curvature_1pm_from_wire(curvature),
        machine_ready=None if info.readiness is TwoBit.NOT_AVAILABLE else info.readiness is TwoBit.ON,
        limit_status=info.limit_status.name.lower(),
        exit_reason=exit_reason_name(code),
        faults=faults,
        alarm=alarm,
        nonce=nonce,
    )
