"""NMEA 0183 for the GNSS receiver and NMEA compasses: framing, decoding, epochs.

Pure, sans-IO code in three layers (docs/nmea.md has the full story):

1. :class:`NmeaFramer` cuts a byte stream into candidate sentences (``$`` or
   ``!`` up to CR or LF). It survives partial reads, every line-ending style,
   binary traffic sharing the port (UBX, RTCM), NULs and over-long lines, never
   raises, and keeps its buffer bounded.
2. :func:`decode_sentence` verifies the checksum and turns one sentence into a
   rowpilot value (GGA, RMC, VTG, GST, HDT, HDG, Trimble PTNL,AVR, Unicore HPR)
   with unit-named fields. Field splitting and typing is pynmeagps'
   (``NMEAReader.parse``), except for the sentences sent every epoch (GGA,
   RMC, VTG, GST, HDT), which a fast path splits and types here, laid out by
   pynmeagps' own payload definitions and held to pynmeagps by the tests
   (``decode_sentence(raw, fast=False)`` is the pynmeagps path). pynmeagps is
   lenient (a bad lat/lon/time silently becomes ``""``), so every field is
   re-checked here and anything malformed or out of range raises a subclass
   of :class:`~protocol.errors.NmeaError`.
   :class:`NmeaDecoder` chains 1 and 2, counts each failure class and never raises.
3. :class:`EpochAssembler` merges the sentences a receiver emits for one
   measurement epoch into one :class:`GnssEpoch`, emitted once, as early as the
   configured parts are in.

Sources for sentence layouts: NMEA 0183 v4.10 field lists as documented by the
receiver vendors (u-blox, Trimble, Unicore); Trimble "NMEA-0183 message:
PTNL,AVR" (receiver help, BD9xx/Alloy/SPSx50); Unicore/ComNav ``GPHPR`` tables.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum, IntEnum
from types import MappingProxyType

from pynmeagps import NMEAReader
from pynmeagps.exceptions import (
    NMEAMessageError,
    NMEAParseError,
    NMEAStreamError,
    NMEATypeError,
)
from pynmeagps.nmeatypes_core import CH, DE, DT, GET, IN, LA, LAD, LN, LND, ST, TM, VALNONE
from pynmeagps.nmeatypes_get import NMEA_PAYLOADS_GET

from rowpilot.protocol.angles import wrap_heading_deg
from rowpilot.protocol.errors import NmeaError
from rowpilot.protocol.messages import GgaFixQuality

# --------------------------------------------------------------------------- #
# Units and limits
# --------------------------------------------------------------------------- #

KNOT_MPS = 1852.0 / 3600.0
"""One international knot in m/s (1852 m per hour, exact)."""

KMH_MPS = 1.0 / 3.6
"""One km/h in m/s."""

NMEA_MAX_SENTENCE_BYTES = 82
"""NMEA 0183's own limit, ``$`` to LF inclusive. Proprietary sentences break it."""

DEFAULT_MAX_SENTENCE_BYTES = 256
"""Framer default: room for every sentence rowpilot decodes (PTNL,PJK, Unicore
``...H`` sentences run to ~120 bytes) with margin, while a line that never ends
(a binary stream with no CR/LF) costs at most this much memory. Longer lines
(u-blox ``PUBX,03`` satellite tables, Unicore ``#...A`` logs) are dropped and
counted as ``overlong``."""

_CR = 0x0D
_LF = 0x0A
_START_BYTES = b"$!"

# A sentence body is printable ASCII. '$' and '!' are reserved start delimiters
# (NMEA 0183 §5.1: reserved characters never appear in fields), so meeting one
# inside a sentence means the previous one was cut short.
_RE_START = re.compile(rb"[$!]")
_RE_BODY = re.compile(rb"[\x20\x22\x23\x25-\x7e]*")
_RE_PRINTABLE = re.compile(rb"[\x20-\x7e]*")


# --------------------------------------------------------------------------- #
# Errors (all NmeaError, so callers catch one family)
# --------------------------------------------------------------------------- #


class NmeaChecksumError(NmeaError):
    """The ``*hh`` checksum does not match the sentence (or is not hex)."""


class NmeaMissingChecksumError(NmeaError):
    """No ``*hh`` checksum. NMEA makes it optional for a few old sentences;
    rowpilot steers a vehicle from these data, so an unprotected line is refused."""


class NmeaMalformedError(NmeaError):
    """Not a well-formed sentence of its type (bad field, too few fields...)."""


class NmeaRangeError(NmeaError):
    """Well-formed but physically impossible (latitude 99°, minutes 61, ...)."""


# --------------------------------------------------------------------------- #
# Quality codes
# --------------------------------------------------------------------------- #


# GGA fix quality (NMEA 0183 v4.10) is rowpilot's common quality scale:
# PTNL,AVR and HPR qualities are mapped onto it (see docs/nmea.md). One enum for
# the whole project, defined with the message that carries it.
GgaQuality = GgaFixQuality


class TrimbleAvrQuality(IntEnum):
    """PTNL,AVR field 9 (Trimble receiver help, "NMEA-0183 message: PTNL,AVR").

    Not the GGA order: 2 is RTK *float*, 3 RTK *fixed*, 4 code DGPS.
    """

    INVALID = 0
    AUTONOMOUS = 1
    RTK_FLOAT = 2
    RTK_FIXED = 3
    DGPS = 4


_AVR_TO_GGA = MappingProxyType({
    TrimbleAvrQuality.INVALID: GgaQuality.INVALID,
    TrimbleAvrQuality.AUTONOMOUS: GgaQuality.GPS,
    TrimbleAvrQuality.RTK_FLOAT: GgaQuality.RTK_FLOAT,
    TrimbleAvrQuality.RTK_FIXED: GgaQuality.RTK_FIXED,
    TrimbleAvrQuality.DGPS: GgaQuality.DGPS,
})


# --------------------------------------------------------------------------- #
# Decoded values
# --------------------------------------------------------------------------- #


@dataclass(frozen=True, slots=True)
class GgaMessage:
    """GGA: time, position and fix data. ``alt_m`` is above mean sea level
    (the geoid); the WGS-84 ellipsoidal height is ``alt_m + geoid_separation_m``."""

    talker: str
    utc_time: dt.time | None
    lat_deg: float | None
    lon_deg: float | None  # east positive
    quality: int  # GgaQuality code
    sats: int | None
    hdop: float | None
    alt_m: float | None
    geoid_separation_m: float | None
    diff_age_s: float | None
    diff_station: str | None

    @property
    def ellipsoid_height_m(self) -> float | None:
        """Height above the WGS-84 ellipsoid, what :mod:`protocol.geodesy` wants."""
        if self.alt_m is None or self.geoid_separation_m is None:
            return None
        return self.alt_m + self.geoid_separation_m


@dataclass(frozen=True, slots=True)
class RmcMessage:
    """RMC: recommended minimum data. ``valid`` is status ``A``."""

    talker: str
    utc_time: dt.time | None
    utc_date: dt.date | None
    valid: bool
    lat_deg: float | None
    lon_deg: float | None
    speed_mps: float | None
    course_deg: float | None  # over ground, true
    magnetic_variation_deg: float | None  # east positive
    mode: str | None  # FAA mode indicator: A D E F M N P R S (NMEA 2.3+)

    @property
    def utc_datetime(self) -> dt.datetime | None:
        """Date and time together, timezone-aware UTC, when both are present."""
        if self.utc_time is None or self.utc_date is None:
            return None
        return dt.datetime.combine(self.utc_date, self.utc_time, tzinfo=dt.timezone.utc)


@dataclass(frozen=True, slots=True)
class VtgMessage:
    """VTG: course and speed over ground (no time field)."""

    talker: str
    course_true_deg: float | None
    course_magnetic_deg: float | None
    speed_mps: float | None
    mode: str | None


@dataclass(frozen=True, slots=True)
class GstMessage:
    """GST: pseudorange error statistics, 1-sigma, metres."""

    talker: str
    utc_time: dt.time | None
    rms_m: float | None
    semi_major_m: float | None
    semi_minor_m: float | None
    orientation_deg: float | None  # of the semi-major axis, from true north; negatives wrapped
    sigma_lat_m: float | None
    sigma_lon_m: float | None
    sigma_alt_m: float | None


@dataclass(frozen=True, slots=True)
class HdtMessage:
    """HDT: true heading (dual-antenna receiver, gyro or NMEA compass)."""

    talker: str
    heading_deg: float


@dataclass(frozen=True, slots=True)
class HdgMessage:
    """HDG: magnetic sensor heading with deviation and variation (east positive).

    NMEA: magnetic = sensor + deviation; true = magnetic + variation.
    ``true_heading_deg`` is None unless the variation is given.
    """

    talker: str
    sensor_heading_deg: float
    deviation_deg: float | None
    variation_deg: float | None

    @property
    def magnetic_heading_deg(self) -> float:
        return wrap_heading_deg(self.sensor_heading_deg + (self.deviation_deg or 0.0))

    @property
    def true_heading_deg(self) -> float | None:
        if self.variation_deg is None:
            return None
        return wrap_heading_deg(self.magnetic_heading_deg + self.variation_deg)


@dataclass(frozen=True, slots=True)
class AvrMessage:
    """Trimble ``$PTNL,AVR``: moving-baseline vector (yaw, tilt or roll, range).

    ``quality`` is on the GGA scale (:class:`GgaQuality`), ``trimble_quality``
    the raw field 9 (:class:`TrimbleAvrQuality`).
    """

    utc_time: dt.time | None
    yaw_deg: float | None  # true heading of the baseline, 0..360
    tilt_deg: float | None
    roll_deg: float | None
    baseline_m: float | None
    trimble_quality: int
    quality: int
    pdop: float | None
    sats: int | None


