"""RS232 frame codec between the navigation computer and the tracked sprayer's
steering controller (an ATmega128 in Xiong et al. 2017).

The paper gives no frame format (docs/paper-orchard-navigation.md, "RS232 link"), so
rowpilot defines one; docs/protocol-rs232.md is its reference. In short::

    AA 55 | LEN | TYPE | SEQ | PAYLOAD (LEN bytes) | CRC16 (big-endian)

CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR) over
LEN..PAYLOAD. All multi-byte fields are big-endian scaled integers. There is no
byte stuffing: the receiver validates the header, the length and the CRC and,
after any failure, resynchronises on the next SYNC pair, so a corrupted frame
costs only itself.

Three messages:

* :class:`SteerSetpoint` (host -> controller): the paper's desired steering
  angle θ1 = Δψ (a heading change), optionally the absolute target heading so
  the controller can close its heading PID on the compass, and a flow limit.
* :class:`ValveCommand` (host -> controller): direct valve drive, for when the
  host runs the heading loop itself.
* :class:`ControllerStatus` (controller -> host): mode, compass heading, valve
  state, air pressure, pump, clutch pull, fault bits and counters.

:func:`encode_frame` builds a frame (range-checked, errors name the field);
:func:`decode_frame` strictly decodes exactly one frame; :class:`SerialFramer` is
the sans-IO stream parser the serial bridge feeds with whatever ``read()``
returned. It never raises, counts what it drops, and keeps a bounded buffer.

Pure: no I/O here (the bridge owns pyserial).
"""

from __future__ import annotations

import binascii
import dataclasses
import enum
import math
import struct
from dataclasses import dataclass
from typing import Final, TypeAlias, TypeVar

from rowpilot.protocol.errors import SerialFrameError
from rowpilot.protocol.safety import STEERING_LINK_TIMEOUT_S

# -- framing constants ---------------------------------------------------------------

SYNC: Final = b"\xaa\x55"
"""Two SYNC bytes open every frame (0xAA 0x55: alternating bits, rare in idle noise)."""

HEADER_SIZE: Final = 5
"""SYNC (2) + LEN + TYPE + SEQ."""

CRC_SIZE: Final = 2
MAX_PAYLOAD_SIZE: Final = 32
"""Largest LEN accepted. Small on purpose: a false SYNC in line noise makes the
receiver wait for at most ``MAX_FRAME_SIZE`` bytes before the CRC rejects it."""

MAX_FRAME_SIZE: Final = HEADER_SIZE + MAX_PAYLOAD_SIZE + CRC_SIZE
SEQ_MODULO: Final = 256

# -- link settings (docs/protocol-rs232.md, "Serial settings and rates") ------------------

DEFAULT_BAUD_RATE: Final = 115200
"""8 data bits, no parity, 1 stop bit (8N1)."""

PAPER_COMMAND_RATE_HZ: Final = 10.0
"""The paper's navigation controller sends the desired angle at 10 Hz (the minimum)."""

DEFAULT_COMMAND_RATE_HZ: Final = 50.0
"""rowpilot sends at the steer/command rate so one lost frame does not trip the timeout."""

COMMS_TIMEOUT_S: Final = STEERING_LINK_TIMEOUT_S
"""Controller drops to MANUAL without a valid host frame for this long (same 200 ms
as the wheeled ECU, docs/design.md "Safety rules")."""

LOW_AIR_PRESSURE_MPA: Final = 0.15
"""The cylinders need more than 0.15 MPa (paper); below it LOW_AIR_PRESSURE is set."""

OVERPRESSURE_MPA: Final = 0.65
"""Decision: the pressure switch stops the pump at 0.55 MPa (paper); above 0.65 MPa the
switch has failed and only the relief valve is left, so OVERPRESSURE is set."""

# -- wire enums -------------------------------------------------------------------------


class MessageType(enum.IntEnum):
    """TYPE byte. High bit set: controller -> host."""

    STEER_SETPOINT = 0x01
    VALVE_COMMAND = 0x02
    CONTROLLER_STATUS = 0x81


class ControllerMode(enum.IntEnum):
    """Steering mode on the wire (names match :class:`protocol.messages.Mode`)."""

    MANUAL = 0
    AUTO = 1


