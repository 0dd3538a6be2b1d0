"""ISOBUS guidance (ISO 11783-7) and the J1939 network management it needs: pure codecs.

A steer-ready tractor's own steering controller (a Danfoss PVED-CL valve, or the
OEM's) takes curvature commands over ISOBUS. docs/isobus.md lists every fact used
here, where it was checked and what could not be. In short:

* **Guidance System Command** (GSC), PGN 44288 (0xAD00), priority 3, from the
  guidance system to the steering controller, every 100 ms (the PVED-CL samples
  at 20 ms and leaves guidance after 200 ms without one). Bytes 1-2: commanded
  curvature, little-endian uint16, 0.25 km^-1 per bit, offset -8032 km^-1 (raw
  32128 = straight, raw 0..64255 = -8032..8031.75 km^-1). Byte 3 bits 1-2: steering
  command status (0 not intended to steer, 1 intended, 2 error, 3 not available),
  bits 3-8 reserved (ones). Bytes 4-8 reserved (0xFF).
* **Guidance Machine Info** (GMI), PGN 44032 (0xAC00), priority 3, from the
  steering controller, every 80-100 ms. Bytes 1-2: estimated curvature (same
  scaling). Byte 3, two bits each from bit 1: mechanical system lockout, guidance
  steering system readiness ("machine can execute commands"), steering input
  position, request reset command status. Byte 4 bits 6-8: guidance limit status.
  Byte 5 bits 1-6: exit/reason code, bits 7-8: remote engage switch. Bytes 6-8
  reserved.
* **Sign**: ISO 11783-7 curvature is positive when the vehicle, moving forward,
  turns to the driver's RIGHT (AgIsoStack++; the PVED-CL protocol document:
  "negative curvature values will cause the vehicle to drive left"). rowpilot's
  angles and curvatures are positive LEFT (docs/design.md "Angles"), so the wire
  value is the negative: :func:`wire_curvature_km` / :func:`curvature_1pm_from_wire`
  are the only two places the sign flips. Fields of the wire dataclasses carry
  ``_km_right`` in their names.
* **J1939 identifiers** (29 bits): priority (3), extended data page, data page,
  PDU format (PF), PDU specific (PS), source address. PF < 240 (PDU1, as GSC,
  GMI, Address Claimed and Request) makes PS the destination address (255 =
  global); PF >= 240 (PDU2) makes it part of the PGN.
* **Address claim** (ISO 11783-5 / J1939-81): Address Claimed, PGN 60928
  (0xEE00), priority 6, to the global address, data = the 64-bit NAME
  little-endian; Request, PGN 59904 (0xEA00), data = the requested PGN in 3 bytes
  little-endian. Requests for Address Claimed come from the null address 254.
  Of two nodes claiming one address the lower NAME wins; the loser claims another
  address if its NAME says it can, else it sends "Cannot Claim" (Address Claimed
  from the null address) and stops sending. A claim holds after 250 ms without a
  contest. :class:`AddressClaimer` is that state machine.

Pure: no I/O, every call takes the time it needs. Bad input raises
:class:`~rowpilot.protocol.errors.CanCodecError` naming the field.
"""

from __future__ import annotations

import enum
import math
import pathlib
from dataclasses import dataclass, field
from typing import Final

from rowpilot.protocol.errors import CanCodecError
from rowpilot.protocol.safety import STEERING_LINK_TIMEOUT_S

__all__ = [
    "ADDRESS_CLAIM_PRIORITY",
    "AddressClaimer",
    "ClaimState",
    "CURVATURE_MAX_KM",
    "CURVATURE_MIN_KM",
    "CURVATURE_RAW_MAX",
    "CURVATURE_RAW_ZERO",
    "CURVATURE_RESOLUTION_KM",
    "CurvatureCommandStatus",
    "DBC_PATH",
    "ExitReason",
    "GLOBAL_ADDRESS",
    "GMI_PERIOD_S",
    "GSC_PERIOD_S",
    "GSC_TIMEOUT_S",
    "GUIDANCE_PRIORITY",
    "GuidanceLimitStatus",
    "GuidanceMachineInfo",
    "GuidanceSystemCommand",
    "ISOBUS_BITRATE",
    "IsoName",
    "J1939Frame",
    "J1939Id",
    "MechanicalLockout",
    "NULL_ADDRESS",
    "PGN_ADDRESS_CLAIMED",
    "PGN_GMI",
    "PGN_GSC",
    "PGN_REQUEST",
    "ResetRequest",
    "TwoBit",
    "address_claimed_frame",
    "cannot_claim_frame",
    "curvature_1pm_from_wire",
    "decode_address_claimed",
    "decode_curvature_raw",
    "decode_gmi",
    "decode_gsc",
    "decode_id",
    "decode_request",
    "encode_curvature_raw",
    "encode_gmi",
    "encode_gsc",
    "encode_id",
    "exit_reason_name",
    "gmi_frame",
    "gsc_frame",
    "request_frame",
    "wire_curvature_km",
]