@dataclass(frozen=True, slots=True)
class HprMessage:
    """Unicore ``$GNHPR`` (also ComNav ``$GPHPR``): heading, pitch, roll.

    ``unicore_quality`` is the raw QF field; Unicore uses the GGA codes there
    (0 invalid, 1 single, 2 DGPS, 4 RTK fixed, 5 RTK float), so ``quality``
    is the same number, kept apart so the mapping is visible in one place.
    """

    talker: str
    utc_time: dt.time | None
    heading_deg: float | None
    pitch_deg: float | None
    roll_deg: float | None
    unicore_quality: int
    quality: int
    sats: int | None
    diff_age_s: float | None
    station_id: str | None


@dataclass(frozen=True, slots=True)
class GnsMessage:
    """GNS (NMEA 4.x): position with one mode letter per constellation.

    ``modes`` is the mode field as sent, one letter per system in the order
    GPS, GLONASS, Galileo, BeiDou, QZSS, NavIC (N no fix, A autonomous, D
    differential, P precise, R RTK fixed, F RTK float, E dead reckoning, M
    manual, S simulator); ``quality`` is the solution's quality on the GGA
    scale (:func:`gns_quality`)."""

    talker: str
    utc_time: dt.time | None
    lat_deg: float | None
    lon_deg: float | None
    modes: str
    quality: int
    sats: int | None
    hdop: float | None
    alt_m: float | None
    geoid_separation_m: float | None
    diff_age_s: float | None
    diff_station: str | None
    nav_status: str | None  # NMEA 4.1: S safe, C caution, U unsafe, V not valid


@dataclass(frozen=True, slots=True)
class GsaMessage:
    """GSA: DOPs and the satellites used. ``fix_type`` 1 no fix, 2 2D, 3 3D;
    ``system_id`` (NMEA 4.1) names the constellation of ``sv_ids``."""

    talker: str
    op_mode: str | None  # M manual, A automatic 2D/3D
    fix_type: int | None
    sv_ids: tuple[int, ...]
    pdop: float | None
    hdop: float | None
    vdop: float | None
    system_id: int | None


@dataclass(frozen=True, slots=True)
class SkySatellite:
    """One satellite of a GSV: id, elevation and azimuth (deg), C/N0 (dB-Hz; None when not tracked)."""

    svid: int
    elevation_deg: int | None
    azimuth_deg: int | None
    snr_dbhz: int | None


@dataclass(frozen=True, slots=True)
class GsvMessage:
    """GSV: satellites in view, up to four per sentence, ``msg_num`` of ``num_msgs``."""

    talker: str
    num_msgs: int
    msg_num: int
    sats_in_view: int
    satellites: tuple[SkySatellite, ...]
    signal_id: str | None  # NMEA 4.1 signal id (hex), None before 4.1


@dataclass(frozen=True, slots=True)
class ZdaMessage:
    """ZDA: UTC time and date (the date for receivers that send no RMC)."""

    talker: str
    utc_time: dt.time | None
    utc_date: dt.date | None
    zone_hours: int | None
    zone_minutes: int | None


@dataclass(frozen=True, slots=True)
class ThsMessage:
    """THS: true heading with a mode (A autonomous, E estimated, M manual, S
    simulator); ``quality`` is the mode on the GGA scale, None for A (as
    good as the epoch's fix, like HDT). Mode V (not valid) decodes to None."""

    talker: str
    heading_deg: float
    mode: str
    quality: int | None


@dataclass(frozen=True, slots=True)
class GbsMessage:
    """GBS: RAIM integrity: expected position errors (m, 1-sigma; some receivers
    print them signed) and the most
    likely failed satellite with its probability, bias and bias deviation."""

    talker: str
    utc_time: dt.time | None
    err_lat_m: float | None
    err_lon_m: float | None
    err_alt_m: float | None
    failed_svid: int | None
    failed_probability: float | None
    bias_m: float | None
    bias_sigma_m: float | None


NmeaMessage = (
    GgaMessage
    | RmcMessage
    | VtgMessage
    | GstMessage
    | HdtMessage
    | HdgMessage
    | AvrMessage
    | HprMessage
    | GnsMessage
    | GsaMessage
    | GsvMessage
    | ZdaMessage
    | ThsMessage
    | GbsMessage
)


# --------------------------------------------------------------------------- #
# Checksums
# --------------------------------------------------------------------------- #


def nmea_checksum(body: bytes) -> int:
    """XOR of every byte between the start delimiter and ``*`` (NMEA 0183).

    Computed by folding the bytes as one big integer (XOR is bitwise, so the
    halves of the integer can be XORed together until one byte is left): a few
    big-integer operations instead of a Python-level loop per byte; this sits
    on the GNSS hot path (docs/nmea.md, benchmark).
    """
    n = len(body)
    if n == 0:
        return 0
    value = int.from_bytes(body, "little")
    width = 1 << (n - 1).bit_length()  # bytes, rounded up to a power of two
    while width > 1:
        width >>= 1
        value = (value >> (8 * width)) ^ (value & ((1 << (8 * width)) - 1))
    return value


def build_sentence(body: str) -> bytes:
    """``$`` + body + ``*hh`` + CRLF; for the simulator and tests."""
    raw = body.encode("ascii")
    return b"$" + raw + b"*" + f"{nmea_checksum(raw):02X}".encode("ascii") + b"\r\n"


def _strip_and_verify(raw: bytes) -> bytes:
    """The sentence content (between ``$``/``!`` and ``*``), checksum verified."""
    line = raw.rstrip(b"\r\n")
    if len(line) < 2 or line[0] not in _START_BYTES:
        raise NmeaMalformedError(f"not a sentence: {raw[:40]!r}")
    if _RE_PRINTABLE.fullmatch(line) is None:
        raise NmeaMalformedError(f"non-printable byte in sentence: {raw[:40]!r}")
    star = line.rfind(b"*")
    if star < 0:
        raise NmeaMissingChecksumError(f"no checksum: {line[:40]!r}")
    content, given = line[1:star], line[star + 1 :]
    expected = f"{nmea_checksum(content):02X}".encode("ascii")
    # Hex digits may come in lower case from some receivers; accept both.
    if given.upper() != expected:
        raise NmeaChecksumError(
            f"checksum {given.decode('ascii', 'replace')!r} != {expected.decode()} in {line[:40]!r}"
        )
    if b"*" in content:
        # '*' is reserved (NMEA 0183: it only opens the checksum). pynmeagps
        # would cut the sentence at the first one and decode the stump.
        raise NmeaMalformedError(f"reserved '*' inside sentence: {line[:40]!r}")
    return content


# --------------------------------------------------------------------------- #
# Framing
# --------------------------------------------------------------------------- #


@dataclass(slots=True)
class NmeaStats:
    """Counters of a framer / decoder. Read them through ``.stats`` (a copy)."""

    sentences: int = 0  # candidate sentences framed
    decoded: int = 0  # sentences turned into a message
    garbage_bytes: int = 0  # bytes dropped outside any sentence (CR/LF not counted)
    overlong: int = 0  # lines dropped for exceeding the length limit
    bad_checksum: int = 0
    missing_checksum: int = 0
    unknown: int = 0  # valid sentences of a type rowpilot does not decode
    decode_errors: int = 0  # malformed sentences
    out_of_range: int = 0


class NmeaFramer:
    """Sans-IO line framer: bytes in, candidate sentences out (without CR/LF).

    A sentence runs from ``$`` or ``!`` to the first CR or LF, so CRLF, LFCR, CR
    and LF endings all work (the second terminator byte falls between sentences
    and is ignored). Anything else between sentences is garbage (counted). A
    start delimiter or a non-printable byte (NUL, binary) inside a sentence
    aborts it; a line longer than ``max_sentence_bytes`` is dropped (counted as
    ``overlong``) and skipped to the next start delimiter. Memory held between
    calls is at most ``max_sentence_bytes``.
    """

    def __init__(
        self,
        max_sentence_bytes: int = DEFAULT_MAX_SENTENCE_BYTES,
        *,
        stats: NmeaStats | None = None,
    ) -> None:
        if not NMEA_MAX_SENTENCE_BYTES <= max_sentence_bytes <= 65536:
            raise ValueError(f"max_sentence_bytes {max_sentence_bytes} outside 82..65536")
        self._max = max_sentence_bytes
        self._buf: bytearray | None = None  # None: hunting for a start delimiter
        # ``stats`` lets NmeaDecoder keep one set of counters for both layers.
        self._stats = stats if stats is not None else NmeaStats()

    @property
    def stats(self) -> NmeaStats:
        return replace(self._stats)

    @property
    def buffered_bytes(self) -> int:
        """Bytes of an unfinished sentence held for the next feed."""
        return 0 if self._buf is None else len(self._buf)

    def _count_skipped(self, chunk: bytes) -> None:
        # Line terminators between sentences are normal, not garbage.
        self._stats.garbage_bytes += len(chunk) - chunk.count(b"\r") - chunk.count(b"\n")

    def _drop_partial(self, extra: int = 0) -> None:
        assert self._buf is not None
        self._stats.garbage_bytes += len(self._buf) + extra
        self._buf = None

    def feed(self, data: bytes) -> list[bytes]:
        """Consume ``data``; return the sentences it completed, in order."""
        out: list[bytes] = []
        i, n = 0, len(data)
        while i < n:
            if self._buf is None:
                i = self._hunt(data, i)
                continue
            run_end = _RE_BODY.match(data, i).end()
            if len(self._buf) + (run_end - i) > self._max:
                self._stats.overlong += 1
                self._drop_partial(run_end - i)
                i = run_end
                # Keep skipping the rest of this line in _hunt (as garbage).
                continue
            self._buf += data[i:run_end]
            i = run_end
            if i < n:
                i = self._end_of_run(data[i], i, out)
        return out

    def _hunt(self, data: bytes, i: int) -> int:
        match = _RE_START.search(data, i)
        end = match.start() if match else len(data)
        self._count_skipped(data[i:end])
        if match is None:
            return len(data)
        self._buf = bytearray(data[end : end + 1])
        return end + 1

    def _end_of_run(self, byte: int, i: int, out: list[bytes]) -> int:
        """Handle the byte that ended a printable run; return the next index."""
        if byte in (_CR, _LF):
            assert self._buf is not None
            out.append(bytes(self._buf))
            self._stats.sentences += 1
            self._buf = None
            return i + 1
        if byte in _START_BYTES:
            self._drop_partial()  # cut short; the new delimiter starts over
            return i
        self._drop_partial(1)  # NUL or binary inside a sentence
        return i + 1


