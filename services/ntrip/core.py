"""NTRIP client core (pure): requests, responses, sourcetable, reconnect policy,
GGA upload and the corrections state (docs/ntrip.md).

NTRIP revision 1 (RTCM 10410.0 v1.0) is HTTP/1.0-like: ``GET /MOUNT HTTP/1.0``,
the caster answers ``ICY 200 OK`` and streams raw bytes; a GGA for VRS casters
goes into the request body. Revision 2 (v2.0) is HTTP/1.1 with
``Ntrip-Version: Ntrip/2.0``, the caster usually answers
``HTTP/1.1 200 OK`` with ``Transfer-Encoding: chunked``, and the GGA rides in the
``Ntrip-GGA`` header (updates follow in the request body). A mountpoint the
caster does not have is answered with its sourcetable (rev 1, ``SOURCETABLE 200
OK``) or 404 (rev 2); a refused login with 401.

Nothing here does I/O or reads a clock: the shell (main.py) owns the socket and
passes bytes and ``now`` (monotonic seconds) in.
"""

from __future__ import annotations

import base64
import datetime as dt
import math
from collections import Counter, deque
from dataclasses import dataclass, field

from rowpilot.protocol.messages import GnssCorrections, GnssFix
from rowpilot.protocol.nmea import build_sentence
from rowpilot.protocol.rtcm import RtcmFramer
from rowpilot.services.runtime.config import NtripConfig

USER_AGENT = "NTRIP rowpilot/0.1"
MAX_HEADER_BYTES = 16 * 1024
MAX_SOURCETABLE_BYTES = 4 * 1024 * 1024


class NtripError(Exception):
    """The caster refused or broke the protocol. ``kind``: ``auth`` (401),
    ``no_mountpoint`` (404, or a sourcetable instead of the stream),
    ``protocol`` (not an NTRIP/HTTP answer), ``http`` (another status)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


# -- parameters -----------------------------------------------------------------------


@dataclass(frozen=True)
class NtripParams:
    host: str
    port: int
    mountpoint: str
    nearest: bool
    user: str
    password: str
    tls: bool
    tls_ca_file: str
    revision: int
    gga_interval_s: float
    stall_timeout_s: float
    connect_timeout_s: float
    backoff_initial_s: float
    backoff_max_s: float
    failures_before_slow: int
    slow_retry_s: float

    @classmethod
    def from_config(cls, cfg: NtripConfig) -> NtripParams:
        host, port = split_caster(cfg.caster)
        return cls(host=host, port=port, mountpoint=cfg.mountpoint, nearest=cfg.nearest, user=cfg.user,
                   password=cfg.password, tls=cfg.tls, tls_ca_file=cfg.tls_ca_file, revision=cfg.revision,
                   gga_interval_s=cfg.gga_interval_s, stall_timeout_s=cfg.stall_timeout_s,
                   connect_timeout_s=cfg.connect_timeout_s, backoff_initial_s=cfg.backoff_initial_s,
                   backoff_max_s=cfg.backoff_max_s, failures_before_slow=cfg.failures_before_slow,
                   slow_retry_s=cfg.slow_retry_s)

    @property
    def caster(self) -> str:
        return f"{self.host}:{self.port}"


def split_caster(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ValueError with a clear message otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"caster {text!r} must be HOST:PORT (port 1..65535)")
    return host.strip("[]"), int(port)


# -- requests -------------------------------------------------------------------------


def _auth_header(user: str, password: str) -> str:
    if not user and not password:
        return ""
    token = base64.b64encode(f"{user}:{password}".encode()).decode("ascii")
    return f"Authorization: Basic {token}\r\n"


def build_request(p: NtripParams, mountpoint: str, gga: bytes | None = None) -> bytes:
    """The GET for ``mountpoint`` ("" = the sourcetable) in the configured
    revision, with Basic authentication and the GGA where the revision puts it."""
    path = "/" + mountpoint
    auth = _auth_header(p.user, p.password)
    if p.revision == 1:
        head = (f"GET {path} HTTP/1.0\r\n"
                f"User-Agent: {USER_AGENT}\r\n"
                f"Host: {p.host}:{p.port}\r\n"
                "Accept: */*\r\n"
                f"{auth}"
                "Connection: close\r\n\r\n")
        return head.encode("ascii") + (gga if gga and mountpoint else b"")
    gga_header = f"Ntrip-GGA: {gga.decode('ascii').strip()}\r\n" if gga and mountpoint else ""
    head = (f"GET {path} HTTP/1.1\r\n"
            f"Host: {p.host}:{p.port}\r\n"
            "Ntrip-Version: Ntrip/2.0\r\n"
            f"User-Agent: {USER_AGENT}\r\n"
            "Accept: */*\r\n"
            f"{auth}"
            f"{gga_header}"
            "Connection: close\r\n\r\n")
    return head.encode("ascii")


# -- responses ------------------------------------------------------------------------


@dataclass
class ResponseHead:
    protocol: str  # "ICY", "HTTP/1.1", "SOURCETABLE", ...
    code: int
    reason: str
    headers: dict[str, str] = field(default_factory=dict)

    @property
    def chunked(self) -> bool:
        return "chunked" in self.headers.get("transfer-encoding", "").lower()

    @property
    def is_sourcetable(self) -> bool:
        return self.protocol.upper() == "SOURCETABLE" or \
            self.headers.get("content-type", "").lower().startswith("gnss/sourcetable")


class ChunkDecoder:
    """HTTP/1.1 chunked transfer decoding, sans-IO (RFC 9112 §7.1)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._left = 0  # bytes of the current chunk still to come
        self._state = "size"  # size, data, crlf, trailer, done
        self.done = False

    def feed(self, data: bytes) -> bytes:
        self._buf += data
        out = bytearray()
        buf = self._buf
        while buf:
            if self._state == "size":
                end = buf.find(b"\r\n")
                if end < 0:
                    if len(buf) > 1024:
                        raise NtripError("protocol", "chunk size line too long")
                    break
                line = bytes(buf[:end]).split(b";", 1)[0].strip()
                del buf[:end + 2]
                try:
                    self._left = int(line, 16)
                except ValueError:
                    raise NtripError("protocol", f"bad chunk size {line[:20]!r}") from None
                self._state = "data" if self._left else "trailer"
            elif self._state == "data":
                take = min(self._left, len(buf))
                out += buf[:take]
                del buf[:take]
                self._left -= take
                if self._left == 0:
                    self._state = "crlf"
            elif self._state == "crlf":
                if len(buf) < 2:
                    break
                if buf[:2] != b"\r\n":
                    raise NtripError("protocol", "chunk not followed by CRLF")
                del buf[:2]
                self._state = "size"
            elif self._state == "trailer":
                end = buf.find(b"\r\n")
                if end < 0:
                    break
                del buf[:end + 2]
                if end == 0:
                    self._state = "done"
                    self.done = True
            else:
                buf.clear()
        return bytes(out)