class ValveSide(enum.IntEnum):
    """Which 5/2 solenoid valve is energised, i.e. which clutch cylinder pulls.

    LEFT pulls the left steering clutch: the left track stops and the vehicle
    pivots left about it (heading decreases). RIGHT is the mirror image.
    Names match :class:`protocol.messages.ValveDirection`.
    """

    NONE = 0
    LEFT = 1
    RIGHT = 2


class ControllerFault(enum.IntFlag):
    """Fault bits of :class:`ControllerStatus` (16 bits on the wire).

    Unknown bits from newer firmware are kept (IntFlag's KEEP boundary), not
    dropped: any nonzero value is a fault to the supervisor.
    """

    NONE = 0
    COMMS_TIMEOUT = 0x0001
    LOW_AIR_PRESSURE = 0x0002
    COMPASS_FAULT = 0x0004
    VALVE_FAULT = 0x0008
    OVERPRESSURE = 0x0010


# -- messages ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SteerSetpoint:
    """Host -> controller: the desired steering angle (paper: θ1 = Δψ).

    ``heading_change_deg`` is ψ2 - ψ1 in the compass convention: positive is
    clockwise, a right turn. That is the OPPOSITE sign of rowpilot's
    ``angle_deg`` (positive left); convert with :func:`heading_change_from_angle_deg`.
    Resolution 0.01°, range ±180°.

    ``target_heading_deg`` (0..360, 0.01°; 360 is sent as 0) is the absolute
    desired heading ψ2. When present the controller closes its heading PID on it
    directly; when None the controller takes the heading at reception as ψ1.
    ``max_flow_pct`` caps the proportional valve (turn speed), 0.1 % resolution.
    """

    mode: ControllerMode
    heading_change_deg: float
    target_heading_deg: float | None = None
    max_flow_pct: float = 100.0


@dataclass(frozen=True)
class ValveCommand:
    """Host -> controller: drive the valves directly (host runs the heading PID).

    ``flow_pct`` (0..100, 0.1 % resolution) is the proportional valve opening;
    with ``direction`` NONE the controller keeps both 5/2 valves off whatever
    ``flow_pct`` says.
    """

    mode: ControllerMode
    direction: ValveSide
    flow_pct: float


@dataclass(frozen=True)
class ControllerStatus:
    """Controller -> host: what the steering controller measures and does.

    ``heading_deg`` is the compass heading (0..360, 0.01°), None when the
    controller has no valid compass reading. ``air_pressure_mpa`` has 0.001 MPa
    resolution over 0..1 MPa. ``left_clutch_pull_pct``/``right_clutch_pull_pct``
    (0 = clutch engaged, 100 = track fully disconnected; 1 % resolution) are None
    where no position sensor is fitted. ``echo_seq`` is the SEQ of the last valid
    host frame the controller accepted; ``loop_counter`` counts the controller's
    control-loop iterations (mod 256), so a hung loop behind a live UART shows.
    """

    mode: ControllerMode
    heading_deg: float | None
    left_valve_on: bool
    right_valve_on: bool
    flow_pct: float
    air_pressure_mpa: float
    pump_on: bool
    faults: ControllerFault = ControllerFault.NONE
    left_clutch_pull_pct: float | None = None
    right_clutch_pull_pct: float | None = None
    echo_seq: int = 0
    loop_counter: int = 0


Message: TypeAlias = SteerSetpoint | ValveCommand | ControllerStatus


@dataclass(frozen=True)
class Frame:
    """One decoded frame: the sender's sequence number and the message."""

    seq: int
    message: Message


@dataclass(frozen=True)
class FramerStats:
    """What a :class:`SerialFramer` has dropped (and delivered) since it was made.

    ``crc_errors``: complete candidates whose CRC failed. ``bad_length``: a SYNC
    followed by LEN above MAX_PAYLOAD_SIZE (a false SYNC). ``truncated``:
    incomplete candidates abandoned because a complete valid frame started
    inside them. ``unknown_type``: CRC-valid frames of a TYPE we do not know.
    ``bad_payload``: CRC-valid frames of a known TYPE whose payload does not
    decode (wrong size for the TYPE, or a field out of range).

    Every byte fed ends up in exactly one place: a CRC-valid frame (``frames_ok``,
    ``unknown_type`` or ``bad_payload``), ``garbage_bytes`` (noise, CRC
    failures, false SYNCs, abandoned truncated frames), or the pending buffer.
    """

    frames_ok: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0
    unknown_type: int = 0
    bad_length: int = 0
    bad_payload: int = 0
    truncated: int = 0