# --------------------------------------------------------------------------- #
# Field access (pynmeagps or the fast path underneath)
# --------------------------------------------------------------------------- #

# The only time and date layouts NMEA 0183 has: hhmmss with optional decimal
# seconds (strptime's %f takes at most 6 digits), ddmmyy. ASCII digits only.
_RE_TIME = re.compile(r"([0-9]{2})([0-9]{2})([0-9]{2})(?:\.([0-9]{1,6}))?")
_RE_DATE = re.compile(r"([0-9]{2})([0-9]{2})([0-9]{2})")


class _Fields:
    """One sentence's typed field values next to their raw text, by field name.

    Built either from a pynmeagps message (:meth:`from_pynmeagps`, the decoder
    of record) or straight from the comma-separated text by the fast path
    (:func:`_fields_fast`), with pynmeagps' names in both cases. pynmeagps
    turns a field it cannot convert into ``""``; pairing each value with its
    raw text lets us tell "empty" (None) from "garbage" (malformed).
    """

    __slots__ = ("what", "raw", "values")

    def __init__(self, what: str, raw: dict[str, str], values: dict[str, object]) -> None:
        self.what = what
        self.raw = raw  # field name -> text, surrounding blanks stripped
        self.values = values  # field name -> pynmeagps-typed value

    @classmethod
    def from_pynmeagps(cls, msg: object, what: str) -> _Fields:
        # pynmeagps sets one attribute per payload field, in payload order
        # (none for the fields a short sentence lacks).
        names = [name for name in vars(msg) if not name.startswith("_")]
        payload = list(getattr(msg, "payload", []) or [])
        raw = {name: str(text).strip() for name, text in zip(names, payload)}
        return cls(what, raw, {name: getattr(msg, name) for name in names})

    def text(self, name: str) -> str:
        return self.raw.get(name, "")

    def _bad(self, name: str, reason: str = "bad value") -> NmeaMalformedError:
        return NmeaMalformedError(f"{self.what}: field {name}={self.text(name)!r}: {reason}")

    def number(self, name: str, *, required: bool = False) -> float | None:
        if self.text(name) == "":
            if required:
                raise self._bad(name, "missing")
            return None
        value = self.values.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self._bad(name)
        if not math.isfinite(value):
            raise self._bad(name, "not finite")
        return float(value)

    def integer(self, name: str, *, required: bool = False) -> int | None:
        if self.text(name) == "":
            if required:
                raise self._bad(name, "missing")
            return None
        value = self.values.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._bad(name)
        return value

    def time(self, name: str) -> dt.time | None:
        text = self.text(name)
        if text == "":
            return None
        value = self.values.get(name)
        # strptime (pynmeagps) also takes one-digit hours, minutes or seconds:
        # "1235.19" would read as 12:03:05.19. Only hhmmss[.f] is NMEA.
        if not isinstance(value, dt.time) or _RE_TIME.fullmatch(text) is None:
            raise self._bad(name, "not hhmmss.ss")
        return value

    def date(self, name: str) -> dt.date | None:
        text = self.text(name)
        if text == "":
            return None
        value = self.values.get(name)
        # As for times: strptime would read "1194" as 1994-01-01; NMEA is ddmmyy.
        if not isinstance(value, dt.date) or _RE_DATE.fullmatch(text) is None:
            raise self._bad(name, "not ddmmyy")
        return value

    def char(self, name: str, allowed: str) -> str | None:
        text = self.text(name)
        if text == "":
            return None
        if len(text) != 1 or text not in allowed:
            raise self._bad(name, f"not one of {allowed!r}")
        return text

    def string(self, name: str) -> str | None:
        return self.text(name) or None




def _check_range(what: str, name: str, value: float | None, lo: float, hi: float) -> None:
    if value is not None and not lo <= value <= hi:
        raise NmeaRangeError(f"{what}: {name} {value} outside [{lo}, {hi}]")


def _angle_360(f: _Fields, name: str) -> float | None:
    """A heading/course field: 0..360 accepted, returned in [0, 360)."""
    value = f.number(name)
    _check_range(f.what, name, value, 0.0, 360.0)
    return None if value is None else wrap_heading_deg(value)


def _axis_180(f: _Fields, name: str) -> float | None:
    """An axis orientation (GST error ellipse): -1.1 deg is the same axis as
    178.9 deg, so a negative value (down to one turn) is turned by half turns
    into [0, 180) rather than refused; 0..360 is kept as sent (in [0, 360))."""
    value = f.number(name)
    _check_range(f.what, name, value, -360.0, 360.0)
    if value is None:
        return None
    while value < 0.0:
        value += 180.0
    return wrap_heading_deg(value)


def _non_negative(f: _Fields, name: str) -> float | None:
    value = f.number(name)
    _check_range(f.what, name, value, 0.0, math.inf)
    return value


def _count(f: _Fields, name: str) -> int | None:
    value = f.integer(name)
    _check_range(f.what, name, value, 0, 999)
    return value


# ddmm.mmm / dddmm.mmm as NMEA 0183 lays them out (pynmeagps needs the '.' too).
_RE_LAT = re.compile(r"^(\d{2})(\d{2}\.\d*)$")
_RE_LON = re.compile(r"^(\d{3})(\d{2}\.\d*)$")


def _coordinate(
    f: _Fields, name: str, hemi_name: str, pattern: re.Pattern[str], limit_deg: float, hemis: str
) -> float | None:
    """Signed degrees from a (d)ddmm.mmmm field and its hemisphere letter.

    The magnitude is pynmeagps' (rounded to 1e-10 deg, about 11 µm; the fast
    path computes it the same way); the text is checked here because pynmeagps
    accepts 61 minutes and 99 degrees. The sign comes from the hemisphere
    letter as checked here: pynmeagps compares the unstripped text with "S"/"W",
    so a blank-padded " S" would otherwise come out north.
    """
    text = f.text(name)
    if text == "":
        return None
    match = pattern.match(text)
    if match is None:
        raise f._bad(name, "not (d)ddmm.mmmm")
    hemi = f.char(hemi_name, hemis)
    if hemi is None:
        raise f._bad(hemi_name, "hemisphere missing")
    minutes = float(match.group(2))
    if minutes >= 60.0:
        raise NmeaRangeError(f"{f.what}: {name} minutes {minutes} >= 60")
    value = f.number(name, required=True)
    assert value is not None
    magnitude = abs(value)
    _check_range(f.what, name, magnitude, 0.0, limit_deg)
    return -magnitude if hemi in "SW" else magnitude


def _lat_lon(f: _Fields) -> tuple[float | None, float | None]:
    lat = _coordinate(f, "lat", "NS", _RE_LAT, 90.0, "NS")
    lon = _coordinate(f, "lon", "EW", _RE_LON, 180.0, "EW")
    if (lat is None) != (lon is None):
        raise NmeaMalformedError(f"{f.what}: latitude and longitude must come together")
    return lat, lon


def _signed_ew(f: _Fields, value_name: str, ew_name: str) -> float | None:
    """A magnitude with an E/W letter (variation, deviation): east positive."""
    value = f.number(value_name)
    if value is None:
        return None
    ew = f.char(ew_name, "EW")
    if ew is None:
        raise f._bad(ew_name, "E/W missing")
    _check_range(f.what, value_name, value, 0.0, 180.0)
    return value if ew == "E" else -value


# --------------------------------------------------------------------------- #
# Per-sentence decoders
# --------------------------------------------------------------------------- #

_MODE_LETTERS = "ADEFMNPRS"


def _decode_gga(f: _Fields, talker: str) -> GgaMessage:
    lat, lon = _lat_lon(f)
    quality = f.integer("quality", required=True)
    assert quality is not None
    _check_range(f.what, "quality", quality, 0, 9)
    alt = f.number("alt")
    _check_range(f.what, "alt", alt, -1000.0, 100_000.0)
    sep = f.number("sep")
    _check_range(f.what, "sep", sep, -200.0, 200.0)
    return GgaMessage(
        talker=talker,
        utc_time=f.time("time"),
        lat_deg=lat,
        lon_deg=lon,
        quality=quality,
        sats=_count(f, "numSV"),
        hdop=_non_negative(f, "HDOP"),
        alt_m=alt,
        geoid_separation_m=sep,
        diff_age_s=_non_negative(f, "diffAge"),
        diff_station=f.string("diffStation"),
    )