DBC_PATH: Final = pathlib.Path(__file__).with_name("isobus_guidance.dbc")

# -- parameter groups and addresses ---------------------------------------------------------

PGN_GSC: Final = 0xAD00  # 44288 Guidance System Command
PGN_GMI: Final = 0xAC00  # 44032 Guidance Machine Info
PGN_ADDRESS_CLAIMED: Final = 0xEE00  # 60928
PGN_REQUEST: Final = 0xEA00  # 59904
GUIDANCE_PRIORITY: Final = 3
ADDRESS_CLAIM_PRIORITY: Final = 6  # also the Request's default priority
GLOBAL_ADDRESS: Final = 0xFF
NULL_ADDRESS: Final = 0xFE  # "no address": requests before a claim, Cannot Claim
MAX_UNICAST_ADDRESS: Final = 0xFD
ISOBUS_BITRATE: Final = 250_000  # ISO 11783-2

GSC_PERIOD_S: Final = 0.1  # ISO 11783-7: every 100 ms (the PVED-CL accepts faster)
GSC_TIMEOUT_S: Final = STEERING_LINK_TIMEOUT_S  # PVED-CL: no curvature request for 200 ms -> exit
GMI_PERIOD_S: Final = 0.1  # 100 ms (the PVED-CL sends every 80 ms)
CLAIM_CONTENTION_S: Final = 0.25  # ISO 11783-5: a claim holds after 250 ms uncontested
ARBITRARY_ADDRESS_RANGE: Final = range(128, 248)  # self-configurable addresses (J1939-81)

# -- curvature (SPN 5238 estimated; the GSC's commanded curvature has the same scaling) -----

CURVATURE_RESOLUTION_KM: Final = 0.25
CURVATURE_OFFSET_KM: Final = -8032.0
CURVATURE_RAW_MAX: Final = 64255  # 0xFAFF: the top of J1939's valid range for a 2-byte value
CURVATURE_RAW_ZERO: Final = 32128  # 8032 / 0.25
CURVATURE_MIN_KM: Final = CURVATURE_OFFSET_KM
CURVATURE_MAX_KM: Final = CURVATURE_OFFSET_KM + CURVATURE_RAW_MAX * CURVATURE_RESOLUTION_KM  # 8031.75
_RAW_ERROR_MIN: Final = 0xFE00  # J1939: 0xFE00..0xFEFF error indicator
_RAW_NOT_AVAILABLE_MIN: Final = 0xFF00  # 0xFF00..0xFFFF not available
FRAME_LENGTH: Final = 8


class CurvatureCommandStatus(enum.IntEnum):
    """GSC byte 3 bits 1-2: is the guidance system attempting to steer?"""

    NOT_INTENDED = 0
    INTENDED = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class TwoBit(enum.IntEnum):
    """The generic 2-bit J1939 state (readiness, steering input position, remote engage switch)."""

    OFF = 0  # disabled / off / passive
    ON = 1  # enabled / on / active
    ERROR = 2
    NOT_AVAILABLE = 3