@dataclass(slots=True)
class _Counts:
    """The framer's private running counters (snapshotted into FramerStats)."""

    frames_ok: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0
    unknown_type: int = 0
    bad_length: int = 0
    bad_payload: int = 0
    truncated: int = 0


def heading_change_from_angle_deg(angle_deg: float) -> float:
    """rowpilot's heading change (positive left, docs/design.md "Angles") to the wire's
    Δψ (positive clockwise, the paper's ψ2 - ψ1)."""
    return -angle_deg


def seq_gap(previous_seq: int, seq: int) -> int:
    """How many frames were lost between two consecutive received SEQ values."""
    return (seq - previous_seq - 1) % SEQ_MODULO


# -- CRC ----------------------------------------------------------------------------------


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no final XOR.

    ``binascii.crc_hqx`` is exactly that polynomial, unreflected, from a given
    initial value (check value of b"123456789" is 0x29B1). On the ATmega128,
    avr-libc's ``_crc_xmodem_update`` started at 0xFFFF computes the same.
    """
    return binascii.crc_hqx(data, 0xFFFF)


# -- payload layouts (big-endian; docs/protocol-rs232.md has the byte tables) --------------

_SETPOINT = struct.Struct(">BhHH")  # mode, Δψ cdeg, target cdeg | 0xFFFF, max flow ‰
_VALVE = struct.Struct(">BBH")  # mode, direction, flow ‰
_STATUS = struct.Struct(">BHBHHHBBBB")
# mode, heading cdeg | 0xFFFF, valve bits, flow ‰, pressure kPa, faults,
# left pull % | 0xFF, right pull % | 0xFF, echo seq, loop counter

_PAYLOAD_SIZE: Final = {
    MessageType.STEER_SETPOINT: _SETPOINT.size,
    MessageType.VALVE_COMMAND: _VALVE.size,
    MessageType.CONTROLLER_STATUS: _STATUS.size,
}

_NO_HEADING: Final = 0xFFFF
_NO_PULL: Final = 0xFF
_FULL_CIRCLE_CDEG: Final = 36000
_VALVE_LEFT: Final = 0x01
_VALVE_RIGHT: Final = 0x02
_PUMP_ON: Final = 0x04
_VALVE_BITS: Final = _VALVE_LEFT | _VALVE_RIGHT | _PUMP_ON


# -- encoding -------------------------------------------------------------------------


def _scaled(field: str, value: float, low: float, high: float, per_unit: int) -> int:
    """Range-check ``value`` in [low, high] and return it in 1/per_unit steps."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SerialFrameError(f"{field}: expected a number, got {value!r}")
    if not math.isfinite(value) or not low <= value <= high:
        raise SerialFrameError(f"{field}: {value!r} outside [{low}, {high}]")
    return round(value * per_unit)


def _enum(field: str, enum_type: type[enum.IntEnum], value: object) -> int:
    try:
        return int(enum_type(value))
    except ValueError as err:
        raise SerialFrameError(f"{field}: {value!r} is not a {enum_type.__name__}") from err


def _heading_cdeg(field: str, heading_deg: float | None) -> int:
    # 360° and anything that rounds to it is the same heading as 0°.
    if heading_deg is None:
        return _NO_HEADING
    return _scaled(field, heading_deg, 0.0, 360.0, 100) % _FULL_CIRCLE_CDEG


def _pull_pct(field: str, pull_pct: float | None) -> int:
    return _NO_PULL if pull_pct is None else _scaled(field, pull_pct, 0.0, 100.0, 1)