def _decode_rmc(f: _Fields, talker: str) -> RmcMessage:
    status = f.char("status", "AV")
    if status is None:
        raise f._bad("status", "missing")
    lat, lon = _lat_lon(f)
    speed_kn = _non_negative(f, "spd")
    return RmcMessage(
        talker=talker,
        utc_time=f.time("time"),
        utc_date=f.date("date"),
        valid=status == "A",
        lat_deg=lat,
        lon_deg=lon,
        speed_mps=None if speed_kn is None else speed_kn * KNOT_MPS,
        course_deg=_angle_360(f, "cog"),
        magnetic_variation_deg=_signed_ew(f, "mv", "mvEW"),
        mode=f.char("posMode", _MODE_LETTERS),
    )


def _decode_vtg(f: _Fields, talker: str) -> VtgMessage:
    # Prefer km/h: printed with the same decimals as knots, it is 1.85x finer.
    speed_kmh = _non_negative(f, "sogk")
    speed_kn = _non_negative(f, "sogn")
    if speed_kmh is not None:
        speed = speed_kmh * KMH_MPS
    elif speed_kn is not None:
        speed = speed_kn * KNOT_MPS
    else:
        speed = None
    return VtgMessage(
        talker=talker,
        course_true_deg=_angle_360(f, "cogt"),
        course_magnetic_deg=_angle_360(f, "cogm"),
        speed_mps=speed,
        mode=f.char("posMode", _MODE_LETTERS),
    )


def _decode_gst(f: _Fields, talker: str) -> GstMessage:
    return GstMessage(
        talker=talker,
        utc_time=f.time("time"),
        rms_m=_non_negative(f, "rangeRms"),
        semi_major_m=_non_negative(f, "stdMajor"),
        semi_minor_m=_non_negative(f, "stdMinor"),
        orientation_deg=_axis_180(f, "orient"),
        sigma_lat_m=_non_negative(f, "stdLat"),
        sigma_lon_m=_non_negative(f, "stdLong"),
        sigma_alt_m=_non_negative(f, "stdAlt"),
    )


def _decode_hdt(f: _Fields, talker: str) -> HdtMessage | None:
    heading = _angle_360(f, "headingT")
    if heading is None:
        # An empty HDT is how a receiver says "no heading"; treat it as absent.
        return None
    return HdtMessage(talker=talker, heading_deg=heading)


def _decode_hdg(f: _Fields, talker: str) -> HdgMessage | None:
    heading = _angle_360(f, "headingM")
    if heading is None:
        return None
    return HdgMessage(
        talker=talker,
        sensor_heading_deg=heading,
        deviation_deg=_signed_ew(f, "deviation", "deviationEW"),
        variation_deg=_signed_ew(f, "variation", "variationEW"),
    )


def _decode_avr(f: _Fields) -> AvrMessage:
    # Field 3/5/7 are the literal labels "Yaw", "Tilt", "Roll"; newer firmware
    # puts roll in 6-7 and leaves tilt empty (Trimble receiver help, PTNL,AVR).
    yaw = f.number("yaw")
    _check_range(f.what, "yaw", yaw, -360.0, 360.0)
    tilt = f.number("tilt")
    _check_range(f.what, "tilt", tilt, -90.0, 90.0)
    roll = f.number("roll")
    _check_range(f.what, "roll", roll, -90.0, 90.0)
    code = f.integer("gpsQual", required=True)
    assert code is not None
    if code not in _AVR_TO_GGA:
        raise NmeaRangeError(f"{f.what}: GPS quality {code} not in 0..4")
    return AvrMessage(
        utc_time=f.time("utctime"),
        yaw_deg=None if yaw is None else wrap_heading_deg(yaw),
        tilt_deg=tilt,
        roll_deg=roll,
        baseline_m=_non_negative(f, "range"),
        trimble_quality=code,
        quality=int(_AVR_TO_GGA[TrimbleAvrQuality(code)]),
        pdop=_non_negative(f, "PDOP"),
        sats=_count(f, "sip"),
    )


def _decode_hpr(f: _Fields, talker: str) -> HprMessage:
    pitch = f.number("pitch")
    _check_range(f.what, "pitch", pitch, -90.0, 90.0)
    roll = f.number("roll")
    _check_range(f.what, "roll", roll, -180.0, 180.0)
    code = f.integer("quality", required=True)
    assert code is not None
    _check_range(f.what, "quality", code, 0, 9)
    return HprMessage(
        talker=talker,
        utc_time=f.time("time"),
        heading_deg=_angle_360(f, "heading"),
        pitch_deg=pitch,
        roll_deg=roll,
        unicore_quality=code,
        quality=code,  # same codes as GGA (see class docstring and docs/nmea.md)
        sats=_count(f, "svid"),
        diff_age_s=_non_negative(f, "diffAge"),
        station_id=f.string("stationID"),
    )


# GNS mode letters (NMEA 4.x) to the GGA scale; the best letter of any
# constellation is the solution's (S, simulator, whatever else is there).
_GNS_QUALITY = MappingProxyType({
    "R": GgaQuality.RTK_FIXED,
    "F": GgaQuality.RTK_FLOAT,
    "P": GgaQuality.PPS,
    "D": GgaQuality.DGPS,
    "A": GgaQuality.GPS,
    "E": GgaQuality.DEAD_RECKONING,
    "M": GgaQuality.MANUAL,
    "N": GgaQuality.INVALID,
})
_GNS_RANK = "RFPDAEMN"


def gns_quality(modes: str) -> int:
    """The GGA-scale quality of a GNS mode field ("RR", "AN", "NNNNNN"...)."""
    if "S" in modes:
        return int(GgaQuality.SIMULATION)
    for letter in _GNS_RANK:
        if letter in modes:
            return int(_GNS_QUALITY[letter])
    return int(GgaQuality.INVALID)


def _decode_gns(f: _Fields, talker: str) -> GnsMessage:
    lat, lon = _lat_lon(f)
    modes = f.text("posMode").upper()
    if not modes or any(c not in "NADPRFEMS" for c in modes) or len(modes) > 8:
        raise f._bad("posMode", "not a string of mode letters N A D P R F E M S")
    alt = f.number("alt")
    _check_range(f.what, "alt", alt, -1000.0, 100_000.0)
    sep = f.number("sep")
    _check_range(f.what, "sep", sep, -200.0, 200.0)
    return GnsMessage(
        talker=talker,
        utc_time=f.time("time"),
        lat_deg=lat,
        lon_deg=lon,
        modes=modes,
        quality=gns_quality(modes),
        sats=_count(f, "numSV"),
        hdop=_non_negative(f, "HDOP"),
        alt_m=alt,
        geoid_separation_m=sep,
        diff_age_s=_non_negative(f, "diffAge"),
        diff_station=f.string("diffStation"),
        nav_status=f.char("navStatus", "SCUV"),
    )


def _hex_id(f: _Fields, name: str) -> int | None:
    text = f.text(name)
    if text == "":
        return None
    try:
        return int(text, 16)
    except ValueError:
        raise f._bad(name, "not a hex id") from None


def _decode_gsa(f: _Fields, talker: str) -> GsaMessage:
    fix_type = f.integer("navMode")
    _check_range(f.what, "navMode", fix_type, 1, 3)
    ids = []
    for i in range(1, 13):
        sv = f.integer(f"svid_{i:02d}")
        _check_range(f.what, f"svid_{i:02d}", sv, 0, 999)
        if sv is not None:
            ids.append(sv)
    return GsaMessage(
        talker=talker,
        op_mode=f.char("opMode", "MA"),
        fix_type=fix_type,
        sv_ids=tuple(ids),
        pdop=_non_negative(f, "PDOP"),
        hdop=_non_negative(f, "HDOP"),
        vdop=_non_negative(f, "VDOP"),
        system_id=_hex_id(f, "systemId"),
    )


def _decode_gsv(f: _Fields, talker: str) -> GsvMessage:
    num_msgs = f.integer("numMsg", required=True)
    msg_num = f.integer("msgNum", required=True)
    in_view = f.integer("numSV", required=True)
    assert num_msgs is not None and msg_num is not None and in_view is not None
    _check_range(f.what, "numMsg", num_msgs, 1, 99)
    _check_range(f.what, "msgNum", msg_num, 1, num_msgs)
    _check_range(f.what, "numSV", in_view, 0, 999)
    sats = []
    i = 1
    while f"svid_{i:02d}" in f.raw:
        sv = f.integer(f"svid_{i:02d}")
        elev = f.integer(f"elv_{i:02d}")
        az = f.integer(f"az_{i:02d}")
        cno = f.integer(f"cno_{i:02d}")
        _check_range(f.what, f"elv_{i:02d}", elev, -90, 90)
        _check_range(f.what, f"az_{i:02d}", az, 0, 360)
        _check_range(f.what, f"cno_{i:02d}", cno, 0, 99)
        if sv is not None:
            sats.append(SkySatellite(sv, elev, None if az is None else az % 360, cno))
        i += 1
    signal = f.text("signalID") or None
    return GsvMessage(talker=talker, num_msgs=num_msgs, msg_num=msg_num, sats_in_view=in_view,
                      satellites=tuple(sats), signal_id=signal)