class ResponseParser:
    """The caster's answer: status line and headers, then the body (dechunked).

    Lenient where casters are known to be sloppy: ``ICY 200 OK`` followed by a
    single CRLF and straight binary; a status line glued to the next header
    (pygnssutils' rev 2 server writes ``HTTP/1.1 200 OKNtrip-Version: ...``).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.head: ResponseHead | None = None
        self._chunks: ChunkDecoder | None = None

    def feed(self, data: bytes) -> bytes:
        """Bytes from the socket in; body bytes out (empty until the head is in)."""
        if self.head is not None:
            return self._chunks.feed(data) if self._chunks is not None else bytes(data)
        self._buf += data
        head_end, body_start = self._find_head_end()
        if head_end < 0:
            if len(self._buf) > MAX_HEADER_BYTES:
                raise NtripError("protocol", "no end of the response header in 16 KiB")
            return b""
        text = bytes(self._buf[:head_end]).decode("latin-1")
        body = bytes(self._buf[body_start:])
        self._buf.clear()
        self.head = _parse_head(text)
        if self.head.chunked:
            self._chunks = ChunkDecoder()
            return self._chunks.feed(body)
        return body

    def _find_head_end(self) -> tuple[int, int]:
        buf = self._buf
        first = buf.find(b"\r\n")
        if first < 0:
            first = buf.find(b"\n")
            if first < 0:
                return -1, -1
        if buf[:4] == b"ICY " and first >= 0:
            # ICY: headers are optional; binary (or CRLF) right after the status line.
            rest = buf[first + 2:first + 4]
            if len(rest) == 0:
                return -1, -1
            if rest[:2] == b"\r\n":
                return first, first + 4
            if not (32 <= rest[0] < 127):
                return first, first + 2
        end = buf.find(b"\r\n\r\n")
        if end >= 0:
            return end, end + 4
        end = buf.find(b"\n\n")
        if end >= 0:
            return end, end + 2
        return -1, -1


def _parse_head(text: str) -> ResponseHead:
    lines = text.replace("\r\n", "\n").split("\n")
    status = lines[0].strip()
    parts = status.split(" ", 2)
    if len(parts) < 2 or not parts[1][:3].isdigit():
        raise NtripError("protocol", f"not an NTRIP/HTTP response: {status[:60]!r}")
    protocol, code = parts[0], int(parts[1][:3])
    reason = parts[2] if len(parts) > 2 else ""
    headers: dict[str, str] = {}
    glued = reason.split("Ntrip-Version:", 1)
    if len(glued) == 2:  # "200 OKNtrip-Version: Ntrip/2.0"
        reason, headers["ntrip-version"] = glued[0], glued[1].strip()
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if sep:
            headers[name.strip().lower()] = value.strip()
    return ResponseHead(protocol, code, reason.strip(), headers)


def classify(head: ResponseHead, mountpoint: str) -> None:
    """Raise :class:`NtripError` unless ``head`` opens the stream of ``mountpoint``
    (for a sourcetable request, ``mountpoint`` is "" and a sourcetable is right)."""
    if head.code == 401:
        raise NtripError("auth", f"caster refused the login ({head.code} {head.reason})".strip())
    if head.code == 404 or (mountpoint and head.code == 200 and head.is_sourcetable):
        raise NtripError("no_mountpoint", f"mountpoint {mountpoint!r} not on this caster")
    if head.code != 200:
        raise NtripError("http", f"caster answered {head.code} {head.reason}".strip())


# -- sourcetable ----------------------------------------------------------------------


@dataclass(frozen=True)
class StreamRecord:
    """One ``STR`` line of a sourcetable (NTRIP 2.0 §5.2; fields by position)."""

    mountpoint: str
    identifier: str
    format: str
    format_details: str
    carrier: int | None
    nav_system: str
    network: str
    country: str
    lat_deg: float | None
    lon_deg: float | None
    nmea: bool  # the caster wants the client's position (VRS)
    solution: int | None  # 0 single base, 1 network
    authentication: str  # N none, B basic, D digest
    fee: str
    bitrate: int | None

    @property
    def is_rtcm3(self) -> bool:
        return self.format.upper().replace(" ", "").startswith("RTCM3")


def _num(text: str, kind: type) -> float | int | None:
    try:
        value = kind(text)
    except ValueError:
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def parse_sourcetable(text: str) -> list[StreamRecord]:
    """The STR records of a sourcetable body; other records (CAS, NET) and
    malformed lines are skipped, as is everything after ENDSOURCETABLE."""
    out: list[StreamRecord] = []
    for raw in text.replace("\r\n", "\n").split("\n"):
        line = raw.strip()
        if line.upper().startswith("ENDSOURCETABLE"):
            break
        if not line.startswith("STR;"):
            continue
        f = line.split(";")
        if len(f) < 12 or not f[1]:
            continue
        f += [""] * (19 - len(f))
        lat, lon = _num(f[9], float), _num(f[10], float)
        if lat is not None and not -90.0 <= lat <= 90.0:
            lat = None
        if lon is not None:
            if not -360.0 <= lon <= 360.0:
                lon = None
            elif lon > 180.0:  # some casters list 0..360 east
                lon -= 360.0
            elif lon < -180.0:
                lon += 360.0
        out.append(StreamRecord(
            mountpoint=f[1], identifier=f[2], format=f[3], format_details=f[4], carrier=_num(f[5], int),
            nav_system=f[6], network=f[7], country=f[8], lat_deg=lat, lon_deg=lon, nmea=f[11] == "1",
            solution=_num(f[12], int), authentication=f[15], fee=f[16], bitrate=_num(f[17], int)))
    return out


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance on the mean Earth sphere (enough to rank bases)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * 6_371_008.8 * math.asin(min(1.0, math.sqrt(a)))


def nearest_stream(records: list[StreamRecord], lat_deg: float, lon_deg: float) -> StreamRecord | None:
    """The nearest RTCM 3 stream with a position (ties: the first listed)."""
    best: tuple[float, StreamRecord] | None = None
    for r in records:
        if not r.is_rtcm3 or r.lat_deg is None or r.lon_deg is None:
            continue
        d = distance_m(lat_deg, lon_deg, r.lat_deg, r.lon_deg)
        if best is None or d < best[0]:
            best = (d, r)
    return None if best is None else best[1]


# -- GGA ------------------------------------------------------------------------------


def _dm(value: float, lat: bool) -> tuple[str, str]:
    hemi = ("N" if value >= 0 else "S") if lat else ("E" if value >= 0 else "W")
    a = abs(value)
    deg = int(a)
    minutes = (a - deg) * 60.0
    text = f"{minutes:010.7f}"
    if text.startswith("60"):
        deg, text = deg + 1, f"{0.0:010.7f}"
    return (f"{deg:02d}{text}" if lat else f"{deg:03d}{text}"), hemi


def gga_from_fix(fix: GnssFix, wall_time_s: float) -> bytes:
    """A GGA sentence of the vehicle's position for the caster (VRS needs it)."""
    if fix.utc_tod_s is not None:
        tod = fix.utc_tod_s % 86400.0
    else:
        t = dt.datetime.fromtimestamp(wall_time_s, tz=dt.timezone.utc)
        tod = t.hour * 3600 + t.minute * 60 + t.second + t.microsecond / 1e6
    hh, rem = divmod(tod, 3600.0)
    mm, ss = divmod(rem, 60.0)
    hhmmss = f"{int(hh):02d}{int(mm):02d}{ss:05.2f}"
    lat, ns = _dm(fix.lat_deg, True)
    lon, ew = _dm(fix.lon_deg, False)
    sats = "" if fix.sats is None else f"{min(fix.sats, 99):02d}"
    hdop = "" if fix.hdop is None else f"{fix.hdop:.1f}"
    alt = "" if fix.alt_m is None else f"{fix.alt_m:.3f}"
    return build_sentence(f"GPGGA,{hhmmss},{lat},{ns},{lon},{ew},{fix.quality},{sats},{hdop},{alt},M,,M,,")


