"""NTRIP caster emulator (docs/ntrip.md): revisions 1 and 2, a sourcetable,
Basic authentication, the GGA its clients send logged, and RTCM 3 from
emulated base stations (1005 and MSM4 at 1 Hz, sim/rtcm_source.py).

The revision is the client's: a request with ``Ntrip-Version: Ntrip/2.0`` gets
HTTP/1.1 answers with a chunked stream, any other gets ``ICY 200 OK`` and raw
bytes (rev 1), a sourcetable for an unknown mountpoint (rev 1) or 404 (rev 2).
``revisions`` limits what it speaks (a rev-1-only caster answers a rev-2
request as rev 1, as old casters do).

Faults (``set_mode``, also from sim/control ``caster``): ``up``; ``down``
(the port is closed: connections refused, streams cut); ``stall`` (connections
accepted and kept, nothing sent); ``wrong_password`` (every login refused);
``no_mountpoint`` (the mountpoints vanish from the sourcetable). Listens on
127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import time
from dataclasses import dataclass, field

from rowpilot.sim.rtcm_source import BaseStation

log = logging.getLogger(__name__)
MODES = ("up", "down", "stall", "wrong_password", "no_mountpoint")


@dataclass(frozen=True)
class Mountpoint:
    name: str
    lat_deg: float
    lon_deg: float
    height_m: float = 50.0
    station_id: int = 1
    identifier: str = "rowpilot-sim"
    nmea: bool = True


@dataclass
class CasterStats:
    connections: int = 0
    refused_auth: int = 0
    not_found: int = 0
    sourcetables: int = 0
    streams: int = 0
    frames_sent: int = 0
    gga: list[tuple[float, str, bytes]] = field(default_factory=list)  # (time, mountpoint, sentence)


class CasterEmulator:
    def __init__(self, mountpoints: list[Mountpoint], *, user: str = "", password: str = "",
                 port: int = 0, revisions: tuple[int, ...] = (1, 2), rate_hz: float = 1.0,
                 host: str = "127.0.0.1") -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the caster emulator listens on loopback only")
        self.mountpoints = {m.name: m for m in mountpoints}
        self.user, self.password = user, password
        self.host, self.port = host, port
        self.revisions = revisions
        self.rate_hz = rate_hz
        self.mode = "up"
        self.stats = CasterStats()
        self._server: asyncio.Server | None = None
        self._bases = {m.name: BaseStation(m.station_id, m.lat_deg, m.lon_deg, m.height_m) for m in mountpoints}
        self._clients: set[asyncio.StreamWriter] = set()
        self._handlers: set[asyncio.Task] = set()
        self._closing = asyncio.Event()
        self.sent: dict[str, list[bytes]] = {}  # every frame sent, per mountpoint (tests compare)
        self.sent_at: dict[bytes, float] = {}  # monotonic time each distinct frame was first written
        self.record_sent = False

    # -- lifecycle --------------------------------------------------------------------

    async def start(self) -> int:
        """Listen; returns the port (the one given, or the one the system chose)."""
        self._closing = asyncio.Event()
        self._server = await asyncio.start_server(self._handle, self.host, self.port, reuse_address=True)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        self._closing.set()  # stalled handlers end too
        for w in list(self._clients):
            w.close()
        self._clients.clear()
        handlers = [t for t in self._handlers if t is not asyncio.current_task()]
        if handlers:
            await asyncio.wait(handlers, timeout=2.0)

    async def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"caster mode {mode!r} not one of {', '.join(MODES)}")
        previous, self.mode = self.mode, mode
        if mode == "down" and previous != "down":
            await self.stop()
            log.info("caster: down")
        elif mode != "down" and previous == "down":
            await self.start()
            log.info("caster: up again on %d", self.port)
        if mode in ("wrong_password", "no_mountpoint"):
            for w in list(self._clients):
                w.close()

    # -- protocol ---------------------------------------------------------------------

    def sourcetable(self) -> bytes:
        lines = [f"CAS;{self.host};{self.port};rowpilot-sim;rowpilot;0;XXX;0.00;0.00;0.0.0.0;0;none"]
        if self.mode != "no_mountpoint":
            for m in self.mountpoints.values():
                lines.append(f"STR;{m.name};{m.identifier};RTCM 3.3;1005(10),1074(1),1124(1);2;GPS+BDS;"
                             f"rowpilot;XXX;{m.lat_deg:.4f};{m.lon_deg:.4f};{int(m.nmea)};0;rowpilot-sim;none;"
                             f"{'B' if self.user else 'N'};N;4800;")
        lines.append("ENDSOURCETABLE")
        return ("\r\n".join(lines) + "\r\n").encode("ascii")

    def _authorised(self, headers: dict[str, str]) -> bool:
        if self.mode == "wrong_password":
            return False
        if not self.user and not self.password:
            return True
        want = base64.b64encode(f"{self.user}:{self.password}".encode()).decode("ascii")
        given = headers.get("authorization", "")
        return given.split(" ", 1)[-1].strip() == want and given.lower().startswith("basic ")

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats.connections += 1
        self._clients.add(writer)
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
        try:
            await self._serve(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.TimeoutError):
            pass
        finally:
            self._clients.discard(writer)
            if task is not None:
                self._handlers.discard(task)
            writer.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10.0)
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) < 3 or parts[0] != "GET":
            writer.write(b"HTTP/1.1 400 Bad Request\r\nConnection: close\r\n\r\n")
            return
        path = parts[1].lstrip("/")
        headers = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        rev = 2 if "ntrip/2" in headers.get("ntrip-version", "").lower() and 2 in self.revisions else 1
        if "ntrip-gga" in headers:
            self._log_gga(path, headers["ntrip-gga"].encode("ascii", "replace"))
        if self.mode == "stall":
            await self._closing.wait()
            return
        if not self._authorised(headers):
            self.stats.refused_auth += 1
            writer.write(b"HTTP/1.1 401 Unauthorized\r\n" + (b"Ntrip-Version: Ntrip/2.0\r\n" if rev == 2 else b"")
                         + b'WWW-Authenticate: Basic realm="' + path.encode("latin-1") + b'"\r\n'
                         + b"Connection: close\r\n\r\n")
            await writer.drain()
            return
        known = path in self.mountpoints and self.mode != "no_mountpoint"
        if not path or not known:
            if path:
                self.stats.not_found += 1
            if path and rev == 2:
                writer.write(b"HTTP/1.1 404 Not Found\r\nNtrip-Version: Ntrip/2.0\r\nConnection: close\r\n\r\n")
            else:
                self.stats.sourcetables += 1
                table = self.sourcetable()
                status = b"SOURCETABLE 200 OK\r\n" if rev == 1 else b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\n"
                writer.write(status + b"Content-Type: " + (b"text/plain" if rev == 1 else b"gnss/sourcetable")
                             + b"\r\nContent-Length: " + str(len(table)).encode() + b"\r\nConnection: close\r\n\r\n"
                             + table)
            await writer.drain()
            return
        self.stats.streams += 1
        if rev == 1:
            writer.write(b"ICY 200 OK\r\n\r\n")
        else:
            writer.write(b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nContent-Type: gnss/data\r\n"
                         b"Transfer-Encoding: chunked\r\nCache-Control: no-store, no-cache, max-age=0\r\n"
                         b"Connection: close\r\n\r\n")
        await writer.drain()
        gga = asyncio.ensure_future(self._read_gga(reader, path))
        try:
            await self._stream(writer, path, rev)
        finally:
            gga.cancel()

    async def _read_gga(self, reader: asyncio.StreamReader, mountpoint: str) -> None:
        buf = b""
        while True:
            data = await reader.read(4096)
            if not data:
                return
            buf = (buf + data)[-4096:]
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._log_gga(mountpoint, line.strip())

    def _log_gga(self, mountpoint: str, sentence: bytes) -> None:
        if sentence[3:6] == b"GGA":
            self.stats.gga.append((time.time(), mountpoint, sentence))
            log.info("caster: GGA from the %s client: %s", mountpoint, sentence.decode("ascii", "replace"))

    async def _stream(self, writer: asyncio.StreamWriter, mountpoint: str, rev: int) -> None:
        base = self._bases[mountpoint]
        period = 1.0 / self.rate_hz
        next_t = time.time()
        while self.mode == "up" and not self._closing.is_set():
            frames = base.epoch(next_t)
            data = b"".join(frames)
            if rev == 2:
                data = f"{len(data):x}\r\n".encode() + data + b"\r\n"
            writer.write(data)
            await writer.drain()
            self.stats.frames_sent += len(frames)
            if self.record_sent:
                self.sent.setdefault(mountpoint, []).extend(frames)
                written = time.monotonic()
                for f in frames:
                    self.sent_at.setdefault(f, written)
            next_t += period
            try:  # wakes at once when the caster stops
                await asyncio.wait_for(self._closing.wait(), max(0.0, next_t - time.time()))
            except asyncio.TimeoutError:
                pass
        if self.mode == "stall":
            await self._closing.wait()