def _decode_zda(f: _Fields, talker: str) -> ZdaMessage:
    day, month, year = f.integer("day"), f.integer("month"), f.integer("year")
    date = None
    if day is not None or month is not None or year is not None:
        if day is None or month is None or year is None:
            raise f._bad("day", "day, month and year must come together")
        try:
            date = dt.date(year, month, day)
        except ValueError as err:
            raise NmeaRangeError(f"{f.what}: date {year}-{month}-{day}: {err}") from err
    zone = []
    for name, limit in (("ltzh", 13), ("ltzn", 59)):
        text = f.text(name)  # pynmeagps keeps these as text ("-05")
        if text == "":
            zone.append(None)
            continue
        if not re.fullmatch(r"[+-]?[0-9]{1,2}", text):
            raise f._bad(name, "not a zone offset")
        zone.append(int(text))
        _check_range(f.what, name, zone[-1], -limit, limit)
    hours, minutes = zone
    return ZdaMessage(talker=talker, utc_time=f.time("time"), utc_date=date, zone_hours=hours, zone_minutes=minutes)


# THS mode indicator (NMEA 4.x) on the GGA scale; A is "as good as the fix".
_THS_QUALITY = MappingProxyType({
    "A": None,
    "E": int(GgaQuality.DEAD_RECKONING),
    "M": int(GgaQuality.MANUAL),
    "S": int(GgaQuality.SIMULATION),
})


def _decode_ths(f: _Fields, talker: str) -> ThsMessage | None:
    mode = f.char("mi", "AEMSV")
    heading = _angle_360(f, "headt")
    if heading is None or mode in (None, "V"):
        return None  # no heading, or one the receiver says is not valid
    return ThsMessage(talker=talker, heading_deg=heading, mode=mode, quality=_THS_QUALITY[mode])


def _decode_gbs(f: _Fields, talker: str) -> GbsMessage:
    err = {}
    for name in ("errLat", "errLon", "errAlt"):
        # Signed in receivers' output (u-blox prints -0.031): the size is what counts.
        err[name] = f.number(name)
        _check_range(f.what, name, err[name], -1e5, 1e5)
    prob = f.number("prob")
    _check_range(f.what, "prob", prob, 0.0, 1.0)
    bias = f.number("bias")
    _check_range(f.what, "bias", bias, -1e6, 1e6)
    return GbsMessage(
        talker=talker,
        utc_time=f.time("time"),
        err_lat_m=err["errLat"],
        err_lon_m=err["errLon"],
        err_alt_m=err["errAlt"],
        failed_svid=_count(f, "svid"),
        failed_probability=prob,
        bias_m=bias,
        bias_sigma_m=_non_negative(f, "stddev"),
    )


_STANDARD = MappingProxyType({
    "GGA": _decode_gga,
    "RMC": _decode_rmc,
    "VTG": _decode_vtg,
    "GST": _decode_gst,
    "HDT": _decode_hdt,
    "HDG": _decode_hdg,
    "HPR": _decode_hpr,
    "GNS": _decode_gns,
    "GSA": _decode_gsa,
    "GSV": _decode_gsv,
    "ZDA": _decode_zda,
    "THS": _decode_ths,
    "GBS": _decode_gbs,
})

# An address starting with 'P' is proprietary (NMEA 0183: 'P' + maker code),
# never a talker: "$PAHDT" is no HDT, and pynmeagps reads it as msgID "AHDT".
_RE_TALKER = re.compile(r"^[A-OQ-Z][A-Z]$")

_PYNMEAGPS_ERRORS = (
    NMEAParseError,
    NMEATypeError,
    NMEAMessageError,
    NMEAStreamError,
    ValueError,
    TypeError,
    IndexError,
    KeyError,
    AttributeError,
    ArithmeticError,
)


def _identify(content: bytes) -> tuple[str, str] | None:
    """(talker, type) for a sentence rowpilot decodes, else None."""
    address, _, rest = content.partition(b",")
    text = address.decode("ascii")
    if text == "PTNL":
        if rest.split(b",", 1)[0] == b"AVR":
            return "P", "AVR"
        return None
    # Six-letter variants such as Unicore's GGAH/RMCH describe the *secondary*
    # antenna; they must never be taken for the primary position.
    if len(text) != 5 or not _RE_TALKER.match(text[:2]) or text[2:] not in _STANDARD:
        return None
    return text[:2], text[2:]


# --------------------------------------------------------------------------- #
# Fast path for the sentences a receiver sends every epoch
# --------------------------------------------------------------------------- #
# pynmeagps' NMEAReader.parse was 58 % of the GNSS parse path and alone tops out
# below the 20,000 sentences/s goal (docs/nmea.md, "Fast path"). For GGA, RMC,
# VTG, GST and HDT the _Fields view is built straight from the comma-separated
# text instead, laid out by pynmeagps' own payload definitions (so the field
# names and types are pynmeagps') and typed with pynmeagps' semantics: "" stays
# "" (the re-checks make it None), float()/int() for DE/IN fields and a failure
# there is malformed (pynmeagps raises NMEATypeError), a lat/lon, time or date
# it cannot read becomes "" (malformed for the re-checks). tests/test_nmea.py
# holds the fast path to the pynmeagps path, message for message.

_Converter = Callable[[str], object]


def _as_text(text: str) -> str:
    """pynmeagps CH/ST/LAD/LND: the text as it stands."""
    return text


def _to_float(text: str) -> float | str:
    """pynmeagps DE: ``float()``; a ValueError means malformed."""
    return float(text) if text else text


def _to_int(text: str) -> int | str:
    """pynmeagps IN: ``int()``; a ValueError means malformed."""
    return int(text) if text else text


def _to_degrees(text: str) -> float | str:
    """pynmeagps LA/LN: unsigned degrees from (d)ddmm.mmmm, "" if unreadable.

    Same arithmetic as pynmeagps (degrees before the two minute digits that
    precede the '.', rounded to 1e-10 deg) so both paths agree to the bit; the
    layout itself is checked by :func:`_coordinate`, the sign applied there.
    """
    dot = text.find(".")
    if dot < 4:
        return ""
    try:
        return round(abs(float(text[: dot - 2])) + float(text[dot - 2 :]) / 60, 10)
    except ValueError:
        return ""


def _to_time(text: str) -> dt.time | str:
    """pynmeagps TM without strptime: hhmmss[.f] to a time, else ""."""
    match = _RE_TIME.fullmatch(text)
    if match is None:
        return ""
    hours, minutes, seconds, fraction = match.groups()
    micros = int(fraction.ljust(6, "0")) if fraction else 0
    try:  # datetime refuses hour 24, minute 60 and second 60 as strptime does
        return dt.time(int(hours), int(minutes), int(seconds), micros)
    except ValueError:
        return ""


def _to_date(text: str) -> dt.date | str:
    """pynmeagps DT without strptime: ddmmyy to a date, else "".

    The century follows strptime's ``%y`` (POSIX): 69-99 are 19xx, 00-68 20xx.
    """
    match = _RE_DATE.fullmatch(text)
    if match is None:
        return ""
    day, month, year = (int(part) for part in match.groups())
    try:
        return dt.date(year + (1900 if year >= 69 else 2000), month, day)
    except ValueError:
        return ""


_FAST_CONVERTERS: MappingProxyType[str, _Converter] = MappingProxyType({
    CH: _as_text,
    ST: _as_text,
    LAD: _as_text,
    LND: _as_text,
    DE: _to_float,
    IN: _to_int,
    LA: _to_degrees,
    LN: _to_degrees,
    TM: _to_time,
    DT: _to_date,
})

FAST_SENTENCES = ("GGA", "RMC", "VTG", "GST", "HDT")
"""Sentence types :func:`decode_sentence` decodes without pynmeagps by default."""


def _fast_layout(sentence: str) -> tuple[tuple[str, _Converter], ...] | None:
    """pynmeagps' GET payload definition as (name, converter) pairs, or None
    when it has anything the fast path does not handle (a repeating group, a
    type not in _FAST_CONVERTERS): such a sentence simply stays on pynmeagps."""
    definition = NMEA_PAYLOADS_GET.get(sentence)
    if not definition:
        return None
    layout = []
    for name, kind in definition.items():
        if not isinstance(kind, str) or kind not in _FAST_CONVERTERS:
            return None
        layout.append((name, _FAST_CONVERTERS[kind]))
    return tuple(layout)


_FAST_LAYOUTS = MappingProxyType({
    sentence: layout for sentence in FAST_SENTENCES if (layout := _fast_layout(sentence)) is not None
})


def _fields_fast(
    content: bytes, layout: tuple[tuple[str, _Converter], ...], what: str
) -> _Fields:
    """The _Fields view of a checksum-verified sentence, without pynmeagps."""
    texts = content.decode("ascii").split(",")
    raw: dict[str, str] = {}
    values: dict[str, object] = {}
    # zip stops at the shorter, as pynmeagps does: fields a short sentence
    # lacks are absent (None), fields beyond the definition are ignored.
    for (name, convert), text in zip(layout, texts[1:]):  # texts[0]: address
        raw[name] = text.strip()
        try:
            values[name] = convert(text)
        except (ValueError, OverflowError) as err:
            raise NmeaMalformedError(f"{what}: field {name}={text!r}: {err}") from err
    return _Fields(what, raw, values)


