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
    orientation_deg: float | None  # of the semi-major axis, from true north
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


NmeaMessage = (
    GgaMessage
    | RmcMessage
    | VtgMessage
    | GstMessage
    | HdtMessage
    | HdgMessage
    | AvrMessage
    | HprMessage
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
        orientation_deg=_angle_360(f, "orient"),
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


_STANDARD = MappingProxyType({
    "GGA": _decode_gga,
    "RMC": _decode_rmc,
    "VTG": _decode_vtg,
    "GST": _decode_gst,
    "HDT": _decode_hdt,
    "HDG": _decode_hdg,
    "HPR": _decode_hpr,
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

    POSITION = "position"  # GGA
    VELOCITY = "velocity"  # RMC or VTG
    ACCURACY = "accuracy"  # GST
    HEADING = "heading"  # HDT, PTNL,AVR or HPR


@dataclass(frozen=True, slots=True)
class EpochAssemblerParams:
    """``required``: parts whose arrival emits the epoch at once (POSITION is
    always needed to emit at all). Put HEADING/ACCURACY in it when the receiver
    sends HDT/GST and you want them in the same epoch, at the cost of waiting
    for them. ``timeout_s``: longest wait after an epoch's first sentence;
    keep it below the receiver's output period."""

    required: frozenset[EpochPart] = frozenset({EpochPart.POSITION, EpochPart.VELOCITY})
    timeout_s: float = 0.1

    def __post_init__(self) -> None:
        if EpochPart.POSITION not in self.required:
            raise ValueError("required must include EpochPart.POSITION")
        if not self.timeout_s > 0.0:
            raise ValueError("timeout_s must be > 0")


@dataclass(frozen=True, slots=True)
class GnssEpoch:
    """One receiver epoch, merged. ``stamp`` is the receipt time (as given to
    :meth:`EpochAssembler.feed`) of the epoch's first sentence. ``complete``
    tells whether every required part was in."""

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
    heading_quality: int | None  # GGA scale; None when the source (HDT) has none
    complete: bool

    @property
    def ellipsoid_height_m(self) -> float | None:
        if self.alt_m is None or self.geoid_separation_m is None:
            return None
        return self.alt_m + self.geoid_separation_m


@dataclass(slots=True)
class EpochStats:
    emitted: int = 0
    incomplete: int = 0  # emitted without every required part
    dropped_no_position: int = 0  # epochs that never got a GGA
    late: int = 0  # sentences for an epoch already emitted
    untimed_dropped: int = 0  # GGA/RMC/... without a UTC time (no fix yet)


@dataclass(slots=True)
class _OpenEpoch:
    key: dt.time
    stamp: float
    parts: dict[str, object] = field(default_factory=dict)


_TIMED_SLOTS = MappingProxyType(
    {GgaMessage: "gga", RmcMessage: "rmc", GstMessage: "gst", AvrMessage: "heading", HprMessage: "heading"}
)
_UNTIMED_SLOTS = MappingProxyType({VtgMessage: "vtg", HdtMessage: "heading"})


def _parts_present(parts: dict[str, object]) -> frozenset[EpochPart]:
    present = set()
    if "gga" in parts:
        present.add(EpochPart.POSITION)
    if "rmc" in parts or "vtg" in parts:
        present.add(EpochPart.VELOCITY)
    if "gst" in parts:
        present.add(EpochPart.ACCURACY)
    if "heading" in parts:
        present.add(EpochPart.HEADING)
    return frozenset(present)


class EpochAssembler:
    """Merge one epoch's GGA, RMC/VTG, GST and heading into a :class:`GnssEpoch`.

    Rule (minimal latency, each epoch emitted once):

    - Timed sentences (GGA, RMC, GST, PTNL,AVR, HPR) carry the UTC time of day;
      that time is the epoch key. A new key closes the open epoch.
    - The open epoch is emitted the moment all ``required`` parts are in (for
      u-blox order RMC, VTG, GGA that is on the GGA itself), else when the next
      epoch's first timed sentence arrives, else on ``timeout_s`` (checked by
      :meth:`feed` and :meth:`poll`). Without a GGA it is dropped.
    - Untimed sentences (VTG, HDT) join the open epoch. If no epoch is open (it
      was already emitted) or the open one already has that part, they wait for
      the next epoch (receivers such as Hemisphere's send HDT *before* GGA),
      and are discarded if none opens within ``timeout_s``.
    - A sentence for an epoch already emitted is late and dropped.
    - Sentences without UTC time (no fix yet) are ignored.
    """

    def __init__(self, params: EpochAssemblerParams | None = None) -> None:
        self._params = params or EpochAssemblerParams()
        self._open: _OpenEpoch | None = None
        self._pending: dict[str, tuple[object, float]] = {}
        self._last_key: dt.time | None = None
        self._stats = EpochStats()

    @property
    def stats(self) -> EpochStats:
        return replace(self._stats)

    def poll(self, now: float) -> list[GnssEpoch]:
        """Emit the open epoch if its timeout has passed and it has its position.

        An epoch still waiting for its GGA is not closed by the timeout: a
        late read (a loaded machine, a USB latency spike) must not lose the
        epoch; it closes when its GGA or the next epoch's first sentence arrives.
        """
        out: list[GnssEpoch] = []
        if (self._open is not None and "gga" in self._open.parts
                and now - self._open.stamp >= self._params.timeout_s):
            out.extend(self._close())
        self._pending = {
            slot: (msg, stamp)
            for slot, (msg, stamp) in self._pending.items()
            if now - stamp < self._params.timeout_s
        }
        return out

    def feed(self, message: NmeaMessage, now: float) -> list[GnssEpoch]:
        """Take one decoded message received at ``now`` (seconds, any clock)."""
        out = self.poll(now)
        timed_slot = _TIMED_SLOTS.get(type(message))
        if timed_slot is not None:
            out.extend(self._feed_timed(message, timed_slot, now))
        elif type(message) in _UNTIMED_SLOTS:
            out.extend(self._feed_untimed(message, _UNTIMED_SLOTS[type(message)], now))
        # HDG and anything else is not part of a GNSS epoch.
        out.extend(self._emit_if_ready())
        return out

    def _feed_timed(self, message: object, slot: str, now: float) -> list[GnssEpoch]:
        key = getattr(message, "utc_time")
        if key is None:
            self._stats.untimed_dropped += 1
            return []
        out: list[GnssEpoch] = []
        if self._open is None or self._open.key != key:
            if key == self._last_key:
                self._stats.late += 1  # its epoch is out already; keep the open one
                return out
            if self._open is not None:
                out.extend(self._close())
            self._open = _OpenEpoch(key=key, stamp=now)
            self._adopt_pending(now)
        self._open.parts[slot] = message
        return out

    def _feed_untimed(self, message: object, slot: str, now: float) -> list[GnssEpoch]:
        out: list[GnssEpoch] = []
        if self._open is not None and slot in self._open.parts:
            # A second VTG/HDT means a new burst has begun.
            out.extend(self._close())
        if self._open is None:
            self._pending[slot] = (message, now)
        else:
            self._open.parts[slot] = message
        return out

    def _adopt_pending(self, now: float) -> None:
        assert self._open is not None
        for slot, (message, stamp) in self._pending.items():
            if now - stamp < self._params.timeout_s:
                self._open.parts[slot] = message
                self._open.stamp = min(self._open.stamp, stamp)
        self._pending.clear()

    def _emit_if_ready(self) -> list[GnssEpoch]:
        if self._open is None:
            return []
        if self._params.required <= _parts_present(self._open.parts):
            return self._close()
        return []

    def _close(self) -> list[GnssEpoch]:
        epoch, self._open = self._open, None
        assert epoch is not None
        self._last_key = epoch.key
        if "gga" not in epoch.parts:
            self._stats.dropped_no_position += 1
            return []
        complete = self._params.required <= _parts_present(epoch.parts)
        self._stats.emitted += 1
        if not complete:
            self._stats.incomplete += 1
        return [_merge(epoch, complete)]


def _merge(epoch: _OpenEpoch, complete: bool) -> GnssEpoch:
    gga = epoch.parts["gga"]
    assert isinstance(gga, GgaMessage)
    rmc = epoch.parts.get("rmc")
    vtg = epoch.parts.get("vtg")
    gst = epoch.parts.get("gst")
    heading = epoch.parts.get("heading")
    speed = course = None
    # RMC first: it is timed, so certainly of this epoch; VTG fills the gaps.
    if isinstance(rmc, RmcMessage) and rmc.valid:
        speed, course = rmc.speed_mps, rmc.course_deg
    if isinstance(vtg, VtgMessage):
        speed = vtg.speed_mps if speed is None else speed
        course = vtg.course_true_deg if course is None else course
    heading_deg: float | None = None
    heading_quality: int | None = None
    if isinstance(heading, HdtMessage):
        heading_deg = heading.heading_deg
    elif isinstance(heading, AvrMessage):
        heading_deg, heading_quality = heading.yaw_deg, heading.quality
    elif isinstance(heading, HprMessage):
        heading_deg, heading_quality = heading.heading_deg, heading.quality
    return GnssEpoch(
        stamp=epoch.stamp,
        utc_time=epoch.key,
        utc_date=rmc.utc_date if isinstance(rmc, RmcMessage) else None,
        lat_deg=gga.lat_deg,
        lon_deg=gga.lon_deg,
        alt_m=gga.alt_m,
        geoid_separation_m=gga.geoid_separation_m,
        quality=gga.quality,
        sats=gga.sats,
        hdop=gga.hdop,
        diff_age_s=gga.diff_age_s,
        speed_mps=speed,
        course_deg=course,
        sigma_lat_m=gst.sigma_lat_m if isinstance(gst, GstMessage) else None,
        sigma_lon_m=gst.sigma_lon_m if isinstance(gst, GstMessage) else None,
        sigma_alt_m=gst.sigma_alt_m if isinstance(gst, GstMessage) else None,
        heading_deg=heading_deg,
        heading_quality=heading_quality,
        complete=complete,
    )
