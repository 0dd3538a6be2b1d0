"""Byte codec for the wheeled steering ECU's CAN frames (0x005 host->ECU, 0x006 ECU->host).

Spec: docs/paper-wheeled-steering.md, "CAN protocol" (Yang et al., Trans. CSAM
2020, 51(8)). Standard 11-bit frames, 500 kbit/s, 50 Hz both ways, 8 data bytes.

Frame 0x005 follows the paper's byte table plus the spec's **Decisions** (the paper
gives no byte encoding): Data[0] mode, Data[1..4] reserved (zero), Data[5..6] target
wheel angle as big-endian uint16 raw = round((angle_deg + 40) / 0.1) (0..800),
Data[7] angular-speed code 1..255 mapped linearly onto 0.157..0.576 rad/s.
:class:`HostCommand` keeps the raw code (``rate_code``; ``rate_radps`` converts); the
DBC's signal ``TargetRate`` gives the same bits in rad/s, factor (0.576 - 0.157) / 254
and offset 0.157 minus one step, so cantools and :func:`rate_code_to_radps` agree.

Frame 0x006 is not in the paper; rowpilot defines it (see docs/protocol-can.md and
protocol/steering_ecu.dbc, which describe the same bits):

    Data[0]   bits 7..4 ECU mode (EcuMode)         bits 3..0 rolling counter
    Data[1..3] 24-bit big-endian word:  bits 23..14 wheel angle raw (10 bits, 0..800)
                                        bits 13..0  column torque, mV (signed 14 bits)
    Data[4]   motor current, 0.5 A/bit, 0..127.5 A
    Data[5]   board temperature, 1 degC/bit, offset -40 (-40..215 degC)
    Data[6]   supply voltage, 0.1 V/bit, 0..25.5 V
    Data[7]   bit 7 clutch closed, bits 6..5 reserved (zero), bits 4..0 EcuFault

Everything the spec asks for does not fit byte-aligned in 8 bytes (a full uint16
angle plus int16 torque leave 32 bits for eight more fields), so the angle keeps its
0x005 scaling in the 10 bits it needs and the torque gets 14 bits (+-8191 mV raw,
+-5000 mV valid: the 0-5 V sensor about any zero point).

Pure: no I/O. Every bad input raises :class:`~protocol.errors.CanCodecError` naming
the field; nothing else escapes the decoders.
"""

from __future__ import annotations

import enum
import math
import pathlib
from dataclasses import dataclass
from typing import Final

from rowpilot.protocol.errors import CanCodecError
from rowpilot.protocol.safety import STEERING_LINK_TIMEOUT_S

# -- bus parameters (spec "CAN protocol") -----------------------------------------------

HOST_TO_ECU_ID: Final = 0x005
ECU_TO_HOST_ID: Final = 0x006
BITRATE_DEFAULT: Final = 500_000
PERIOD_S: Final = 0.02  # 50 Hz both directions
ECU_TIMEOUT_S: Final = STEERING_LINK_TIMEOUT_S  # spec: no frame for > 200 ms -> ECU leaves auto, alarms
FRAME_LENGTH: Final = 8

DBC_PATH: Final = pathlib.Path(__file__).with_name("steering_ecu.dbc")

# -- wheel angle (spec Decision: uint16 BE, raw = round((angle + 40) / 0.1)) -----------

ANGLE_MIN_DEG: Final = -40.0  # right
ANGLE_MAX_DEG: Final = 40.0  # left (positive steers left)
ANGLE_RESOLUTION_DEG: Final = 0.1
ANGLE_RAW_MAX: Final = 800

# -- angular speed (spec Decision: w(n) = 0.157 + (n - 1) * (0.576 - 0.157) / 254) ---

RATE_MIN_RADPS: Final = 0.157  # code 1
RATE_MAX_RADPS: Final = 0.576  # code 255
RATE_CODE_MIN: Final = 1
RATE_CODE_MAX: Final = 255
_RATE_STEPS: Final = RATE_CODE_MAX - RATE_CODE_MIN  # 254 intervals

# -- 0x006 physical ranges (rowpilot's Decision; see module docstring) ----------------

TORQUE_MIN_MV: Final = -5000.0
TORQUE_MAX_MV: Final = 5000.0
MOTOR_CURRENT_RESOLUTION_A: Final = 0.5
MOTOR_CURRENT_MAX_A: Final = 127.5  # motor rated 25 A, stalls above 50 A: 2.5x headroom
BOARD_TEMP_OFFSET_C: Final = -40.0
BOARD_TEMP_MIN_C: Final = -40.0
BOARD_TEMP_MAX_C: Final = 215.0
SUPPLY_RESOLUTION_V: Final = 0.1
SUPPLY_MAX_V: Final = 25.5  # 12 V battery; 24 V systems still fit
COUNTER_MODULO: Final = 16

