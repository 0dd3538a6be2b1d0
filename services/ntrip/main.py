"""``rowpilot ntrip``: RTCM 3 corrections from an NTRIP caster onto gnss/rtcm.

``rowpilot ntrip --vehicle V --caster HOST:PORT --mountpoint M [--user U
--password P] [--tls] --connect ENDPOINT``, or the ``[ntrip]`` section of the
vehicle config. Revision 1 or 2, the sourcetable (``--list`` prints it; with
``--nearest`` the nearest RTCM 3 stream to the vehicle's fix is taken), Basic
authentication, TLS, GGA upload from the latest gnss/fix, stall detection and
reconnects with a backoff that never retries faster than every ``slow_retry_s``
(>= 10 s) once attempts keep failing. Whole, CRC-checked frames go out on
gnss/rtcm (``rowpilot gnss`` writes them to the receiver); gnss/corrections
reports the link once a second and on every change (docs/ntrip.md).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import ssl
import sys

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal
from rowpilot.services.ntrip.core import (
    Backoff,
    CorrectionsState,
    NtripError,
    NtripParams,
    ResponseParser,
    StreamRecord,
    build_request,
    classify,
    gga_from_fix,
    nearest_stream,
    parse_sourcetable,
    MAX_SOURCETABLE_BYTES,
)
from rowpilot.services.runtime.bus import Overflow
from rowpilot.services.runtime.clock import wall
from rowpilot.services.runtime.config import VehicleConfig, replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.service import EXIT_CONFIG, ServiceContext, resolve_config, run_service, setup_logging

log = logging.getLogger(__name__)
REPORT_PERIOD_S = 1.0
READ_BYTES = 16384


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--caster", help="HOST:PORT of the NTRIP caster (overrides [ntrip] caster)")
    parser.add_argument("--mountpoint", help="the stream to take (overrides [ntrip] mountpoint)")
    parser.add_argument("--user", help="login (Basic authentication)")
    parser.add_argument("--password", help="password (Basic authentication)")
    parser.add_argument("--tls", action="store_true", default=None, help="the caster speaks TLS (https)")
    parser.add_argument("--revision", type=int, choices=(1, 2), help="NTRIP revision (default 2)")
    parser.add_argument("--nearest", action="store_true", default=None,
                        help="take the sourcetable's nearest RTCM 3 stream to the vehicle's fix")
    parser.add_argument("--gga-interval", type=float, metavar="S", help="GGA upload period, 0 = never")
    parser.add_argument("--list", action="store_true", help="print the caster's sourcetable and exit")


def run(args: argparse.Namespace) -> int:
    def overrides(cfg: VehicleConfig) -> VehicleConfig:
        changes = {k: v for k, v in {
            "caster": args.caster, "mountpoint": args.mountpoint, "user": args.user, "password": args.password,
            "tls": args.tls, "revision": args.revision, "nearest": args.nearest,
            "gga_interval_s": args.gga_interval}.items() if v is not None}
        n = replace_section(cfg.ntrip, source="command line", **changes)
        if not n.caster:
            raise ConfigError("no caster: give --caster HOST:PORT or [ntrip] caster")
        if not n.mountpoint and not n.nearest and not args.list:
            raise ConfigError("no mountpoint: give --mountpoint M, --nearest or --list")
        return replace_section(cfg, ntrip=n)

    if args.list:
        return _list(args, overrides)
    return run_service("ntrip", args, main, adjust=overrides)


def _list(args: argparse.Namespace, overrides) -> int:
    """``--list``: the caster's sourcetable on stdout (no Zenoh needed)."""
    setup_logging(getattr(args, "log_level", "INFO"))
    try:
        p = NtripParams.from_config(overrides(resolve_config(args)).ntrip)
    except ConfigError as err:
        log.error("ntrip: %s", err)
        return EXIT_CONFIG
    try:
        records = asyncio.run(fetch_sourcetable(p))
    except (NtripError, OSError, asyncio.TimeoutError, ssl.SSLError) as err:
        print(f"rowpilot ntrip: {p.caster}: {err or type(err).__name__}", file=sys.stderr)
        return 1
    for r in records:
        where = "" if r.lat_deg is None else f"{r.lat_deg:.4f},{r.lon_deg:.4f}"
        print(f"{r.mountpoint}\t{r.format}\t{r.format_details}\t{r.nav_system}\t{where}\tnmea={int(r.nmea)}")
    return 0


