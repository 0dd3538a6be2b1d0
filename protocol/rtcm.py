"""RTCM 3 framing (RTCM 10403.x, "transport layer"), pure.

A frame is ``0xD3``, 6 reserved bits (zero) and a 10-bit payload length
(0..1023), the payload, and a 24-bit CRC-24Q over everything before it
(polynomial 0x1864CFB, initial value 0, no reflection: the Qualcomm CRC that
RTCM 3 took from SBAS). The message number is the payload's first 12 bits.

:class:`RtcmFramer` cuts a byte stream (an NTRIP response, a radio modem, a
receiver's output) into whole, checked frames: it survives partial reads,
resynchronises after garbage or a bad CRC (it never trusts a length it has not
seen confirmed by the CRC), keeps its buffer bounded and never raises; every
byte it drops is counted. docs/ntrip.md has the story.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

PREAMBLE = 0xD3
HEADER_BYTES = 3
CRC_BYTES = 3
MAX_PAYLOAD_BYTES = 1023
MAX_FRAME_BYTES = HEADER_BYTES + MAX_PAYLOAD_BYTES + CRC_BYTES
CRC24Q_POLY = 0x1864CFB


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= CRC24Q_POLY
        table.append(crc & 0xFFFFFF)
    return tuple(table)


_TABLE = _crc_table()


def crc24q(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-24Q of ``data`` (continuing from ``crc``)."""
    table = _TABLE
    for byte in bytes(data):
        crc = ((crc << 8) & 0xFFFFFF) ^ table[(crc >> 16) ^ byte]
    return crc


class RtcmError(ValueError):
    """Not a valid RTCM 3 frame (preamble, reserved bits, length or CRC)."""


def build_frame(payload: bytes) -> bytes:
    """A whole frame around ``payload`` (for the simulator and tests)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise RtcmError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    head = bytes((PREAMBLE, len(payload) >> 8, len(payload) & 0xFF)) + payload
    return head + crc24q(head).to_bytes(3, "big")


def message_number(frame: bytes) -> int | None:
    """The message number (first 12 payload bits) of a frame, None if its payload is shorter."""
    if len(frame) < HEADER_BYTES + 2:
        return None
    return (frame[3] << 4) | (frame[4] >> 4)


def message_name(number: int) -> str:
    """What an RTCM 3 message number is ("GPS MSM7", "Stationary RTK Reference
    Station ARP"...), from pyrtcm's table; "" for one it does not know.
    Imported here, not at module level: pyrtcm costs ~3 MB and 0.14 s, and
    the gnss service, which only frames and checks, never needs it."""
    from pyrtcm import RTCM_MSGIDS

    return RTCM_MSGIDS.get(str(number), "")


def check_frame(frame: bytes) -> int:
    """Check one whole frame; return its message number (0 for an empty
    payload). Raises :class:`RtcmError` naming what is wrong."""
    if len(frame) < HEADER_BYTES + CRC_BYTES:
        raise RtcmError(f"{len(frame)} bytes: shorter than a frame")
    if frame[0] != PREAMBLE:
        raise RtcmError(f"preamble 0x{frame[0]:02x}, not 0xd3")
    if frame[1] & 0xFC:
        raise RtcmError(f"reserved bits 0x{frame[1] >> 2:02x} set")
    length = ((frame[1] & 0x03) << 8) | frame[2]
    if len(frame) != HEADER_BYTES + length + CRC_BYTES:
        raise RtcmError(f"length field {length} but {len(frame) - HEADER_BYTES - CRC_BYTES} payload bytes")
    given = int.from_bytes(frame[-3:], "big")
    expected = crc24q(frame[:-3])
    if given != expected:
        raise RtcmError(f"CRC-24Q 0x{given:06x} != 0x{expected:06x}")
    number = message_number(frame)
    return 0 if number is None else number


@dataclass(slots=True)
class RtcmStats:
    frames: int = 0
    bytes: int = 0  # in whole frames
    bad_crc: int = 0
    garbage_bytes: int = 0  # dropped outside any frame (bad CRCs' bytes included)
    by_type: Counter[int] = field(default_factory=Counter)


class RtcmFramer:
    """Sans-IO RTCM 3 framer: bytes in, whole CRC-checked frames out, in order.

    A candidate frame starts at a 0xD3 with zero reserved bits; it is taken
    only when its CRC-24Q matches. Otherwise only that 0xD3 is dropped and the
    search resumes on the next byte, so a frame hidden behind garbage (or a
    false preamble) is still found. At most one frame is held between calls.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._stats = RtcmStats()

    @property
    def stats(self) -> RtcmStats:
        s = self._stats
        return RtcmStats(s.frames, s.bytes, s.bad_crc, s.garbage_bytes, Counter(s.by_type))

    @property
    def buffered_bytes(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        buf = self._buf
        buf += data
        out: list[bytes] = []
        stats = self._stats
        i = 0
        n = len(buf)
        while True:
            start = buf.find(PREAMBLE, i)
            if start < 0:
                stats.garbage_bytes += n - i
                i = n
                break
            stats.garbage_bytes += start - i
            i = start
            if n - i < HEADER_BYTES:
                break  # wait for the header
            if buf[i + 1] & 0xFC:
                stats.garbage_bytes += 1  # reserved bits set: not a frame start
                i += 1
                continue
            length = ((buf[i + 1] & 0x03) << 8) | buf[i + 2]
            end = i + HEADER_BYTES + length + CRC_BYTES
            if end > n:
                break  # wait for the rest
            if crc24q(memoryview(buf)[i:end - CRC_BYTES]) != int.from_bytes(buf[end - CRC_BYTES:end], "big"):
                stats.bad_crc += 1
                stats.garbage_bytes += 1  # drop the false preamble only; resync after it
                i += 1
                continue
            frame = bytes(buf[i:end])
            out.append(frame)
            stats.frames += 1
            stats.bytes += len(frame)
            number = message_number(frame)
            stats.by_type[0 if number is None else number] += 1
            i = end
        del buf[:i]
        return out