def _fields_pynmeagps(raw: bytes, what: str) -> _Fields:
    """The _Fields view through pynmeagps, the decoder of record."""
    line = raw.rstrip(b"\r\n") + b"\r\n"
    try:
        # The checksum was verified already; pynmeagps need not do it again.
        msg = NMEAReader.parse(line, validate=VALNONE, msgmode=GET)
    except _PYNMEAGPS_ERRORS as err:
        raise NmeaMalformedError(f"{what}: {err}") from err
    if msg is None:
        raise NmeaMalformedError(f"{what}: pynmeagps does not know it")
    return _Fields.from_pynmeagps(msg, what)


def decode_sentence(raw: bytes, *, fast: bool = True) -> NmeaMessage | None:
    """Decode one sentence (trailing CR/LF optional).

    Returns None for a valid sentence of a type rowpilot does not decode (and
    for an empty HDT/HDG, the receiver's "no heading"). Raises
    :class:`NmeaChecksumError`, :class:`NmeaMissingChecksumError`,
    :class:`NmeaMalformedError` or :class:`NmeaRangeError` (all
    :class:`~protocol.errors.NmeaError`) for everything else.

    ``fast`` (default) splits and types the :data:`FAST_SENTENCES` here;
    ``fast=False`` sends every sentence through pynmeagps, the reference the
    tests hold the fast path to. Both give the same message or the same error.
    """
    content = _strip_and_verify(raw)
    # '!' opens encapsulated sentences (AIS VDM...): checksummed, never ours.
    kind = _identify(content) if raw[0] == ord("$") else None
    if kind is None:
        return None
    talker, sentence = kind
    what = f"{talker}{sentence}" if sentence != "AVR" else "PTNL,AVR"
    layout = _FAST_LAYOUTS.get(sentence) if fast else None
    fields = _fields_pynmeagps(raw, what) if layout is None else _fields_fast(content, layout, what)
    try:
        if sentence == "AVR":
            return _decode_avr(fields)
        return _STANDARD[sentence](fields, talker)
    except NmeaError:
        raise
    except (ValueError, TypeError, OverflowError) as err:
        raise NmeaMalformedError(f"{what}: {err}") from err


class NmeaDecoder:
    """Framer plus decoder: bytes in, messages out; never raises.

    Every sentence that does not become a message lands in exactly one
    counter of :attr:`stats`.
    """

    def __init__(self, max_sentence_bytes: int = DEFAULT_MAX_SENTENCE_BYTES) -> None:
        self._stats = NmeaStats()
        self._framer = NmeaFramer(max_sentence_bytes, stats=self._stats)

    @property
    def stats(self) -> NmeaStats:
        return replace(self._stats)

    def feed(self, data: bytes) -> list[NmeaMessage]:
        out: list[NmeaMessage] = []
        for sentence in self._framer.feed(data):
            message = self._decode_counted(sentence)
            if message is not None:
                out.append(message)
        return out

    def feed_sized(self, data: bytes) -> list[tuple[NmeaMessage, int]]:
        """As :meth:`feed`, each message with its sentence's length on the
        line (CR LF included), for :meth:`EpochAssembler.feed`."""
        out: list[tuple[NmeaMessage, int]] = []
        for sentence in self._framer.feed(data):
            message = self._decode_counted(sentence)
            if message is not None:
                out.append((message, len(sentence) + 2))
        return out

    def _decode_counted(self, sentence: bytes) -> NmeaMessage | None:
        stats = self._stats
        try:
            message = decode_sentence(sentence)
        except NmeaChecksumError:
            stats.bad_checksum += 1
        except NmeaMissingChecksumError:
            stats.missing_checksum += 1
        except NmeaRangeError:
            stats.out_of_range += 1
        except NmeaError:
            stats.decode_errors += 1
        else:
            if message is None:
                stats.unknown += 1
            else:
                stats.decoded += 1
            return message
        return None


# --------------------------------------------------------------------------- #
# Epoch assembly
# --------------------------------------------------------------------------- #


class EpochPart(Enum):
    """What a receiver epoch can contain; sentences fill one part each."""

    POSITION = "position"  # GGA or GNS
    VELOCITY = "velocity"  # RMC or VTG
    ACCURACY = "accuracy"  # GST
    HEADING = "heading"  # HDT, THS, PTNL,AVR or HPR
    SKY = "sky"  # GSA, GSV
    DATE = "date"  # RMC or ZDA
    INTEGRITY = "integrity"  # GBS


ASSUMED_BAUD = 115200
"""Line rate assumed when none is given (a USB receiver, a pyserial URL)."""


@dataclass(frozen=True, slots=True)
class EpochAssemblerParams:
    """How the assembler times epochs (docs/nmea.md, "Epoch assembly").

    ``baud``: the line's rate (8N1: baud / 10 bytes/s), which bounds how long a
    sentence takes to arrive; None when unknown (:data:`ASSUMED_BAUD`).
    ``read_latency_s``: how late the host may see bytes (the serial driver,
    the service's poll). ``initial_period_s``: the inter-epoch period assumed
    until it is measured from the epochs' UTC times. ``learn_epochs``: how many
    epochs in a row must agree before a first or last sentence is learned.
    ``required``: optional; when set (it must hold POSITION), an epoch is
    also emitted the moment these parts are in, whatever was learned.
    """

    baud: int | None = None
    read_latency_s: float = 0.03
    initial_period_s: float = 1.0
    learn_epochs: int = 3
    required: frozenset[EpochPart] = frozenset()

    def __post_init__(self) -> None:
        if self.required and EpochPart.POSITION not in self.required:
            raise ValueError("required must include EpochPart.POSITION")
        if self.baud is not None and not 50 <= self.baud <= 10_000_000:
            raise ValueError(f"baud {self.baud} outside 50..10000000")
        if not 0.0 <= self.read_latency_s <= 1.0:
            raise ValueError("read_latency_s must be in [0, 1] s")
        if not 0.0 < self.initial_period_s <= 10.0:
            raise ValueError("initial_period_s must be in (0, 10] s")
        if not 1 <= self.learn_epochs <= 20:
            raise ValueError("learn_epochs must be in 1..20")

    @property
    def byte_rate(self) -> float:
        """Bytes per second on the line (start + 8 data + stop bits)."""
        return (self.baud or ASSUMED_BAUD) / 10.0


@dataclass(frozen=True, slots=True)
class SkyEntry:
    """One satellite in view: ``system`` is the talker of its GSV (GP, GL, GA, GB/BD, GQ, GI)."""

    system: str
    svid: int
    elevation_deg: int | None
    azimuth_deg: int | None
    snr_dbhz: int | None
    used: bool


@dataclass(frozen=True, slots=True)
class GnssEpoch:
    """One receiver epoch, merged. ``stamp`` is the receipt time (as given to
    :meth:`EpochAssembler.feed`) of the epoch's first sentence. ``complete``
    tells whether every usually sent (learned) and every required sentence was
    in; ``sentences`` lists the addresses merged, in arrival order;
    ``closed_by`` says what ended it (``complete``, ``next``, ``idle``,
    ``timeout``)."""

    stamp: float
    utc_time: dt.time
    utc_date: dt.date | None
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None  # above mean sea level
    geoid_separation_m: float | None
    quality: int
    sats: int | None
    hdop: float | None
    diff_age_s: float | None
    speed_mps: float | None
    course_deg: float | None
    sigma_lat_m: float | None
    sigma_lon_m: float | None
    sigma_alt_m: float | None
    heading_deg: float | None
    heading_quality: int | None  # GGA scale; None when the source (HDT, THS mode A) has none
    complete: bool
    gns_modes: str | None = None
    rms_m: float | None = None
    sigma_major_m: float | None = None
    sigma_minor_m: float | None = None
    sigma_orientation_deg: float | None = None
    pdop: float | None = None
    vdop: float | None = None
    fix_type: int | None = None  # GSA: 1 no fix, 2 2D, 3 3D
    sats_used: int | None = None  # GSA
    sats_in_view: int | None = None  # GSV
    satellites: tuple[SkyEntry, ...] = ()
    integrity_lat_m: float | None = None  # GBS expected errors
    integrity_lon_m: float | None = None
    integrity_alt_m: float | None = None
    integrity_failed_svid: int | None = None
    heading_source: str | None = None  # "HDT", "THS", "AVR", "HPR"
    sentences: tuple[str, ...] = ()
    closed_by: str = ""

    @property
    def ellipsoid_height_m(self) -> float | None:
        if self.alt_m is None or self.geoid_separation_m is None:
            return None
        return self.alt_m + self.geoid_separation_m


@dataclass(slots=True)
class EpochStats:
    emitted: int = 0
    incomplete: int = 0  # emitted without every learned / required sentence
    dropped_no_position: int = 0  # epochs that never got a GGA or GNS
    late: int = 0  # sentences for an epoch already emitted
    untimed_dropped: int = 0  # GGA/RMC/... without a UTC time (no fix yet)
    duplicates: int = 0  # the same timed sentence twice in one epoch
    closed_complete: int = 0  # on the learned last sentence (or the required parts)
    closed_next: int = 0  # by the next epoch's first sentence
    closed_idle: int = 0  # the line fell silent
    closed_timeout: int = 0  # a period went by without the learned last sentence
    unlearned: int = 0  # what was learned proved wrong (a sentence came late)


@dataclass(frozen=True, slots=True)
class LearnedCycle:
    """What the assembler has learned of the receiver (None: not yet)."""

    period_s: float | None
    first: str | None
    last: str | None
    usual: tuple[str, ...]
    idle_limit_s: float
    max_wait_s: float


_Token = tuple


@dataclass(slots=True)
class _OpenEpoch:
    key: dt.time | None
    stamp: float
    last: float
    msgs: dict[_Token, object] = field(default_factory=dict)
    tokens: list[_Token] = field(default_factory=list)