_TORQUE_BITS: Final = 14
_ANGLE_BITS: Final = 10
_CLUTCH_BIT: Final = 0x80
_RESERVED_STATUS_BITS: Final = 0x60


class EcuMode(enum.IntEnum):
    """The mode byte/nibble. 0x005 may carry only MANUAL or AUTO (the paper's values).

    FAULT is reported on 0x006 only: the ECU has a fault that keeps it out of auto
    (clutch open, motor disabled); the fault bits say which. A comms timeout on its
    own is reported as MANUAL with COMMS_TIMEOUT set (the paper: "go to manual").
    """

    MANUAL = 0
    AUTO = 2
    FAULT = 3


_HOST_MODES: Final = frozenset({EcuMode.MANUAL, EcuMode.AUTO})
_STATUS_MODES: Final = frozenset(EcuMode)


class EcuFault(enum.IntFlag):
    """Fault/alarm bits of 0x006 Data[7] bits 4..0 (bits 6..5 reserved, must be zero)."""

    NONE = 0
    COMMS_TIMEOUT = 0x01  # no 0x005 for > 200 ms (spec ECU rule)
    DRIVER_OVERRIDE = 0x02  # column torque beyond +-800 mV in auto (spec "Driver override")
    OVER_CURRENT = 0x04  # motor current beyond the ECU's limit (stall > 50 A)
    OVER_TEMPERATURE = 0x08  # board NTC beyond the ECU's limit
    SENSOR_FAULT = 0x10  # wheel-angle or torque sensor out of its electrical range


_KNOWN_FAULTS: Final = int(
    EcuFault.COMMS_TIMEOUT
    | EcuFault.DRIVER_OVERRIDE
    | EcuFault.OVER_CURRENT
    | EcuFault.OVER_TEMPERATURE
    | EcuFault.SENSOR_FAULT
)


def fault_names(faults: EcuFault) -> tuple[str, ...]:
    """Lower-case names of the set fault bits, in bit order (for steer/status ``faults``)."""
    # Iterating a Flag yields only its single-bit members (NONE is skipped).
    return tuple(f.name.lower() for f in EcuFault if f in faults)


# -- small checks -----------------------------------------------------------------------


def _frame_bytes(data: bytes, frame: str) -> bytes:
    """The frame's data as bytes, exactly FRAME_LENGTH long."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CanCodecError(f"{frame}: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) != FRAME_LENGTH:
        raise CanCodecError(f"{frame}: expected {FRAME_LENGTH} data bytes, got {len(data)}")
    return data


def _check_real(value: float, field: str, low: float, high: float) -> float:
    """A finite number within [low, high]; out of range is an error, never clamped."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CanCodecError(f"{field}: expected a number, got {type(value).__name__}")
    if not math.isfinite(value) or not low <= value <= high:
        raise CanCodecError(f"{field}: {value!r} outside {low}..{high}")
    return float(value)