class MechanicalLockout(enum.IntEnum):
    """GMI byte 3 bits 1-2 (SPN 5243): a switch with which the operator disables auto-steering."""

    NOT_ACTIVE = 0
    ACTIVE = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class ResetRequest(enum.IntEnum):
    """GMI byte 3 bits 7-8 (SPN 5240): the machine asks the guidance system to go to
    "not intended to steer" before it accepts "intended" again."""

    NOT_REQUIRED = 0
    REQUIRED = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class GuidanceLimitStatus(enum.IntEnum):
    """GMI byte 4 bits 6-8 (SPN 5726): the steering system's present limit."""

    NOT_LIMITED = 0
    OPERATOR_LIMITED = 1  # the request cannot be implemented
    LIMITED_HIGH = 2  # only lower commands change anything
    LIMITED_LOW = 3  # only higher commands change anything
    RESERVED_4 = 4
    RESERVED_5 = 5
    NON_RECOVERABLE_FAULT = 6
    NOT_AVAILABLE = 7


class ExitReason(enum.IntEnum):
    """GMI byte 5 bits 1-6 (SPN 5725): why the machine cannot accept, or last stopped
    accepting, remote commands. Other values (10-19, 27-61: reserved or
    manufacturer-specific) are kept as integers and named by :func:`exit_reason_name`."""

    ALL_CLEAR = 0
    OPERATOR_PRESENCE_NOT_DETECTED = 1
    IMPLEMENT_RELEASED_CONTROL = 2
    OPERATOR_OVERRIDE = 3
    OPERATOR_CONTROL_NOT_IN_VALID_POSITION = 4
    REMOTE_COMMAND_TIMEOUT = 5
    REMOTE_COMMAND_OUT_OF_RANGE = 6
    NOT_CALIBRATED = 7
    OPERATOR_CONTROL_FAULT = 8
    FUNCTION_FAULT = 9
    HYDRAULIC_OIL_LEVEL_TOO_LOW = 20
    HYDRAULIC_OIL_TEMPERATURE_TOO_LOW = 21
    TRANSMISSION_GEAR_DOES_NOT_ALLOW = 22
    VEHICLE_SPEED_TOO_LOW = 23
    VEHICLE_SPEED_TOO_HIGH = 24
    ALTERNATE_GUIDANCE_ACTIVE = 25
    CONTROL_UNIT_IN_DIAGNOSTIC_MODE = 26
    ERROR = 62
    NOT_AVAILABLE = 63


_EXIT_NAMES: Final = {int(e): e.name.lower() for e in ExitReason}


def exit_reason_name(code: int) -> str:
    """The lower-case name of an exit/reason code (``operator_override``), or
    ``exit_code_N`` for a reserved / manufacturer-specific value."""
    return _EXIT_NAMES.get(code, f"exit_code_{code}")


# -- small checks ------------------------------------------------------------------------------


