"""``rowpilot gnss``: reads an NMEA receiver (serial port, pty or pyserial URL such
as ``socket://host:port``) and publishes ``gnss/fix`` once per epoch and
``gnss/heading`` when the receiver gives dual-antenna heading.

Corrections: gnss/rtcm (whole RTCM 3 frames, checked again) are written to the
receiver, since this service owns its port.

Data path: SerialLink (receipt stamp) -> NmeaDecoder -> EpochAssembler ->
GnssCore -> publish, all on the event loop, with no queue in between so the
sentence-to-publish latency is one parse and one put.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.nmea import EpochAssembler, EpochAssemblerParams, NmeaDecoder
from rowpilot.services.gnss.core import GnssCore, GnssParams, RtcmForwarder
from rowpilot.services.ntrip.core import CorrectionsState
from rowpilot.services.runtime.bus import Overflow
from rowpilot.services.runtime.errors import DeviceError
from rowpilot.services.runtime.serial_link import SerialLink, SerialSettings
from rowpilot.services.runtime.config import VehicleConfig, replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.service import ServiceContext, run_service

log = logging.getLogger(__name__)
POLL_PERIOD_S = 0.02


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", help="device path or pyserial URL (overrides the config)")
    parser.add_argument("--baud", type=int, help="baud rate (overrides the config)")
    parser.add_argument("--origin", metavar="LAT,LON[,ALT]",
                        help="local frame origin in deg, deg, m (overrides the config's gnss.origin_*): "
                             "the mission's, so that positions and its path share one frame")
    parser.add_argument("--base-station", action="store_true", default=None,
                        help="publish the receiver's own RTCM output on gnss/rtcm (a base for rovers)")


def _origin(value: str) -> dict[str, float]:
    try:
        parts = [float(v) for v in value.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3):
        raise ConfigError(f"--origin {value!r}: expected LAT,LON or LAT,LON,ALT (deg, deg, m)")
    return dict(zip(("origin_lat_deg", "origin_lon_deg", "origin_alt_m"), parts))


def run(args: argparse.Namespace) -> int:
    def overrides(cfg: VehicleConfig) -> VehicleConfig:
        origin = _origin(args.origin) if args.origin else {}
        g = replace_section(cfg.gnss, source="--origin" if origin else "override",
                            port=args.port or cfg.gnss.port, baud=args.baud or cfg.gnss.baud,
                            base_station=bool(args.base_station) or cfg.gnss.base_station, **origin)
        return replace_section(cfg, gnss=g)

    return run_service("gnss", args, main, adjust=overrides)


def _export(ctx: ServiceContext, decoder: NmeaDecoder, assembler: EpochAssembler) -> None:
    s = dataclasses.asdict(decoder.stats)
    for name in ("sentences", "decoded"):
        ctx.diag.counters[f"nmea_{name}"] = s.pop(name, 0)
    ctx.diag.counters["nmea_unknown_sentences"] = s.pop("unknown", 0)
    for name, value in s.items():
        if value:
            ctx.diag.decode_errors[f"nmea_{name}"] = value
    for name, value in dataclasses.asdict(assembler.stats).items():
        ctx.diag.counters[f"epochs_{name}"] = value
    period = assembler.period_s
    if period is not None:
        ctx.diag.counters["epoch_period_ms"] = round(period * 1000)


async def main(ctx: ServiceContext) -> None:
    g = ctx.config.gnss
    core = GnssCore(GnssParams(origin_lat_deg=g.origin_lat_deg, origin_lon_deg=g.origin_lon_deg,
                               origin_alt_m=g.origin_alt_m))
    # Epochs by UTC time, closed as the receiver's own cycle says (learned
    # period and sentence set; the line's byte rate bounds a sentence's time):
    # docs/nmea.md "Epoch assembly". The service's poll adds to the read latency.
    # (The configured rate_hz is not trusted for timing: the period is measured.)
    assembler = EpochAssembler(EpochAssemblerParams(baud=g.baud, read_latency_s=POLL_PERIOD_S + 0.01))
    decoder = NmeaDecoder()
    fix_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_FIX))
    heading_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_HEADING))
    sky_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_SKY))
    origin_logged = False

    def publish(epochs) -> None:
        nonlocal origin_logged
        for epoch in epochs:
            fix, heading = core.convert(epoch)
            if fix is not None:
                fix_pub.send(fix)
                ctx.diag.tick("gnss/fix", epoch.stamp)
                if core.origin_from_fix and not origin_logged:
                    log.info("gnss: local origin set to the first RTK-fixed position %.9f, %.9f",
                             fix.lat_deg, fix.lon_deg)
                    origin_logged = True
            else:
                ctx.diag.count("epochs_not_fix")
            if heading is not None:
                heading_pub.send(heading)
                ctx.diag.tick("gnss/heading", epoch.stamp)
            sky = core.sky(epoch)
            if sky is not None:
                sky_pub.send(sky)

    base = CorrectionsState("base", mountpoint=g.port) if g.base_station else None
    rtcm_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_RTCM)) if base is not None else None
    corrections_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_CORRECTIONS)) if base is not None else None

    def on_data(data: bytes, stamp: float) -> None:
        # The hot path: bytes -> sentences -> epoch -> put, nothing else.
        assembler.activity(stamp)
        for msg, size in decoder.feed_sized(data):
            publish(assembler.feed(msg, stamp, size))
        if base is not None and b"\xd3" in data:
            # A base receiver's RTCM among its NMEA (the NMEA framer drops it as garbage).
            frames = base.feed(data, stamp)
            if frames:
                base.seq += 1
                rtcm_pub.send(m.RtcmFrames(stamp=stamp, source="base", seq=base.seq, frames=tuple(frames)))

    def on_state(up: bool, why: str) -> None:
        ctx.diag.status = "ok" if up else "device_lost"
        ctx.diag.count("device_connects" if up else "device_losses")

    link = SerialLink(SerialSettings(g.port, g.baud), on_data, on_state, clock=ctx.clock)
    log.info("gnss: reading %s at %d baud", g.port, g.baud)

    async def poll() -> None:
        reported = ctx.clock()
        while True:
            await asyncio.sleep(POLL_PERIOD_S)
            publish(assembler.poll(ctx.clock()))
            _export(ctx, decoder, assembler)  # counters for diagnostics, off the hot path
            if base is not None and ctx.clock() - reported >= 1.0:
                reported = now = ctx.clock()
                base.connected = link.connected
                base.state = "streaming" if base.last_frame_at is not None and now - base.last_frame_at < 10.0 \
                    else ("connecting" if link.connected else "device_lost")
                corrections_pub.send(base.report(now, now))

    forwarder = RtcmForwarder()

    async def corrections() -> None:
        # gnss/rtcm (rowpilot ntrip, a base station, a radio, a file) to the
        # receiver: this service owns the port, so it writes them. A base
        # station publishes gnss/rtcm and takes none.
        if base is not None:
            return
        rtcm_in = ctx.bus.subscribe(ctx.keys.key(Signal.GNSS_RTCM), maxsize=64, overflow=Overflow.DROP_OLDEST)
        async for sample in rtcm_in:
            msg = ctx.decode(sample, m.RtcmFrames, "gnss/rtcm")
            ctx.diag.set_drops("gnss/rtcm", rtcm_in.dropped)
            if msg is None:
                continue
            data = forwarder.to_write(msg, link.out_waiting())
            if data and link.connected:
                try:
                    link.write(data)
                except DeviceError as err:
                    ctx.diag.count("rtcm_write_errors")
                    log.debug("gnss: %s", err)
            elif data:
                ctx.diag.count("rtcm_not_connected")
            for name, value in dataclasses.asdict(forwarder.stats).items():
                ctx.diag.counters[f"rtcm_{name}"] = value

    async with asyncio.TaskGroup() as tg:
        tg.create_task(link.run())
        tg.create_task(poll())
        tg.create_task(corrections())