# -- reconnect policy -----------------------------------------------------------------


class Backoff:
    """Reconnect delays: doubling from ``initial`` to ``maximum``; once
    ``failures_before_slow`` attempts in a row have failed, never less than
    ``slow_retry_s`` (>= 10 s: public casters ban clients that hammer them).
    A connection counts as good once it has streamed ``good_after_s``."""

    def __init__(self, initial_s: float, maximum_s: float, failures_before_slow: int, slow_retry_s: float,
                 good_after_s: float = 30.0) -> None:
        self.initial_s = initial_s
        self.maximum_s = maximum_s
        self.failures_before_slow = failures_before_slow
        self.slow_retry_s = slow_retry_s
        self.good_after_s = good_after_s
        self.failures = 0  # in a row

    def failed(self) -> float:
        """One more failure; the delay before the next attempt."""
        self.failures += 1
        delay = min(self.initial_s * 2 ** (self.failures - 1), self.maximum_s)
        if self.failures >= self.failures_before_slow:
            delay = max(delay, self.slow_retry_s)
        return delay

    def ended(self, streamed_s: float) -> float:
        """A connection that had streamed ``streamed_s`` ended; the delay."""
        if streamed_s >= self.good_after_s:
            self.failures = 0
        return self.failed()


# -- state ----------------------------------------------------------------------------