def _check_int(value: int, field: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CanCodecError(f"{field}: expected an int, got {type(value).__name__}")
    if not low <= value <= high:
        raise CanCodecError(f"{field}: {value} outside {low}..{high}")
    return value


# -- angle ------------------------------------------------------------------------------


def encode_angle_raw(angle_deg: float, field: str = "angle_deg") -> int:
    """Wheel angle (deg, positive left) -> raw 0..800 (spec Decision).

    ``field`` names the value in the error message (e.g. "target_angle_deg").
    """
    angle = _check_real(angle_deg, field, ANGLE_MIN_DEG, ANGLE_MAX_DEG)
    return round((angle - ANGLE_MIN_DEG) / ANGLE_RESOLUTION_DEG)


def decode_angle_raw(raw: int) -> float:
    """Raw 0..800 -> wheel angle in degrees; raw > 800 is invalid (spec Decision)."""
    _check_int(raw, "angle raw", 0, ANGLE_RAW_MAX)
    # Rounded onto the 0.1 deg grid so 0.1 reads 0.1, not 0.10000000000000142.
    return round(ANGLE_MIN_DEG + raw * ANGLE_RESOLUTION_DEG, 1)


# -- angular speed: the ONE place the code <-> rad/s mapping lives ---------------------


def rate_code_to_radps(code: int) -> float:
    """Data[7] code 1..255 -> wheel angular speed in rad/s (spec Decision, linear).

    The paper also mentions an internal level f(n) = round(0.13 n) and a measured
    0.581 rad/s at top motor speed; rowpilot uses only the documented linear range.
    """
    _check_int(code, "rate_code", RATE_CODE_MIN, RATE_CODE_MAX)
    return RATE_MIN_RADPS + (code - RATE_CODE_MIN) * (RATE_MAX_RADPS - RATE_MIN_RADPS) / _RATE_STEPS


def radps_to_rate_code(rate_radps: float) -> int:
    """Nearest code for a requested angular speed, clamped into 1..255.

    Requests below 0.157 rad/s get code 1 and above 0.576 rad/s get 255: the ECU
    cannot go slower or faster. (The paper's 0.096 rad/s test is below the range and
    would run at 0.157 rad/s.) A negative or non-finite speed is a caller bug.
    """
    if isinstance(rate_radps, bool) or not isinstance(rate_radps, (int, float)):
        raise CanCodecError(f"rate_radps: expected a number, got {type(rate_radps).__name__}")
    if not math.isfinite(rate_radps) or rate_radps < 0.0:
        raise CanCodecError(f"rate_radps: {rate_radps!r} is not a finite speed >= 0")
    clamped = min(max(float(rate_radps), RATE_MIN_RADPS), RATE_MAX_RADPS)
    steps = (clamped - RATE_MIN_RADPS) * _RATE_STEPS / (RATE_MAX_RADPS - RATE_MIN_RADPS)
    return min(max(RATE_CODE_MIN + round(steps), RATE_CODE_MIN), RATE_CODE_MAX)


# -- frame 0x005: host -> ECU -----------------------------------------------------------


@dataclass(frozen=True)
class HostCommand:
    """What the host asks of the ECU (frame 0x005)."""

    mode: EcuMode
    target_angle_deg: float
    rate_code: int

    @property
    def rate_radps(self) -> float:
        return rate_code_to_radps(self.rate_code)


def ecu_requested_mode(data0: int) -> EcuMode:
    """How the ECU itself reads 0x005 Data[0]: only 0x02 means auto (spec ECU rules).

    Any other byte opens the clutch and disables the motor. Use this to emulate the
    ECU; :func:`decode_host_command` is stricter and rejects bytes other than 0 or 2.
    """
    return EcuMode.AUTO if data0 == EcuMode.AUTO else EcuMode.MANUAL


def encode_host_command(cmd: HostCommand) -> bytes:
    """HostCommand -> the 8 data bytes of frame 0x005 (Data[1..4] zero)."""
    if cmd.mode not in _HOST_MODES or isinstance(cmd.mode, bool):
        raise CanCodecError(f"0x005 mode: {cmd.mode!r} is not MANUAL (0) or AUTO (2)")
    raw_angle = encode_angle_raw(cmd.target_angle_deg, "target_angle_deg")
    code = _check_int(cmd.rate_code, "rate_code", RATE_CODE_MIN, RATE_CODE_MAX)
    return bytes((int(cmd.mode), 0, 0, 0, 0)) + raw_angle.to_bytes(2, "big") + bytes((code,))


def decode_host_command(data: bytes) -> HostCommand:
    """The 8 data bytes of frame 0x005 -> HostCommand, range-checked.

    The ECU treats any mode byte other than 2 as "leave auto" (see
    :func:`ecu_requested_mode`); this decoder reports anything but 0 or 2 as an
    error so a host bug is visible. Reserved Data[1..4] are ignored, as the ECU does.
    """
    data = _frame_bytes(data, "0x005")
    if data[0] not in _HOST_MODES:
        raise CanCodecError(f"0x005 mode (Data[0]): 0x{data[0]:02X} is not 0x00 or 0x02")
    raw_angle = int.from_bytes(data[5:7], "big")
    if raw_angle > ANGLE_RAW_MAX:
        raise CanCodecError(f"0x005 target angle (Data[5..6]): raw {raw_angle} > {ANGLE_RAW_MAX}")
    if data[7] < RATE_CODE_MIN:
        raise CanCodecError("0x005 rate code (Data[7]): 0 is invalid (1..255)")
    return HostCommand(EcuMode(data[0]), decode_angle_raw(raw_angle), data[7])


# -- frame 0x006: ECU -> host -----------------------------------------------------------


@dataclass(frozen=True)
class EcuStatus:
    """What the ECU reports (frame 0x006). ``counter`` rolls 0..15, +1 per frame."""

    mode: EcuMode
    wheel_angle_deg: float
    torque_mv: float
    motor_current_a: float
    board_temp_c: float
    supply_v: float
    clutch_closed: bool
    faults: EcuFault
    counter: int


def next_counter(counter: int) -> int:
    """The counter the ECU sends in its next 0x006 frame."""
    return (_check_int(counter, "counter", 0, COUNTER_MODULO - 1) + 1) % COUNTER_MODULO


def counter_step(previous: int, current: int) -> int:
    """Frames advanced between two received counters: 1 normal, 0 frozen ECU
    (same frame content repeated), 2..15 frames lost on the way."""
    _check_int(previous, "previous counter", 0, COUNTER_MODULO - 1)
    _check_int(current, "counter", 0, COUNTER_MODULO - 1)
    return (current - previous) % COUNTER_MODULO


def _encode_torque_raw(torque_mv: float) -> int:
    """Signed mV -> 14-bit two's complement."""
    raw = round(_check_real(torque_mv, "torque_mv", TORQUE_MIN_MV, TORQUE_MAX_MV))
    return raw & ((1 << _TORQUE_BITS) - 1)


def _decode_torque_raw(raw: int) -> float:
    value = raw - (1 << _TORQUE_BITS) if raw & (1 << (_TORQUE_BITS - 1)) else raw
    if not TORQUE_MIN_MV <= value <= TORQUE_MAX_MV:
        raise CanCodecError(
            f"0x006 torque (Data[2] bits 5..0, Data[3]): {value} mV outside +-{TORQUE_MAX_MV:g}"
        )
    return float(value)


def _status_flags(status: EcuStatus) -> int:
    if not isinstance(status.clutch_closed, bool):
        kind = type(status.clutch_closed).__name__
        raise CanCodecError(f"clutch_closed: expected a bool, got {kind}")
    faults = status.faults
    if isinstance(faults, bool) or not isinstance(faults, int) or int(faults) & ~_KNOWN_FAULTS:
        raise CanCodecError(f"faults: {faults!r} has bits outside 0x{_KNOWN_FAULTS:02X}")
    return (_CLUTCH_BIT if status.clutch_closed else 0) | int(faults)


def encode_ecu_status(status: EcuStatus) -> bytes:
    """EcuStatus -> the 8 data bytes of frame 0x006.

    Physical values are rounded to the field's resolution; out-of-range values raise
    (never clamped), so an emulator must saturate its readings itself, e.g. at
    MOTOR_CURRENT_MAX_A, as real ECU firmware would.
    """
    if status.mode not in _STATUS_MODES or isinstance(status.mode, bool):
        raise CanCodecError(f"0x006 mode: {status.mode!r} is not an EcuMode")
    counter = _check_int(status.counter, "counter", 0, COUNTER_MODULO - 1)
    angle_raw = encode_angle_raw(status.wheel_angle_deg, "wheel_angle_deg")
    word = (angle_raw << _TORQUE_BITS) | _encode_torque_raw(status.torque_mv)
    current = _check_real(status.motor_current_a, "motor_current_a", 0.0, MOTOR_CURRENT_MAX_A)
    temp = _check_real(status.board_temp_c, "board_temp_c", BOARD_TEMP_MIN_C, BOARD_TEMP_MAX_C)
    supply = _check_real(status.supply_v, "supply_v", 0.0, SUPPLY_MAX_V)
    data0 = (int(status.mode) << 4) | counter
    data4_to_7 = (
        round(current / MOTOR_CURRENT_RESOLUTION_A),
        round(temp - BOARD_TEMP_OFFSET_C),
        round(supply / SUPPLY_RESOLUTION_V),
        _status_flags(status),
    )
    return bytes((data0,)) + word.to_bytes(3, "big") + bytes(data4_to_7)


def decode_ecu_status(data: bytes) -> EcuStatus:
    """The 8 data bytes of frame 0x006 -> EcuStatus, range-checked.

    Reserved bits (Data[7] bits 6..5) must be zero: a sender that sets them speaks
    another version of this frame, and the host must not guess what they mean (a
    rejected status ages out and the supervisor's 200 ms deadline trips to manual).
    """
    data = _frame_bytes(data, "0x006")
    mode_nibble = data[0] >> 4
    if mode_nibble not in _STATUS_MODES:
        raise CanCodecError(f"0x006 mode (Data[0] bits 7..4): {mode_nibble} is not 0, 2 or 3")
    word = int.from_bytes(data[1:4], "big")
    angle_raw = word >> _TORQUE_BITS
    if angle_raw > ANGLE_RAW_MAX:
        raise CanCodecError(
            f"0x006 wheel angle (Data[1], Data[2] bits 7..6): raw {angle_raw} > {ANGLE_RAW_MAX}"
        )
    if data[7] & _RESERVED_STATUS_BITS:
        raise CanCodecError(f"0x006 flags (Data[7]): reserved bits set in 0x{data[7]:02X}")
    return EcuStatus(
        mode=EcuMode(mode_nibble),
        wheel_angle_deg=decode_angle_raw(angle_raw),
        torque_mv=_decode_torque_raw(word & ((1 << _TORQUE_BITS) - 1)),
        motor_current_a=data[4] * MOTOR_CURRENT_RESOLUTION_A,
        board_temp_c=data[5] + BOARD_TEMP_OFFSET_C,
        supply_v=round(data[6] * SUPPLY_RESOLUTION_V, 1),
        clutch_closed=bool(data[7] & _CLUTCH_BIT),
        faults=EcuFault(data[7] & _KNOWN_FAULTS),
        counter=data[0] & 0x0F,
    )
