"""The Lawicel / slcan ASCII protocol, seen from the adapter's side. Pure: no I/O.

rowpilot's simulator stands in for a USB-CAN adapter (with the steering ECU on its
bus) behind a pseudo-terminal; the bridge opens it with python-can's ``slcan``
interface. This module parses what the host writes and encodes what the adapter
answers, as the Lawicel CAN232/CANUSB manual describes and as python-can 4.x
(``can/interfaces/slcan.py``) actually speaks it:

* Every command ends in CR (``\\r``). The adapter answers CR for OK and BELL
  (``\\a``) for an error; a transmit is acknowledged ``z\\r`` (standard frame) or
  ``Z\\r`` (extended), as the CANUSB does with auto-poll on.
* python-can's ``slcanBus.__init__`` (bitrate given) writes ``C\\r``, ``S6\\r`` (500 kbit/s),
  a bare ``\\r`` (its "no CAN FD data bitrate" code is the empty string), ``O\\r``,
  then ``O\\r`` again; ``shutdown()`` writes ``C\\r``. It never waits for the replies:
  its reader drops every line that does not start with a frame letter, so the
  BELLs a strict adapter returns for the first ``C`` (channel not open) and the second
  ``O`` (already open) are harmless. ``get_version()`` / ``get_serial_number()`` send
  ``V\\r`` / ``N\\r`` and wait for a line starting with the same letter
  (``Vhhss\\r``, ``hh``/``ss`` decimal digits; ``Naaaa\\r``).
* Frames: ``tiiildd..`` standard, ``Tiiiiiiiildd..`` extended, ``riiil`` / ``Riiiiiiiil``
  remote; hex digits, the DLC one decimal digit 0..8. Towards the host the adapter may
  append a 4-hex-digit millisecond timestamp (after ``Z1``); python-can reads the
  data by the DLC and ignores what follows.

Sans-IO: :class:`SlcanAdapterParser` turns bytes into commands (never raises, counts
errors) and :class:`SlcanAdapterState` turns commands into reply bytes and frames for
the bus, with the adapter's open/closed state and bitrate. The pty shell is
``sim/slcan_adapter.py``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Final

from rowpilot.protocol.errors import CanCodecError

# -- protocol constants (Lawicel CAN232 manual; python-can slcan.py) --------------------

CR: Final = b"\r"
OK: Final = b"\r"
ERROR: Final = b"\a"  # BELL
ACK_STANDARD: Final = b"z\r"  # reply to t / r
ACK_EXTENDED: Final = b"Z\r"  # reply to T / R

# S0..S8 per Lawicel; S9 = 83.3 kbit/s is python-can's (and several clones') extension.
BITRATE_CODES: Final = {
    0: 10_000,
    1: 20_000,
    2: 50_000,
    3: 100_000,
    4: 125_000,
    5: 250_000,
    6: 500_000,
    7: 750_000,  # python-can's table says 750k; Lawicel's says 800k. Nobody uses it here.
    8: 1_000_000,
    9: 83_300,
}

STANDARD_ID_MAX: Final = 0x7FF
EXTENDED_ID_MAX: Final = 0x1FFFFFFF
DLC_MAX: Final = 8
TIMESTAMP_MODULO_MS: Final = 60_000  # Lawicel: 0..0xEA5F, wraps every minute
# The longest valid line a host sends is "T" + 8 + 1 + 16 = 26 characters; anything much
# longer without a CR is garbage, dropped so a stream of noise cannot grow the buffer.
MAX_LINE_LENGTH: Final = 64

_HEX_DIGITS: Final = frozenset(b"0123456789abcdefABCDEF")


# -- frames -----------------------------------------------------------------------------


@dataclass(frozen=True)
class CanFrame:
    """One classic CAN frame. ``dlc`` equals ``len(data)`` for data frames; a remote
    frame has no data and carries the requested length in ``dlc``."""

    arbitration_id: int
    data: bytes = b""
    extended: bool = False
    remote: bool = False
    dlc: int = -1  # -1: len(data)

    def __post_init__(self) -> None:
        if self.dlc == -1:
            object.__setattr__(self, "dlc", len(self.data))
        _check_frame(self)


def _check_frame(frame: CanFrame) -> None:
    id_max = EXTENDED_ID_MAX if frame.extended else STANDARD_ID_MAX
    if isinstance(frame.arbitration_id, bool) or not isinstance(frame.arbitration_id, int):
        raise CanCodecError("arbitration_id: expected an int")
    if not 0 <= frame.arbitration_id <= id_max:
        raise CanCodecError(f"arbitration_id: 0x{frame.arbitration_id:X} outside 0..0x{id_max:X}")
    if not isinstance(frame.data, bytes):
        raise CanCodecError(f"data: expected bytes, got {type(frame.data).__name__}")
    if not 0 <= frame.dlc <= DLC_MAX:
        raise CanCodecError(f"dlc: {frame.dlc} outside 0..{DLC_MAX} (classic CAN only)")
    if frame.remote and frame.data:
        raise CanCodecError("a remote frame carries no data")
    if not frame.remote and frame.dlc != len(frame.data):
        raise CanCodecError(f"dlc {frame.dlc} != {len(frame.data)} data bytes")


def encode_frame(
    arbitration_id: int,
    data: bytes,
    extended: bool = False,
    timestamp_ms: int | None = None,
) -> bytes:
    """A data frame as an slcan line (``t``/``T``, upper-case hex, CR-terminated).

    The same text serves both directions: the host transmits it, the adapter delivers
    received frames in it. ``timestamp_ms`` (adapter to host, after ``Z1``) appends the
    Lawicel 4-hex-digit timestamp, wrapped at 60000 ms.
    """
    frame = CanFrame(arbitration_id, bytes(data), extended)
    return _encode(frame, timestamp_ms)


def encode_can_frame(frame: CanFrame, timestamp_ms: int | None = None) -> bytes:
    """Any :class:`CanFrame`, remote frames included, as an slcan line."""
    return _encode(frame, timestamp_ms)


def _encode(frame: CanFrame, timestamp_ms: int | None) -> bytes:
    letter = ("R" if frame.extended else "r") if frame.remote else ("T" if frame.extended else "t")
    width = 8 if frame.extended else 3
    text = f"{letter}{frame.arbitration_id:0{width}X}{frame.dlc:d}{frame.data.hex().upper()}"
    if timestamp_ms is not None:
        text += f"{timestamp_ms % TIMESTAMP_MODULO_MS:04X}"
    return text.encode("ascii") + CR


def decode_frame(line: bytes) -> CanFrame:
    """One slcan frame line (without its CR; no timestamp) -> CanFrame.

    Strict, as the adapter reads the host: hex digits only, the data exactly as long
    as the DLC says, nothing after it. Raises :class:`CanCodecError`.
    """
    if not line or line[:1] not in (b"t", b"T", b"r", b"R"):
        raise CanCodecError(f"not a frame line: {line[:8]!r}")
    letter = line[:1]
    extended = letter in (b"T", b"R")
    remote = letter in (b"r", b"R")
    width = 8 if extended else 3
    id_text, dlc_text, rest = line[1 : 1 + width], line[1 + width : 2 + width], line[2 + width :]
    if len(id_text) != width or not _is_hex(id_text):
        raise CanCodecError(f"frame id: {id_text!r} is not {width} hex digits")
    if not dlc_text.isdigit() or int(dlc_text) > DLC_MAX:
        raise CanCodecError(f"frame dlc: {dlc_text!r} is not 0..{DLC_MAX}")
    dlc = int(dlc_text)
    if remote:
        if rest:
            raise CanCodecError("remote frame: unexpected characters after the dlc")
        return CanFrame(int(id_text, 16), b"", extended, True, dlc)
    if len(rest) != 2 * dlc or not _is_hex(rest):
        raise CanCodecError(f"frame data: expected {2 * dlc} hex digits, got {rest!r}")
    return CanFrame(int(id_text, 16), bytes.fromhex(rest.decode("ascii")), extended)


def _is_hex(text: bytes) -> bool:
    return all(byte in _HEX_DIGITS for byte in text)


# -- commands (host -> adapter) ---------------------------------------------------------


@dataclass(frozen=True)
class Open:
    """``O`` (normal) or ``L`` (listen only: the adapter never transmits)."""

    listen_only: bool = False


@dataclass(frozen=True)
class Close:
    """``C``."""


@dataclass(frozen=True)
class SetBitrate:
    """``Sn``: a standard bitrate by code (see BITRATE_CODES)."""

    code: int

    @property
    def bitrate(self) -> int | None:
        return BITRATE_CODES.get(self.code)


@dataclass(frozen=True)
class SetBtr:
    """``sxxyy``: SJA1000 BTR0/BTR1 register values for a custom bitrate."""

    btr0: int
    btr1: int


@dataclass(frozen=True)
class Transmit:
    """``t`` / ``T`` / ``r`` / ``R``: put a frame on the bus."""

    frame: CanFrame


@dataclass(frozen=True)
class Version:
    """``V``: hardware and software version."""


@dataclass(frozen=True)
class SerialNumber:
    """``N``: serial number."""


@dataclass(frozen=True)
class StatusFlags:
    """``F``: read (and clear) the status flags."""


@dataclass(frozen=True)
class Timestamps:
    """``Z0`` / ``Z1``: timestamps on received frames off / on."""

    enabled: bool


@dataclass(frozen=True)
class Empty:
    """A bare CR (python-can sends one for "no CAN FD data bitrate"); a no-op."""


@dataclass(frozen=True)
class Unknown:
    """A line the adapter cannot execute; answered with BELL."""

    line: bytes
    reason: str


Command = (
    Open | Close | SetBitrate | SetBtr | Transmit | Version | SerialNumber | StatusFlags
    | Timestamps | Empty | Unknown
)


def parse_command(line: bytes) -> Command:
    """One line (without its CR) -> a command; anything malformed is :class:`Unknown`."""
    if not line:
        return Empty()
    head, arg = line[:1], line[1:]
    if head in (b"t", b"T", b"r", b"R"):
        try:
            return Transmit(decode_frame(line))
        except CanCodecError as err:
            return Unknown(line, str(err))
    simple = _SIMPLE_COMMANDS.get(head)
    if simple is not None:
        return simple if not arg else Unknown(line, f"{head.decode()} takes no argument")
    if head == b"S":
        if len(arg) == 1 and arg.isdigit() and int(arg) in BITRATE_CODES:
            return SetBitrate(int(arg))
        return Unknown(line, "S needs one bitrate code 0..9")
    if head == b"s":
        if len(arg) == 4 and _is_hex(arg):
            return SetBtr(int(arg[:2], 16), int(arg[2:], 16))
        return Unknown(line, "s needs 4 hex digits (BTR0 BTR1)")
    if head == b"Z":
        if arg in (b"0", b"1"):
            return Timestamps(arg == b"1")
        return Unknown(line, "Z needs 0 or 1")
    return Unknown(line, "unsupported command")


_SIMPLE_COMMANDS: Final[dict[bytes, Command]] = {
    b"O": Open(),
    b"L": Open(listen_only=True),
    b"C": Close(),
    b"V": Version(),
    b"N": SerialNumber(),
    b"F": StatusFlags(),
}


@dataclass
class SlcanAdapterParser:
    """Bytes from the host -> commands. Never raises; counts what it could not use.

    Lines end at CR. LF bytes are dropped (a terminal program may send CR LF). A line
    longer than MAX_LINE_LENGTH without a CR is discarded up to the next CR and
    reported once as :class:`Unknown` (the adapter resynchronises on the next CR, as
    real firmware with a fixed line buffer does).
    """

    lines: int = 0
    errors: int = 0
    _buffer: bytearray = field(default_factory=bytearray, repr=False)
    _overflowed: bool = field(default=False, repr=False)

    def feed(self, data: bytes) -> list[Command]:
        commands: list[Command] = []
        for byte in bytes(data):
            command = self._feed_byte(byte)
            if command is not None:
                if isinstance(command, Unknown):
                    self.errors += 1
                commands.append(command)
        return commands

    def _feed_byte(self, byte: int) -> Command | None:
        if byte == 0x0A:  # LF
            return None
        if byte != 0x0D:
            if len(self._buffer) < MAX_LINE_LENGTH:
                self._buffer.append(byte)
            else:
                self._overflowed = True
            return None
        line = bytes(self._buffer)
        self._buffer.clear()
        self.lines += 1
        if self._overflowed:
            self._overflowed = False
            return Unknown(line, f"line longer than {MAX_LINE_LENGTH} characters")
        return parse_command(line)


# -- the adapter's state machine --------------------------------------------------------


class StatusFlag(enum.IntFlag):
    """``F`` reply bits (Lawicel CAN232 manual; SJA1000 interrupt flags)."""

    NONE = 0
    RX_FIFO_FULL = 0x01
    TX_FIFO_FULL = 0x02
    ERROR_WARNING = 0x04
    DATA_OVERRUN = 0x08
    ERROR_PASSIVE = 0x20
    ARBITRATION_LOST = 0x40
    BUS_ERROR = 0x80


@dataclass(frozen=True)
class AdapterIdentity:
    """What ``V`` and ``N`` report. ``V`` is two decimal pairs (python-can int()s them)."""

    hardware_version: int = 10
    software_version: int = 13
    serial_number: str = "RP01"

    def __post_init__(self) -> None:
        for name in ("hardware_version", "software_version"):
            if not 0 <= getattr(self, name) <= 99:
                raise ValueError(f"{name} must be 0..99 (two decimal digits)")
        if len(self.serial_number) != 4 or not self.serial_number.isalnum():
            raise ValueError("serial_number must be 4 alphanumeric characters")


@dataclass(frozen=True)
class Reply:
    """What the adapter does with one command: bytes to the host, a frame for the bus."""

    response: bytes
    to_bus: CanFrame | None = None


@dataclass
class SlcanAdapterState:
    """An slcan adapter between the host and one CAN bus at ``bus_bitrate``.

    Lawicel rules: the bitrate (``S``/``s``) and ``Z`` only while closed; ``O``/``L``
    only while closed and after a bitrate was set; ``C``, ``F`` and transmits only while
    open (a transmit is refused in listen-only mode). Anything refused gets BELL.
    A host that opened at another bitrate than the bus's gets its frames acknowledged
    (the adapter queued them) but nothing crosses: on a real bus the bit timing would
    not match, so the adapter raises BUS_ERROR / ERROR_PASSIVE instead.
    """

    bus_bitrate: int = 500_000
    identity: AdapterIdentity = field(default_factory=AdapterIdentity)
    is_open: bool = False
    listen_only: bool = False
    host_bitrate: int | None = None  # None: not set, or set with BTR registers
    bitrate_configured: bool = False
    timestamps: bool = False
    flags: StatusFlag = StatusFlag.NONE
    refused: int = 0  # commands answered with BELL

    @property
    def bus_usable(self) -> bool:
        """Frames cross between host and bus: open at the bus's bitrate."""
        return self.is_open and self.host_bitrate == self.bus_bitrate

    def handle(self, command: Command) -> Reply:
        reply = self._dispatch(command)
        if reply.response == ERROR:
            self.refused += 1
        return reply

    def _dispatch(self, command: Command) -> Reply:
        match command:
            case Empty():
                return Reply(OK)
            case Version():
                ident = self.identity
                return Reply(f"V{ident.hardware_version:02d}{ident.software_version:02d}\r".encode())
            case SerialNumber():
                return Reply(f"N{self.identity.serial_number}\r".encode())
            case SetBitrate() | SetBtr() | Timestamps():
                return self._configure(command)
            case Open(listen_only=listen_only):
                if self.is_open or not self.bitrate_configured:
                    return Reply(ERROR)
                self.is_open, self.listen_only = True, listen_only
                return Reply(OK)
            case Close():
                if not self.is_open:
                    return Reply(ERROR)
                self.is_open = self.listen_only = False
                return Reply(OK)
            case StatusFlags():
                if not self.is_open:
                    return Reply(ERROR)
                flags, self.flags = self.flags, StatusFlag.NONE
                return Reply(f"F{int(flags):02X}\r".encode())
            case Transmit(frame=frame):
                return self._transmit(frame)
            case _:
                return Reply(ERROR)

    def _configure(self, command: SetBitrate | SetBtr | Timestamps) -> Reply:
        if self.is_open:
            return Reply(ERROR)
        if isinstance(command, Timestamps):
            self.timestamps = command.enabled
        elif isinstance(command, SetBitrate):
            self.host_bitrate, self.bitrate_configured = command.bitrate, True
        else:
            # BTR registers: rowpilot does not decode SJA1000 timing; treat as foreign.
            self.host_bitrate, self.bitrate_configured = None, True
        return Reply(OK)

    def _transmit(self, frame: CanFrame) -> Reply:
        if not self.is_open or self.listen_only:
            return Reply(ERROR)
        ack = ACK_EXTENDED if frame.extended else ACK_STANDARD
        if not self.bus_usable:
            self.flags |= StatusFlag.BUS_ERROR | StatusFlag.ERROR_PASSIVE
            return Reply(ack)
        return Reply(ack, frame)

    def frame_to_host(self, frame: CanFrame, now_ms: int) -> bytes | None:
        """The line that delivers a bus frame to the host, or None while the host
        cannot receive it (channel closed, or opened at the wrong bitrate)."""
        if not self.bus_usable:
            return None
        return encode_can_frame(frame, now_ms if self.timestamps else None)

    def note_overrun(self) -> None:
        """The host did not read fast enough and a frame was dropped."""
        self.flags |= StatusFlag.DATA_OVERRUN | StatusFlag.RX_FIFO_FULL