class CorrectionsState:
    """Counters and the gnss/corrections report of one corrections source."""

    def __init__(self, source: str, caster: str = "", mountpoint: str = "", rate_window_s: float = 5.0) -> None:
        self.source = source
        self.caster = caster
        self.mountpoint = mountpoint
        self.state = "connecting"
        self.connected = False
        self.error = ""
        self.retry_at: float | None = None
        self.framer = RtcmFramer()
        self.last_frame_at: float | None = None
        self.frames = 0
        self.gga_sent = 0
        self.reconnects = 0
        self.seq = 0
        self._window_s = rate_window_s
        self._bytes: deque[tuple[float, int]] = deque()
        self.by_type: Counter[int] = Counter()

    def new_connection(self) -> None:
        """A fresh stream: framing restarts (no half frame carried over)."""
        self.framer = RtcmFramer()

    def feed(self, data: bytes, now: float) -> list[bytes]:
        """Stream bytes in; whole checked frames out (counted)."""
        self._bytes.append((now, len(data)))
        frames = self.framer.feed(data)
        if frames:
            self.last_frame_at = now
            self.frames += len(frames)
            for f in frames:
                self.by_type[(f[3] << 4) | (f[4] >> 4) if len(f) > 4 else 0] += 1
        return frames

    def bytes_per_s(self, now: float) -> float:
        while self._bytes and now - self._bytes[0][0] > self._window_s:
            self._bytes.popleft()
        return sum(n for _, n in self._bytes) / self._window_s

    @property
    def bad_frames(self) -> int:
        return self.framer.stats.bad_crc

    def report(self, now: float, wall_stamp: float) -> GnssCorrections:
        age = None if self.last_frame_at is None else max(0.0, now - self.last_frame_at)
        return GnssCorrections(
            stamp=wall_stamp, source=self.source, state=self.state, connected=self.connected,
            caster=self.caster, mountpoint=self.mountpoint, age_s=age, bytes_per_s=self.bytes_per_s(now),
            frames=self.frames, bad_frames=self.bad_frames,
            message_types={str(k): v for k, v in sorted(self.by_type.items())}, gga_sent=self.gga_sent,
            reconnects=self.reconnects,
            retry_in_s=None if self.retry_at is None else max(0.0, self.retry_at - now), error=self.error)