def _ssl_context(p: NtripParams) -> ssl.SSLContext | None:
    if not p.tls:
        return None
    ctx = ssl.create_default_context(cafile=p.tls_ca_file or None)
    return ctx


async def _open(p: NtripParams):
    return await asyncio.wait_for(
        asyncio.open_connection(p.host, p.port, ssl=_ssl_context(p), server_hostname=p.host if p.tls else None),
        p.connect_timeout_s)


async def fetch_sourcetable(p: NtripParams) -> list[StreamRecord]:
    """GET / and parse the STR records (raises NtripError, OSError, TimeoutError)."""
    reader, writer = await _open(p)
    try:
        writer.write(build_request(p, ""))
        await writer.drain()
        parser, body = ResponseParser(), bytearray()
        while True:
            data = await asyncio.wait_for(reader.read(READ_BYTES), p.stall_timeout_s)
            if not data:
                break
            body += parser.feed(data)
            if parser.head is not None:
                classify(parser.head, "")
            if len(body) > MAX_SOURCETABLE_BYTES:
                raise NtripError("protocol", "sourcetable larger than 4 MiB")
            if b"ENDSOURCETABLE" in body[-64:]:
                break
        if parser.head is None:
            raise NtripError("protocol", "the caster closed before answering")
        return parse_sourcetable(bytes(body).decode("latin-1"))
    finally:
        writer.close()