def _byte(field: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 0xFF:
        raise SerialFrameError(f"{field}: {value!r} is not an integer in [0, 255]")
    return value


def _encode_setpoint(msg: SteerSetpoint) -> bytes:
    return _SETPOINT.pack(
        _enum("mode", ControllerMode, msg.mode),
        _scaled("heading_change_deg", msg.heading_change_deg, -180.0, 180.0, 100),
        _heading_cdeg("target_heading_deg", msg.target_heading_deg),
        _scaled("max_flow_pct", msg.max_flow_pct, 0.0, 100.0, 10),
    )


def _encode_valve(msg: ValveCommand) -> bytes:
    return _VALVE.pack(
        _enum("mode", ControllerMode, msg.mode),
        _enum("direction", ValveSide, msg.direction),
        _scaled("flow_pct", msg.flow_pct, 0.0, 100.0, 10),
    )


def _encode_status(msg: ControllerStatus) -> bytes:
    valve_bits = (
        (_VALVE_LEFT if msg.left_valve_on else 0)
        | (_VALVE_RIGHT if msg.right_valve_on else 0)
        | (_PUMP_ON if msg.pump_on else 0)
    )
    faults = msg.faults
    if isinstance(faults, bool) or not isinstance(faults, int) or not 0 <= faults <= 0xFFFF:
        raise SerialFrameError(f"faults: {faults!r} is not a 16-bit ControllerFault")
    return _STATUS.pack(
        _enum("mode", ControllerMode, msg.mode),
        _heading_cdeg("heading_deg", msg.heading_deg),
        valve_bits,
        _scaled("flow_pct", msg.flow_pct, 0.0, 100.0, 10),
        _scaled("air_pressure_mpa", msg.air_pressure_mpa, 0.0, 1.0, 1000),
        int(faults),
        _pull_pct("left_clutch_pull_pct", msg.left_clutch_pull_pct),
        _pull_pct("right_clutch_pull_pct", msg.right_clutch_pull_pct),
        _byte("echo_seq", msg.echo_seq),
        _byte("loop_counter", msg.loop_counter),
    )


def _encode_payload(msg: Message) -> tuple[MessageType, bytes]:
    if isinstance(msg, SteerSetpoint):
        return MessageType.STEER_SETPOINT, _encode_setpoint(msg)
    if isinstance(msg, ValveCommand):
        return MessageType.VALVE_COMMAND, _encode_valve(msg)
    if isinstance(msg, ControllerStatus):
        return MessageType.CONTROLLER_STATUS, _encode_status(msg)
    raise SerialFrameError(f"message: {type(msg).__name__} has no RS232 frame")


def encode_frame(msg: Message, seq: int) -> bytes:
    """One complete frame for ``msg`` with sequence number ``seq`` (0..255).

    Raises SerialFrameError naming the field when a value is out of range.
    """
    seq = _byte("seq", seq)
    msg_type, payload = _encode_payload(msg)
    body = bytes((len(payload), msg_type, seq)) + payload
    return SYNC + body + crc16_ccitt_false(body).to_bytes(CRC_SIZE, "big")


# -- decoding -------------------------------------------------------------------------


def _check_range(field: str, raw: int, high: int) -> int:
    if raw > high:
        raise SerialFrameError(f"{field}: raw value {raw} above {high}")
    return raw


_E = TypeVar("_E", bound=enum.IntEnum)


def _decode_enum(field: str, enum_type: type[_E], raw: int) -> _E:
    try:
        return enum_type(raw)
    except ValueError as err:
        raise SerialFrameError(f"{field}: {raw} is not a {enum_type.__name__}") from err


def _decode_heading(field: str, raw: int) -> float | None:
    if raw == _NO_HEADING:
        return None
    return _check_range(field, raw, _FULL_CIRCLE_CDEG - 1) / 100


def _decode_pull(field: str, raw: int) -> float | None:
    return None if raw == _NO_PULL else float(_check_range(field, raw, 100))


def _decode_setpoint(payload: bytes) -> SteerSetpoint:
    mode, change_cdeg, target_cdeg, flow_permille = _SETPOINT.unpack(payload)
    if abs(change_cdeg) > 18000:
        raise SerialFrameError(f"heading_change_deg: raw value {change_cdeg} beyond ±18000")
    return SteerSetpoint(
        mode=_decode_enum("mode", ControllerMode, mode),
        heading_change_deg=change_cdeg / 100,
        target_heading_deg=_decode_heading("target_heading_deg", target_cdeg),
        max_flow_pct=_check_range("max_flow_pct", flow_permille, 1000) / 10,
    )


def _decode_valve(payload: bytes) -> ValveCommand:
    mode, direction, flow_permille = _VALVE.unpack(payload)
    return ValveCommand(
        mode=_decode_enum("mode", ControllerMode, mode),
        direction=_decode_enum("direction", ValveSide, direction),
        flow_pct=_check_range("flow_pct", flow_permille, 1000) / 10,
    )


def _decode_status(payload: bytes) -> ControllerStatus:
    (mode, heading, valves, flow, pressure, faults, left, right, echo, loop) = _STATUS.unpack(
        payload
    )
    if valves & ~_VALVE_BITS:
        raise SerialFrameError(f"valve_state: reserved bits set in {valves:#04x}")
    return ControllerStatus(
        mode=_decode_enum("mode", ControllerMode, mode),
        heading_deg=_decode_heading("heading_deg", heading),
        left_valve_on=bool(valves & _VALVE_LEFT),
        right_valve_on=bool(valves & _VALVE_RIGHT),
        flow_pct=_check_range("flow_pct", flow, 1000) / 10,
        air_pressure_mpa=_check_range("air_pressure_mpa", pressure, 1000) / 1000,
        pump_on=bool(valves & _PUMP_ON),
        faults=ControllerFault(faults),
        left_clutch_pull_pct=_decode_pull("left_clutch_pull_pct", left),
        right_clutch_pull_pct=_decode_pull("right_clutch_pull_pct", right),
        echo_seq=echo,
        loop_counter=loop,
    )


_DECODERS: Final = {
    MessageType.STEER_SETPOINT: _decode_setpoint,
    MessageType.VALVE_COMMAND: _decode_valve,
    MessageType.CONTROLLER_STATUS: _decode_status,
}


def _known_type(type_byte: int) -> MessageType | None:
    try:
        return MessageType(type_byte)
    except ValueError:
        return None


def decode_frame(data: bytes | bytearray | memoryview) -> Frame:
    """Strictly decode exactly one complete frame (no leading or trailing bytes).

    Raises SerialFrameError saying what is wrong: short, bad SYNC, LEN too big or
    not matching the data, CRC mismatch, unknown TYPE, payload size wrong for the
    TYPE, or a field out of range (named).
    """
    data = bytes(data)
    if len(data) < HEADER_SIZE + CRC_SIZE:
        raise SerialFrameError(f"frame: {len(data)} bytes, shorter than the minimum 7")
    if data[:2] != SYNC:
        raise SerialFrameError(f"sync: expected aa55, got {data[:2].hex()}")
    length, type_byte, seq = data[2], data[3], data[4]
    if length > MAX_PAYLOAD_SIZE:
        raise SerialFrameError(f"length: {length} above the maximum {MAX_PAYLOAD_SIZE}")
    if len(data) != HEADER_SIZE + length + CRC_SIZE:
        raise SerialFrameError(
            f"length: LEN {length} needs {HEADER_SIZE + length + CRC_SIZE} bytes, got {len(data)}"
        )
    body, received_crc = data[2:-CRC_SIZE], int.from_bytes(data[-CRC_SIZE:], "big")
    expected_crc = crc16_ccitt_false(body)
    if received_crc != expected_crc:
        raise SerialFrameError(f"crc: got {received_crc:#06x}, computed {expected_crc:#06x}")
    msg_type = _known_type(type_byte)
    if msg_type is None:
        raise SerialFrameError(f"type: unknown message type {type_byte:#04x}")
    if length != _PAYLOAD_SIZE[msg_type]:
        raise SerialFrameError(
            f"length: {msg_type.name} needs {_PAYLOAD_SIZE[msg_type]} payload bytes, got {length}"
        )
    return Frame(seq=seq, message=_DECODERS[msg_type](data[HEADER_SIZE:-CRC_SIZE]))


# -- stream framer ---------------------------------------------------------------------------


class SerialFramer:
    """Sans-IO stream parser: feed it what the port read, get decoded frames back.

    Resync rules (docs/protocol-rs232.md, "Receiving and resynchronising"):

    1. Bytes before a SYNC pair are garbage.
    2. LEN above MAX_PAYLOAD_SIZE: a false SYNC; skip one byte and hunt again.
    3. Complete candidate with a bad CRC: skip one byte and hunt again, so a real
       frame that starts inside the bad one is still found.
    4. CRC-valid frame: consumed whole, then delivered, or counted as
       unknown_type or bad_payload (size wrong for its type, field out of range).
    5. Incomplete candidate: if a later SYNC in the buffer already starts a
       complete CRC-valid frame, the candidate was truncated (or a false SYNC)
       and is abandoned; otherwise wait for more bytes. So a valid frame is never
       held back behind a truncated one.

    ``feed`` never raises on any bytes; after it returns fewer than
    MAX_FRAME_SIZE bytes are pending.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._counts = _Counts()

    @property
    def stats(self) -> FramerStats:
        """A frozen snapshot of the counters."""
        return FramerStats(**dataclasses.asdict(self._counts))

    @property
    def pending_bytes(self) -> int:
        """Bytes held for an incomplete frame (always < MAX_FRAME_SIZE)."""
        return len(self._buffer)

    def reset(self) -> None:
        """Drop pending bytes (as garbage), e.g. after the port was reopened."""
        self._counts.garbage_bytes += len(self._buffer)
        self._buffer.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add bytes from the port; return every frame they complete, in order."""
        self._buffer += data
        frames: list[Frame] = []
        consumed = self._parse(frames)
        del self._buffer[:consumed]
        return frames

    def _parse(self, frames: list[Frame]) -> int:
        """Walk the buffer, appending frames; return how many bytes are done with."""
        buf = self._buffer
        pos = 0
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep a trailing 0xAA: it may be the first half of the next SYNC.
                keep = len(buf) - 1 if buf.endswith(SYNC[:1]) else len(buf)
                self._counts.garbage_bytes += max(keep - pos, 0)
                return max(keep, pos)
            self._counts.garbage_bytes += start - pos
            pos = start
            step = self._step(buf, pos, frames)
            if step is None:
                return pos
            pos = step

    def _step(self, buf: bytearray, pos: int, frames: list[Frame]) -> int | None:
        """Handle the candidate at ``pos`` (a SYNC); return the next position, or
        None to wait for more bytes."""
        if len(buf) - pos < HEADER_SIZE:
            return None
        length = buf[pos + 2]
        if length > MAX_PAYLOAD_SIZE:
            self._counts.bad_length += 1
            self._counts.garbage_bytes += 1
            return pos + 1
        end = pos + HEADER_SIZE + length + CRC_SIZE
        if end > len(buf):
            later = self._later_valid_frame(buf, pos)
            if later is None:
                return None
            self._counts.truncated += 1
            self._counts.garbage_bytes += later - pos
            return later
        if not _crc_ok(buf, pos, end):
            self._counts.crc_errors += 1
            self._counts.garbage_bytes += 1
            return pos + 1
        payload = bytes(buf[pos + HEADER_SIZE : end - CRC_SIZE])
        self._deliver(buf[pos + 3], buf[pos + 4], payload, frames)
        return end

    def _deliver(self, type_byte: int, seq: int, payload: bytes, frames: list[Frame]) -> None:
        msg_type = _known_type(type_byte)
        if msg_type is None:
            self._counts.unknown_type += 1
        elif len(payload) != _PAYLOAD_SIZE[msg_type]:
            # CRC-valid, so the boundaries are right: the payload is what is wrong.
            self._counts.bad_payload += 1
        else:
            try:
                message = _DECODERS[msg_type](payload)
            except SerialFrameError:
                self._counts.bad_payload += 1
            else:
                frames.append(Frame(seq=seq, message=message))
                self._counts.frames_ok += 1

    @staticmethod
    def _later_valid_frame(buf: bytearray, pos: int) -> int | None:
        """Start of the first complete CRC-valid frame after ``pos``, if any."""
        start = buf.find(SYNC, pos + 1)
        while start >= 0:
            if len(buf) - start < HEADER_SIZE:
                return None
            length = buf[start + 2]
            end = start + HEADER_SIZE + length + CRC_SIZE
            if length <= MAX_PAYLOAD_SIZE and end <= len(buf) and _crc_ok(buf, start, end):
                return start
            start = buf.find(SYNC, start + 1)
        return None


def _crc_ok(buf: bytearray, start: int, end: int) -> bool:
    """CRC over LEN..PAYLOAD of the frame buf[start:end] matches its last two bytes."""
    # Slices copy (at most MAX_FRAME_SIZE bytes); a memoryview would pin the buffer.
    received = int.from_bytes(buf[end - CRC_SIZE : end], "big")
    return crc16_ccitt_false(buf[start + 2 : end - CRC_SIZE]) == received