_TIMED = (GgaMessage, RmcMessage, GstMessage, GnsMessage, ZdaMessage, GbsMessage, AvrMessage, HprMessage)
_UNTIMED = (VtgMessage, HdtMessage, ThsMessage, GsaMessage, GsvMessage)
_KIND = MappingProxyType({
    GgaMessage: "GGA", RmcMessage: "RMC", GstMessage: "GST", GnsMessage: "GNS", ZdaMessage: "ZDA",
    GbsMessage: "GBS", AvrMessage: "AVR", HprMessage: "HPR", VtgMessage: "VTG", HdtMessage: "HDT",
    ThsMessage: "THS", GsaMessage: "GSA", GsvMessage: "GSV",
})
_PART_OF = MappingProxyType({
    "GGA": EpochPart.POSITION, "GNS": EpochPart.POSITION, "RMC": EpochPart.VELOCITY,
    "VTG": EpochPart.VELOCITY, "GST": EpochPart.ACCURACY, "HDT": EpochPart.HEADING,
    "THS": EpochPart.HEADING, "AVR": EpochPart.HEADING, "HPR": EpochPart.HEADING,
    "GSA": EpochPart.SKY, "GSV": EpochPart.SKY, "ZDA": EpochPart.DATE, "GBS": EpochPart.INTEGRITY,
})
_GSA_SYSTEMS = MappingProxyType({1: "GP", 2: "GL", 3: "GA", 4: "GB", 5: "GQ", 6: "GI"})
_SYSTEM_ALIASES = MappingProxyType({"BD": "GB"})


def _token(message: object) -> _Token:
    """What a sentence is within an epoch, from its own content: the same token
    twice means a new epoch began. GSV carries its sequence number (the last
    of a group is "end", so a group growing by one keeps its last token)."""
    kind = _KIND[type(message)]
    if isinstance(message, GsvMessage):
        number = "end" if message.msg_num >= message.num_msgs else message.msg_num
        return (kind, message.talker, message.signal_id, number)
    if isinstance(message, GsaMessage):
        # Without a system id (NMEA before 4.1) one talker may send several GSA
        # per epoch (u-blox GNGSA per constellation): numbered as they come.
        return (kind, message.talker, message.system_id) if message.system_id is not None else (
            kind, message.talker, None, 0)
    return (kind, getattr(message, "talker", "P"))


def _repeats(o: _OpenEpoch, token: _Token, message: object) -> bool:
    """Whether ``message`` is a second copy of a sentence the open epoch has,
    i.e. the next epoch's. A GSA without system id repeats one with the same
    talker when their satellites overlap (another constellation's GSA lists
    other satellites; the next epoch's lists mostly the same ones)."""
    if isinstance(message, GsaMessage) and message.system_id is None:
        ids = set(message.sv_ids)
        return bool(ids) and any(
            isinstance(m, GsaMessage) and m.system_id is None and m.talker == message.talker
            and ids & set(m.sv_ids) for m in o.msgs.values())
    return token in o.msgs


def _token_text(token: _Token) -> str:
    kind, talker, *rest = token
    if kind == "GSA" and rest[:2] == [None, 0]:
        rest = []  # the first GSA of a talker without system ids
    suffix = "".join(f":{r}" for r in rest if r is not None)
    return f"{talker}{kind}{suffix}" if kind != "AVR" else "PTNL,AVR"


def _seconds(t: dt.time) -> float:
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond / 1e6