def _frame_bytes(data: bytes, frame: str) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CanCodecError(f"{frame}: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) != FRAME_LENGTH:
        raise CanCodecError(f"{frame}: expected {FRAME_LENGTH} data bytes, got {len(data)}")
    return data


def _check_int(value: int, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CanCodecError(f"{name}: expected an int, got {type(value).__name__}")
    if not low <= value <= high:
        raise CanCodecError(f"{name}: {value} outside {low}..{high}")
    return value


def _enum(cls: type[enum.IntEnum], value: int, name: str) -> enum.IntEnum:
    try:
        return cls(value)
    except ValueError as err:
        raise CanCodecError(f"{name}: {value!r} is not a {cls.__name__}") from err


# -- curvature -----------------------------------------------------------------------------------


def wire_curvature_km(curvature_1pm_left: float) -> float:
    """rowpilot's curvature (1/m, positive LEFT) as ISO 11783-7's (km^-1, positive RIGHT)."""
    return -1000.0 * curvature_1pm_left


def curvature_1pm_from_wire(curvature_km_right: float) -> float:
    """ISO 11783-7's curvature (km^-1, positive RIGHT) as rowpilot's (1/m, positive LEFT)."""
    return -curvature_km_right / 1000.0


def encode_curvature_raw(curvature_km_right: float, name: str = "curvature_km_right") -> int:
    """km^-1 (positive right) -> raw 0..64255, rounded to 0.25 km^-1; outside is an error."""
    if isinstance(curvature_km_right, bool) or not isinstance(curvature_km_right, (int, float)):
        raise CanCodecError(f"{name}: expected a number, got {type(curvature_km_right).__name__}")
    if not (math.isfinite(curvature_km_right) and CURVATURE_MIN_KM <= curvature_km_right <= CURVATURE_MAX_KM):
        raise CanCodecError(f"{name}: {curvature_km_right!r} outside {CURVATURE_MIN_KM}..{CURVATURE_MAX_KM} km^-1")
    return round((curvature_km_right - CURVATURE_OFFSET_KM) / CURVATURE_RESOLUTION_KM)


def decode_curvature_raw(raw: int, name: str = "curvature") -> float | None:
    """Raw -> km^-1 (positive right); None for J1939's "error" (0xFE00..0xFEFF) and
    "not available" (0xFF00..0xFFFF); 0xFB00..0xFDFF (reserved) is an error."""
    _check_int(raw, name, 0, 0xFFFF)
    if raw >= _RAW_ERROR_MIN:
        return None
    if raw > CURVATURE_RAW_MAX:
        raise CanCodecError(f"{name}: raw {raw:#06x} is in J1939's reserved range 0xFB00..0xFDFF")
    return CURVATURE_OFFSET_KM + raw * CURVATURE_RESOLUTION_KM  # exact: 0.25 is a power of two


# -- J1939 identifiers ---------------------------------------------------------------------------


@dataclass(frozen=True)
class J1939Id:
    """A 29-bit identifier's parts. ``pgn`` is the parameter group number (for PDU1,
    PS = 0 in it); ``destination`` is the PDU1 destination address (GLOBAL_ADDRESS
    for PDU2, which has none)."""

    priority: int
    pgn: int
    source: int
    destination: int = GLOBAL_ADDRESS

    def __post_init__(self) -> None:
        _check_int(self.priority, "priority", 0, 7)
        _check_int(self.pgn, "pgn", 0, 0x3FFFF)
        _check_int(self.source, "source address", 0, 0xFF)
        _check_int(self.destination, "destination address", 0, 0xFF)
        pf = (self.pgn >> 8) & 0xFF
        if pf < 240 and self.pgn & 0xFF:
            raise CanCodecError(f"pgn {self.pgn:#x}: a PDU1 PGN (PF < 240) has PS = 0")
        if pf >= 240 and self.destination != GLOBAL_ADDRESS:
            raise CanCodecError(f"pgn {self.pgn:#x}: a PDU2 PGN (PF >= 240) has no destination address")

    @property
    def pdu1(self) -> bool:
        return ((self.pgn >> 8) & 0xFF) < 240


def encode_id(ident: J1939Id) -> int:
    """The 29-bit CAN identifier."""
    ps = ident.destination if ident.pdu1 else ident.pgn & 0xFF
    return (ident.priority << 26) | ((ident.pgn & 0x3FF00) << 8) | (ps << 8) | ident.source


def decode_id(can_id: int) -> J1939Id:
    """A 29-bit identifier's parts (PDU1: PS is the destination, not part of the PGN)."""
    _check_int(can_id, "can_id", 0, (1 << 29) - 1)
    priority = (can_id >> 26) & 0x7
    pf = (can_id >> 16) & 0xFF
    ps = (can_id >> 8) & 0xFF
    page = (can_id >> 24) & 0x3
    source = can_id & 0xFF
    if pf < 240:
        return J1939Id(priority, (page << 16) | (pf << 8), source, ps)
    return J1939Id(priority, (page << 16) | (pf << 8) | ps, source)


@dataclass(frozen=True)
class J1939Frame:
    """An extended data frame: the 29-bit identifier and up to 8 data bytes."""

    can_id: int
    data: bytes

    @property
    def ident(self) -> J1939Id:
        return decode_id(self.can_id)


# -- GSC --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GuidanceSystemCommand:
    """PGN 44288. ``curvature_km_right``: km^-1, positive RIGHT; None only when
    decoded from a frame saying error / not available."""

    curvature_km_right: float | None
    status: CurvatureCommandStatus


def encode_gsc(cmd: GuidanceSystemCommand) -> bytes:
    """8 bytes; a command without a curvature is sent as "not available" (0xFFFF)."""
    status = _enum(CurvatureCommandStatus, int(cmd.status), "status")
    raw = 0xFFFF if cmd.curvature_km_right is None else encode_curvature_raw(cmd.curvature_km_right)
    return bytes((raw & 0xFF, raw >> 8, 0xFC | int(status), 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))


def decode_gsc(data: bytes) -> GuidanceSystemCommand:
    """Reserved bits are not checked: senders differ (AgOpenGPS sends zeros in bytes 4-8)."""
    data = _frame_bytes(data, "GSC")
    raw = data[0] | data[1] << 8
    return GuidanceSystemCommand(decode_curvature_raw(raw, "GSC curvature"), CurvatureCommandStatus(data[2] & 0x03))


# -- GMI --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GuidanceMachineInfo:
    """PGN 44032, every field. ``estimated_curvature_km_right``: km^-1, positive
    RIGHT (None: error / not available). ``exit_reason``: the raw 6-bit code (an
    :class:`ExitReason` value, or a reserved / manufacturer-specific one)."""

    estimated_curvature_km_right: float | None
    lockout: MechanicalLockout = MechanicalLockout.NOT_AVAILABLE
    readiness: TwoBit = TwoBit.NOT_AVAILABLE  # "machine can execute commands"
    steering_input_position: TwoBit = TwoBit.NOT_AVAILABLE
    reset_request: ResetRequest = ResetRequest.NOT_AVAILABLE
    limit_status: GuidanceLimitStatus = GuidanceLimitStatus.NOT_AVAILABLE
    exit_reason: int = ExitReason.NOT_AVAILABLE
    remote_engage_switch: TwoBit = TwoBit.NOT_AVAILABLE


def encode_gmi(info: GuidanceMachineInfo) -> bytes:
    raw = 0xFFFF if info.estimated_curvature_km_right is None else encode_curvature_raw(
        info.estimated_curvature_km_right, "estimated_curvature_km_right")
    byte3 = (int(_enum(MechanicalLockout, int(info.lockout), "lockout"))
             | int(_enum(TwoBit, int(info.readiness), "readiness")) << 2
             | int(_enum(TwoBit, int(info.steering_input_position), "steering_input_position")) << 4
             | int(_enum(ResetRequest, int(info.reset_request), "reset_request")) << 6)
    byte4 = 0x1F | int(_enum(GuidanceLimitStatus, int(info.limit_status), "limit_status")) << 5
    byte5 = (_check_int(int(info.exit_reason), "exit_reason", 0, 63)
             | int(_enum(TwoBit, int(info.remote_engage_switch), "remote_engage_switch")) << 6)
    return bytes((raw & 0xFF, raw >> 8, byte3, byte4, byte5, 0xFF, 0xFF, 0xFF))


def decode_gmi(data: bytes) -> GuidanceMachineInfo:
    """Reserved bits are not checked (the PVED-CL 1.38 sends ones from byte 4 on:
    limit status 7 and exit reason 63, "not available")."""
    data = _frame_bytes(data, "GMI")
    raw = data[0] | data[1] << 8
    return GuidanceMachineInfo(
        estimated_curvature_km_right=decode_curvature_raw(raw, "GMI estimated curvature"),
        lockout=MechanicalLockout(data[2] & 0x03),
        readiness=TwoBit((data[2] >> 2) & 0x03),
        steering_input_position=TwoBit((data[2] >> 4) & 0x03),
        reset_request=ResetRequest((data[2] >> 6) & 0x03),
        limit_status=GuidanceLimitStatus(data[3] >> 5),
        exit_reason=data[4] & 0x3F,
        remote_engage_switch=TwoBit(data[4] >> 6),
    )


def gsc_frame(cmd: GuidanceSystemCommand, source: int, destination: int = GLOBAL_ADDRESS) -> J1939Frame:
    return J1939Frame(encode_id(J1939Id(GUIDANCE_PRIORITY, PGN_GSC, source, destination)), encode_gsc(cmd))


def gmi_frame(info: GuidanceMachineInfo, source: int, destination: int = GLOBAL_ADDRESS) -> J1939Frame:
    return J1939Frame(encode_id(J1939Id(GUIDANCE_PRIORITY, PGN_GMI, source, destination)), encode_gmi(info))


# -- NAME and address claim -------------------------------------------------------------------------

_NAME_FIELDS: Final = (
    # (field, first bit, width): ISO 11783-5 / J1939-81, bit 0 = LSB of the 64-bit NAME
    ("identity_number", 0, 21),
    ("manufacturer_code", 21, 11),
    ("ecu_instance", 32, 3),
    ("function_instance", 35, 5),
    ("function", 40, 8),
    # bit 48 reserved (zero)
    ("device_class", 49, 7),
    ("device_class_instance", 56, 4),
    ("industry_group", 60, 3),
    ("self_configurable", 63, 1),
)


@dataclass(frozen=True, order=False)
class IsoName:
    """The 64-bit NAME of a control function. Of two claims for one address the
    numerically LOWER NAME wins. Defaults: agriculture (industry group 2), a
    self-declared identity; ``function`` 23 is "vehicle navigation" in the common
    function list; ``self_configurable`` False: rowpilot keeps the address the
    steering controller is mapped to, or none."""

    identity_number: int = 0x0A0F1  # arbitrary, per vehicle: set it in the config
    manufacturer_code: int = 0  # none assigned to rowpilot (0 is "reserved": see docs/isobus.md)
    ecu_instance: int = 0
    function_instance: int = 0
    function: int = 23
    device_class: int = 0
    device_class_instance: int = 0
    industry_group: int = 2
    self_configurable: bool = False

    def __post_init__(self) -> None:
        for name, _, width in _NAME_FIELDS:
            value = int(getattr(self, name))
            _check_int(value, f"NAME {name}", 0, (1 << width) - 1)

    @property
    def value(self) -> int:
        out = 0
        for name, start, _ in _NAME_FIELDS:
            out |= int(getattr(self, name)) << start
        return out

    def to_bytes(self) -> bytes:
        return self.value.to_bytes(8, "little")

    @classmethod
    def from_value(cls, value: int) -> IsoName:
        _check_int(value, "NAME", 0, (1 << 64) - 1)
        if value >> 48 & 1:
            raise CanCodecError("NAME: reserved bit 48 is set")
        parts = {name: (value >> start) & ((1 << width) - 1) for name, start, width in _NAME_FIELDS}
        parts["self_configurable"] = bool(parts["self_configurable"])
        return cls(**parts)

    @classmethod
    def from_bytes(cls, data: bytes) -> IsoName:
        return cls.from_value(int.from_bytes(_frame_bytes(data, "NAME"), "little"))


def address_claimed_frame(name: IsoName, address: int) -> J1939Frame:
    _check_int(address, "address", 0, MAX_UNICAST_ADDRESS)
    return J1939Frame(encode_id(J1939Id(ADDRESS_CLAIM_PRIORITY, PGN_ADDRESS_CLAIMED, address)), name.to_bytes())


def cannot_claim_frame(name: IsoName) -> J1939Frame:
    """Address Claimed from the null address: this node has no address and sends nothing else."""
    return J1939Frame(encode_id(J1939Id(ADDRESS_CLAIM_PRIORITY, PGN_ADDRESS_CLAIMED, NULL_ADDRESS)), name.to_bytes())


def decode_address_claimed(data: bytes) -> IsoName:
    return IsoName.from_bytes(data)


def request_frame(pgn: int, source: int = NULL_ADDRESS, destination: int = GLOBAL_ADDRESS) -> J1939Frame:
    """A Request (PGN 59904) for ``pgn``: 3 data bytes, little-endian."""
    _check_int(pgn, "requested pgn", 0, 0x3FFFF)
    return J1939Frame(encode_id(J1939Id(ADDRESS_CLAIM_PRIORITY, PGN_REQUEST, source, destination)),
                      pgn.to_bytes(3, "little"))


def decode_request(data: bytes) -> int:
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) < 3:
        raise CanCodecError("Request: expected at least 3 data bytes")
    return int.from_bytes(bytes(data[:3]), "little")


class ClaimState(str, enum.Enum):
    UNCLAIMED = "unclaimed"  # not started
    REQUESTED = "requested"  # asked who is there; listening for their claims
    CLAIMING = "claiming"  # our claim is out; 250 ms for a contest
    CLAIMED = "claimed"  # the address is ours: sending is allowed
    LOST = "lost"  # lost a contest and cannot move: this node sends nothing but Cannot Claim


@dataclass
class AddressClaimer:
    """ISO 11783-5 address claiming for one control function (pure: time passed in,
    frames to send returned).

    :meth:`start` requests Address Claimed from everyone; after 250 ms the preferred
    address is claimed unless a lower NAME holds it (then another one from
    128..247 if the NAME is self-configurable, else Cannot Claim); the claim holds
    after another 250 ms without a contest. A later claim of our address by a lower
    NAME takes it from us at once (moving or losing, as above); by a higher NAME it
    is answered with our claim again. Requests for Address Claimed (global or to
    us) are answered. :attr:`can_send` is True only while the address is held.
    """

    name: IsoName
    preferred: int
    contention_s: float = CLAIM_CONTENTION_S
    state: ClaimState = ClaimState.UNCLAIMED
    address: int | None = None  # the address being claimed or held
    others: dict[int, int] = field(default_factory=dict)  # address -> NAME value of every other claim seen
    lost_to: int | None = None  # the NAME that took our address (LOST)
    _since: float = 0.0

    def __post_init__(self) -> None:
        _check_int(self.preferred, "preferred address", 0, MAX_UNICAST_ADDRESS)

    @property
    def can_send(self) -> bool:
        return self.state is ClaimState.CLAIMED

    @property
    def source(self) -> int:
        """The address frames go out from: ours once claimed, else the null address."""
        return self.address if self.address is not None and self.state is not ClaimState.LOST else NULL_ADDRESS

    def start(self, now: float) -> list[J1939Frame]:
        """(Re)start claiming, e.g. on every (re)connection: nothing seen before counts."""
        self.state = ClaimState.REQUESTED
        self.address = None
        self.lost_to = None
        self.others.clear()
        self._since = now
        return [request_frame(PGN_ADDRESS_CLAIMED)]

    def poll(self, now: float) -> list[J1939Frame]:
        """Advance the timers."""
        if self.state is ClaimState.REQUESTED and now - self._since >= self.contention_s:
            return self._claim(self.preferred, now)
        if self.state is ClaimState.CLAIMING and now - self._since >= self.contention_s:
            self.state = ClaimState.CLAIMED
        return []

    def on_frame(self, can_id: int, data: bytes, now: float) -> list[J1939Frame]:
        """A received extended frame; returns what to answer (often nothing)."""
        try:
            ident = decode_id(can_id)
        except CanCodecError:
            return []
        if ident.pgn == PGN_REQUEST and ident.destination in (GLOBAL_ADDRESS, self.address):
            try:
                requested = decode_request(data)
            except CanCodecError:
                return []
            if requested != PGN_ADDRESS_CLAIMED:
                return []
            if self.state in (ClaimState.CLAIMING, ClaimState.CLAIMED) and self.address is not None:
                return [address_claimed_frame(self.name, self.address)]
            if self.state is ClaimState.LOST:
                return [cannot_claim_frame(self.name)]
            return []
        if ident.pgn != PGN_ADDRESS_CLAIMED or ident.source == NULL_ADDRESS:
            return []
        try:
            theirs = IsoName.from_bytes(data).value
        except CanCodecError:
            return []
        if theirs == self.name.value:
            return []  # our own claim echoed (or a copy of this node: nothing to decide)
        self.others[ident.source] = theirs
        if ident.source != self.address or self.state not in (ClaimState.CLAIMING, ClaimState.CLAIMED):
            return []
        if self.name.value < theirs:
            return [address_claimed_frame(self.name, self.address)]  # we win: say so again
        return self._lose_or_move(theirs, now)

    def _claim(self, address: int, now: float) -> list[J1939Frame]:
        holder = self.others.get(address)
        if holder is not None and holder < self.name.value:
            return self._lose_or_move(holder, now)
        self.state = ClaimState.CLAIMING
        self.address = address
        self._since = now
        return [address_claimed_frame(self.name, address)]

    def _lose_or_move(self, winner: int, now: float) -> list[J1939Frame]:
        if self.name.self_configurable:
            for candidate in ARBITRARY_ADDRESS_RANGE:
                if candidate != self.address and candidate not in self.others:
                    self.state = ClaimState.CLAIMING
                    self.address = candidate
                    self._since = now
                    return [address_claimed_frame(self.name, candidate)]
        self.state = ClaimState.LOST
        self.lost_to = winner
        return [cannot_claim_frame(self.name)]