class _Client:
    """The connection loop around the pure core."""

    def __init__(self, ctx: ServiceContext, p: NtripParams) -> None:
        self.ctx = ctx
        self.p = p
        self.state = CorrectionsState("ntrip", p.caster, p.mountpoint)
        self.backoff = Backoff(p.backoff_initial_s, p.backoff_max_s, p.failures_before_slow, p.slow_retry_s)
        self.rtcm_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_RTCM))
        self.report_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_CORRECTIONS))
        self.fix: m.GnssFix | None = None
        self.fix_event = asyncio.Event()

    def report(self) -> None:
        now = self.ctx.clock()
        self.report_pub.send(self.state.report(now, now))
        c = self.ctx.diag.counters
        c["frames"], c["bad_frames"], c["gga_sent"] = self.state.frames, self.state.bad_frames, self.state.gga_sent
        c["reconnects"] = self.state.reconnects
        self.ctx.diag.status = "ok" if self.state.state == "streaming" else self.state.state

    def set_state(self, state: str, error: str = "") -> None:
        changed = state != self.state.state or error != self.state.error
        self.state.state, self.state.error = state, error
        self.state.connected = state in ("streaming", "stalled")
        if changed:
            self.report()

    def gga(self) -> bytes | None:
        if self.fix is None or self.p.gga_interval_s <= 0.0:
            return None
        return gga_from_fix(self.fix, wall())

    async def fixes(self) -> None:
        inbox = self.ctx.bus.subscribe(self.ctx.keys.key(Signal.GNSS_FIX), maxsize=4, overflow=Overflow.DROP_OLDEST)
        async for sample in inbox:
            fix = self.ctx.decode(sample, m.GnssFix, "gnss/fix")
            if fix is not None:
                self.fix = fix
                self.fix_event.set()

    async def reporter(self) -> None:
        while True:
            await asyncio.sleep(REPORT_PERIOD_S)
            self.report()

    async def mountpoint(self) -> str:
        p = self.p
        if p.mountpoint and not p.nearest:
            return p.mountpoint
        if self.fix is None:
            self.set_state("waiting_for_fix")
            await self.fix_event.wait()
        assert self.fix is not None
        records = await fetch_sourcetable(p)
        best = nearest_stream(records, self.fix.lat_deg, self.fix.lon_deg)
        if best is None:
            if p.mountpoint:
                return p.mountpoint
            raise NtripError("no_mountpoint", "the sourcetable lists no RTCM 3 stream with a position")
        if best.mountpoint != self.state.mountpoint:
            log.info("ntrip: nearest stream %s (%s, %.4f, %.4f)", best.mountpoint, best.identifier,
                     best.lat_deg, best.lon_deg)
        return best.mountpoint

    async def stream(self, mountpoint: str) -> float:
        """One connection; returns the seconds it streamed when the caster ended
        it or it stalled. Raises NtripError/OSError/TimeoutError on failure."""
        p, st, clock = self.p, self.state, self.ctx.clock
        self.set_state("connecting")
        st.mountpoint = mountpoint
        reader, writer = await _open(p)
        try:
            gga = self.gga()
            writer.write(build_request(p, mountpoint, gga))
            await writer.drain()
            if gga is not None:
                st.gga_sent += 1
            st.new_connection()
            parser = ResponseParser()
            started = last_byte = last_gga = clock()
            while True:
                now = clock()
                wait = p.stall_timeout_s - (now - last_byte)
                if p.gga_interval_s > 0 and parser.head is not None:
                    wait = min(wait, p.gga_interval_s - (now - last_gga))
                try:
                    data = await asyncio.wait_for(reader.read(READ_BYTES), max(wait, 0.0))
                except asyncio.TimeoutError:
                    now = clock()
                    if now - last_byte >= p.stall_timeout_s:
                        if parser.head is None:
                            raise NtripError("protocol", f"no answer in {p.stall_timeout_s:g} s") from None
                        self.set_state("stalled", f"no bytes for {p.stall_timeout_s:g} s")
                        return now - started
                    gga = self.gga()
                    if gga is not None:
                        writer.write(gga)
                        st.gga_sent += 1
                    last_gga = now
                    continue
                now = clock()
                if not data:
                    if parser.head is None:
                        raise NtripError("protocol", "the caster closed before answering")
                    self.set_state("closed", "the caster ended the stream")
                    return now - started
                last_byte = now
                had_head = parser.head is not None
                body = parser.feed(data)
                if parser.head is None:
                    continue
                if not had_head:
                    classify(parser.head, mountpoint)
                    self.set_state("streaming")
                    log.info("ntrip: streaming %s from %s (%s %d)", mountpoint, p.caster,
                             parser.head.protocol, parser.head.code)
                frames = st.feed(body, now)
                if frames:
                    st.seq += 1
                    self.rtcm_pub.send(m.RtcmFrames(stamp=now, source="ntrip", seq=st.seq, frames=tuple(frames)))
                    if st.state != "streaming":
                        self.set_state("streaming")
        finally:
            writer.close()

    async def run(self) -> None:
        st, clock = self.state, self.ctx.clock
        while True:
            try:
                streamed = await self.stream(await self.mountpoint())
                delay = self.backoff.ended(streamed)
            except NtripError as err:
                state = "refused" if err.kind in ("auth", "no_mountpoint") else "error"
                self.set_state(state, str(err))
                log.warning("ntrip: %s: %s", self.p.caster, err)
                delay = self.backoff.failed()
            except (OSError, asyncio.TimeoutError, ssl.SSLError, EOFError) as err:
                self.set_state("error", f"{type(err).__name__}: {err}" if str(err) else type(err).__name__)
                log.warning("ntrip: %s: %s", self.p.caster, st.error)
                delay = self.backoff.failed()
            st.retry_at = clock() + delay
            self.set_state("backoff", st.error)
            await asyncio.sleep(delay)
            st.retry_at = None
            st.reconnects += 1


async def main(ctx: ServiceContext) -> None:
    try:
        p = NtripParams.from_config(ctx.config.ntrip)
    except ValueError as err:
        raise ConfigError(f"ntrip: {err}") from None
    client = _Client(ctx, p)
    log.info("ntrip: caster %s, mountpoint %s, revision %d%s", p.caster, p.mountpoint or "(nearest)", p.revision,
             ", TLS" if p.tls else "")
    client.report()
    async with asyncio.TaskGroup() as tg:
        tg.create_task(client.fixes())
        tg.create_task(client.reporter())
        tg.create_task(client.run())