class EpochAssembler:
    """Merge the sentences of one receiver epoch into one :class:`GnssEpoch`.

    Epochs are known by their UTC time (docs/nmea.md, "Epoch assembly"):

    - Timed sentences (GGA, GNS, RMC, GST, ZDA, GBS, PTNL,AVR, HPR) carry the
      epoch's UTC time of day, its key; untimed ones (VTG, HDT, THS, GSA, GSV)
      join the open epoch, or open one that the next timed sentence names (a
      receiver that sends HDT before GGA). Whatever the order, every sentence
      of an epoch merges into that epoch.
    - An epoch closes when the next epoch's first sentence arrives (a new UTC
      time, a sentence the open epoch already has, or the learned first
      sentence), when its learned last sentence arrives (minimal latency), when
      the line falls silent for longer than a sentence takes at the line's
      byte rate (before anything is learned), or, silent, one measured period
      after its first sentence (the learned last sentence did not come).
    - The assembler learns from the epochs themselves: the inter-epoch period
      (the UTC times), and the sentence that usually comes first and last
      (``learn_epochs`` epochs in a row). A sentence that comes after its
      epoch was emitted is counted late and undoes what made the epoch close
      early, so the next epochs wait for it again.
    - An epoch needs a position (GGA or GNS) to be emitted. Sentences without a
      UTC time (no fix yet) are ignored.
    """

    def __init__(self, params: EpochAssemblerParams | None = None) -> None:
        self._params = params or EpochAssemblerParams()
        p = self._params
        self._open: _OpenEpoch | None = None
        self._last_key: dt.time | None = None  # of the last closed epoch
        self._last_close: tuple[str, float] | None = None  # (reason, its last sentence's time)
        self._prev_key_s: float | None = None
        self._periods: deque[float] = deque(maxlen=9)
        self._lasts: deque[_Token] = deque(maxlen=p.learn_epochs)
        self._firsts: deque[_Token] = deque(maxlen=p.learn_epochs)
        self._sets: deque[frozenset[_Token]] = deque(maxlen=p.learn_epochs)
        self._last_token: _Token | None = None
        self._first_token: _Token | None = None
        self._usual: frozenset[_Token] = frozenset()
        self._extra_idle_s = 0.0
        self._activity: float | None = None
        self._stats = EpochStats()

    @property
    def stats(self) -> EpochStats:
        return replace(self._stats)

    # -- what has been learned ---------------------------------------------------------

    @property
    def period_s(self) -> float | None:
        """The measured inter-epoch period (median of the last UTC steps)."""
        if not self._periods:
            return None
        ordered = sorted(self._periods)
        return ordered[len(ordered) // 2]

    def idle_limit_s(self) -> float:
        """Line silence that ends a burst: longer than the longest NMEA sentence
        takes at the line's byte rate, plus the read latency (and whatever a
        late sentence showed was missing)."""
        p = self._params
        return 1.5 * NMEA_MAX_SENTENCE_BYTES / p.byte_rate + p.read_latency_s + self._extra_idle_s

    def max_wait_s(self) -> float:
        """Longest an epoch stays open after its first sentence: one period
        (by then the next epoch has begun) plus the idle limit."""
        period = self.period_s or self._params.initial_period_s
        return period + self.idle_limit_s()

    @property
    def learned(self) -> LearnedCycle:
        return LearnedCycle(
            period_s=self.period_s,
            first=None if self._first_token is None else _token_text(self._first_token),
            last=None if self._last_token is None else _token_text(self._last_token),
            usual=tuple(sorted(_token_text(t) for t in self._usual)),
            idle_limit_s=self.idle_limit_s(),
            max_wait_s=self.max_wait_s(),
        )

    # -- input -------------------------------------------------------------------------

    def activity(self, now: float) -> None:
        """Bytes arrived on the line at ``now`` (any bytes: the line is busy)."""
        if self._activity is None or now > self._activity:
            self._activity = now

    def poll(self, now: float) -> list[GnssEpoch]:
        """Close the open epoch once the line is idle (longer than a sentence
        takes): at once if nothing is learned yet, else once a period has also
        gone by since its first sentence (its learned last sentence did not come).

        An epoch that has its UTC time but no position yet is not closed by
        time: a late read (a loaded machine, a USB latency spike) must not lose
        it; its GGA or the next epoch closes it. Untimed sentences that no
        timed sentence claimed expire with the burst."""
        o = self._open
        if o is None:
            return []
        since_activity = now - max(self._activity if self._activity is not None else o.last, o.last)
        idle = since_activity >= self.idle_limit_s()
        if o.key is None:
            if idle:
                self._open = None
                self._stats.dropped_no_position += 1
            return []
        if not _has_position(o):
            return []
        if not idle:
            return []  # bytes still arriving: the burst is not over (a slow line)
        if self._last_token is None or self._params.required:
            return self._close("idle")
        if now - o.stamp >= self.max_wait_s():
            return self._close("timeout")  # the learned last sentence did not come
        return []

    def feed(self, message: NmeaMessage, now: float, size: int = 0) -> list[GnssEpoch]:
        """Take one decoded message received at ``now`` (seconds, any clock);
        ``size`` is its length on the line (:meth:`NmeaDecoder.feed_sized`)."""
        del size  # the byte rate bounds every sentence (idle_limit_s); lengths kept for callers
        out = self.poll(now)
        self.activity(now)
        if isinstance(message, _TIMED):
            key = message.utc_time
            if key is None:
                self._stats.untimed_dropped += 1
                return out
            if not self._join_timed(key, now, out):
                return out
        elif isinstance(message, _UNTIMED):
            self._join_untimed(message, now, out)
        else:
            return out  # HDG and the like are not part of a GNSS epoch
        o = self._open
        assert o is not None
        token = _token(message)
        if isinstance(message, GsaMessage) and message.system_id is None:
            token = (*token[:3], sum(1 for t in o.msgs if t[:3] == token[:3]))
        elif token in o.msgs:
            self._stats.duplicates += 1
            return out
        o.msgs[token] = message
        o.tokens.append(token)
        o.last = now
        if self._ready(o):
            out.extend(self._close("complete"))
        return out

    def _join_timed(self, key: dt.time, now: float, out: list[GnssEpoch]) -> bool:
        o = self._open
        if o is not None and o.key is not None and o.key != key:
            out.extend(self._close("next"))
            o = None
        if o is not None and o.key is None:
            if key == self._last_key:
                # The untimed sentences that opened this were the emitted epoch's tail.
                self._late(len(o.msgs) + 1)
                self._open = None
                return False
            o.key = key
            self._note_key(key)
        if self._open is None:
            if key == self._last_key:
                self._late(1)
                return False
            self._open = _OpenEpoch(key=key, stamp=now, last=now)
            self._note_key(key)
        return True

    def _join_untimed(self, message: object, now: float, out: list[GnssEpoch]) -> None:
        o = self._open
        token = _token(message)
        if o is not None and o.msgs and (_repeats(o, token, message) or token == self._first_token):
            out.extend(self._close("next"))
        if self._open is None:
            self._open = _OpenEpoch(key=None, stamp=now, last=now)

    def _note_key(self, key: dt.time) -> None:
        t = _seconds(key)
        if self._prev_key_s is not None:
            step = (t - self._prev_key_s) % 86400.0
            if 0.0 < step <= 10.0:
                self._periods.append(round(step, 6))
        self._prev_key_s = t

    def _late(self, count: int) -> None:
        self._stats.late += count
        if self._last_close is None:
            return
        reason, last_at = self._last_close
        if reason == "complete" and self._last_token is not None:
            # The learned last sentence is not the last: wait for natural ends again.
            self._last_token = None
            self._lasts.clear()
            self._stats.unlearned += 1
        elif reason == "idle" and self._activity is not None:
            # The burst had a longer pause than the idle limit: allow for it.
            gap = self._activity - last_at
            self._extra_idle_s = min(max(self._extra_idle_s, gap - self.idle_limit_s() + self._extra_idle_s + 0.01),
                                     1.0)
            self._stats.unlearned += 1

    def _ready(self, o: _OpenEpoch) -> bool:
        if o.key is None or not _has_position(o):
            return False
        required = self._params.required
        if required and required <= _parts_present(o):
            return True
        return self._last_token is not None and self._last_token in o.msgs

    def _close(self, reason: str) -> list[GnssEpoch]:
        o, self._open = self._open, None
        assert o is not None
        self._last_key = o.key
        self._last_close = (reason, o.last)
        if not _has_position(o) or o.key is None:
            self._stats.dropped_no_position += 1
            return []
        complete = self._usual <= o.msgs.keys() and self._params.required <= _parts_present(o)
        self._learn(o, natural=reason != "complete")
        setattr(self._stats, f"closed_{reason}", getattr(self._stats, f"closed_{reason}") + 1)
        self._stats.emitted += 1
        if not complete:
            self._stats.incomplete += 1
        return [_merge(o, complete, reason)]

    def _learn(self, o: _OpenEpoch, natural: bool) -> None:
        n = self._params.learn_epochs
        self._firsts.append(o.tokens[0])
        if len(self._firsts) == n and len(set(self._firsts)) == 1:
            self._first_token = self._firsts[0]
        if not natural:
            return
        self._lasts.append(o.tokens[-1])
        self._sets.append(frozenset(o.msgs))
        if len(self._sets) == n:
            self._usual = frozenset.intersection(*self._sets)
        if len(self._lasts) == n and len(set(self._lasts)) == 1:
            self._last_token = self._lasts[0]


def _has_position(o: _OpenEpoch) -> bool:
    return any(t[0] in ("GGA", "GNS") for t in o.msgs)


def _parts_present(o: _OpenEpoch) -> frozenset[EpochPart]:
    return frozenset(_PART_OF[t[0]] for t in o.msgs)


def _first_of(o: _OpenEpoch, kind: type) -> object | None:
    for message in o.msgs.values():
        if isinstance(message, kind):
            return message
    return None


def _merge(o: _OpenEpoch, complete: bool, reason: str) -> GnssEpoch:
    assert o.key is not None
    gga = _first_of(o, GgaMessage)
    gns = _first_of(o, GnsMessage)
    rmc = _first_of(o, RmcMessage)
    vtg = _first_of(o, VtgMessage)
    gst = _first_of(o, GstMessage)
    zda = _first_of(o, ZdaMessage)
    gbs = _first_of(o, GbsMessage)
    pos = gga if isinstance(gga, GgaMessage) else gns
    assert isinstance(pos, (GgaMessage, GnsMessage))
    speed = course = None
    # RMC first: it is timed, so certainly of this epoch; VTG fills the gaps.
    if isinstance(rmc, RmcMessage) and rmc.valid:
        speed, course = rmc.speed_mps, rmc.course_deg
    if isinstance(vtg, VtgMessage):
        speed = vtg.speed_mps if speed is None else speed
        course = vtg.course_true_deg if course is None else course
    heading_deg: float | None = None
    heading_quality: int | None = None
    heading_source: str | None = None
    # A dual-antenna heading with its own quality first, then HDT, then THS.
    for kind in (AvrMessage, HprMessage, HdtMessage, ThsMessage):
        h = _first_of(o, kind)
        if h is None:
            continue
        if isinstance(h, AvrMessage) and h.yaw_deg is not None:
            heading_deg, heading_quality, heading_source = h.yaw_deg, h.quality, "AVR"
        elif isinstance(h, HprMessage) and h.heading_deg is not None:
            heading_deg, heading_quality, heading_source = h.heading_deg, h.quality, "HPR"
        elif isinstance(h, HdtMessage):
            heading_deg, heading_source = h.heading_deg, "HDT"
        elif isinstance(h, ThsMessage):
            heading_deg, heading_quality, heading_source = h.heading_deg, h.quality, "THS"
        if heading_deg is not None:
            break
    # Sky: DOPs and the satellites used from GSA, those in view from GSV.
    gsas = [m for m in o.msgs.values() if isinstance(m, GsaMessage)]
    gsvs = [m for m in o.msgs.values() if isinstance(m, GsvMessage)]
    used: dict[str | None, set[int]] = {}
    for g in gsas:
        system = _GSA_SYSTEMS.get(g.system_id) if g.system_id is not None else None
        used.setdefault(system, set()).update(g.sv_ids)
    dops = next((g for g in gsas if g.pdop is not None or g.hdop is not None or g.vdop is not None), None)
    fix_type = max((g.fix_type for g in gsas if g.fix_type is not None), default=None)
    in_view: dict[str, int] = {}
    seen: dict[tuple[str, int], SkyEntry] = {}
    for g in gsvs:
        system = _SYSTEM_ALIASES.get(g.talker, g.talker)
        in_view[system] = max(in_view.get(system, 0), g.sats_in_view)
        for sat in g.satellites:
            is_used = sat.svid in used.get(system, ()) or sat.svid in used.get(None, ())
            previous = seen.get((system, sat.svid))
            snr = sat.snr_dbhz
            if previous is not None and previous.snr_dbhz is not None and (snr is None or previous.snr_dbhz > snr):
                snr = previous.snr_dbhz  # the strongest signal of the satellite
            seen[(system, sat.svid)] = SkyEntry(system, sat.svid, sat.elevation_deg, sat.azimuth_deg, snr, is_used)
    date = rmc.utc_date if isinstance(rmc, RmcMessage) and rmc.utc_date is not None else None
    if date is None and isinstance(zda, ZdaMessage):
        date = zda.utc_date
    is_gst = isinstance(gst, GstMessage)
    is_gbs = isinstance(gbs, GbsMessage)
    return GnssEpoch(
        stamp=o.stamp,
        utc_time=o.key,
        utc_date=date,
        lat_deg=pos.lat_deg,
        lon_deg=pos.lon_deg,
        alt_m=pos.alt_m,
        geoid_separation_m=pos.geoid_separation_m,
        quality=pos.quality,
        sats=pos.sats,
        hdop=pos.hdop if pos.hdop is not None else (dops.hdop if dops is not None else None),
        diff_age_s=pos.diff_age_s,
        speed_mps=speed,
        course_deg=course,
        sigma_lat_m=gst.sigma_lat_m if is_gst else None,
        sigma_lon_m=gst.sigma_lon_m if is_gst else None,
        sigma_alt_m=gst.sigma_alt_m if is_gst else None,
        heading_deg=heading_deg,
        heading_quality=heading_quality,
        complete=complete,
        gns_modes=gns.modes if isinstance(gns, GnsMessage) else None,
        rms_m=gst.rms_m if is_gst else None,
        sigma_major_m=gst.semi_major_m if is_gst else None,
        sigma_minor_m=gst.semi_minor_m if is_gst else None,
        sigma_orientation_deg=gst.orientation_deg if is_gst else None,
        pdop=dops.pdop if dops is not None else None,
        vdop=dops.vdop if dops is not None else None,
        fix_type=fix_type,
        sats_used=sum(len(ids) for ids in used.values()) if gsas else None,
        sats_in_view=sum(in_view.values()) if gsvs else None,
        satellites=tuple(seen.values()),
        integrity_lat_m=gbs.err_lat_m if is_gbs else None,
        integrity_lon_m=gbs.err_lon_m if is_gbs else None,
        integrity_alt_m=gbs.err_alt_m if is_gbs else None,
        integrity_failed_svid=gbs.failed_svid if is_gbs else None,
        heading_source=heading_source,
        sentences=tuple(_token_text(t) for t in o.tokens),
        closed_by=reason,
    )
