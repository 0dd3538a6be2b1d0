"""``rowpilot gnss``: reads an NMEA receiver (serial port, pty or pyserial URL such
as ``socket://host:port``) and publishes ``gnss/fix`` once per epoch and
``gnss/heading`` when the receiver gives dual-antenna heading.

Data path: SerialLink (receipt stamp) -> NmeaDecoder -> EpochAssembler ->
GnssCore -> publish, all on the event loop, with no queue in between so the
sentence-to-publish latency is one parse and one put.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging

from rowpilot.protocol.keys import Signal
from rowpilot.protocol.nmea import EpochAssembler, EpochAssemblerParams, EpochPart, NmeaDecoder
from rowpilot.services.gnss.core import GnssCore, GnssParams
from rowpilot.services.runtime.serial_link import SerialLink, SerialSettings
from rowpilot.services.runtime.config import VehicleConfig, replace_section
from rowpilot.services.runtime.service import ServiceContext, run_service

log = logging.getLogger(__name__)
POLL_PERIOD_S = 0.02


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", help="device path or pyserial URL (overrides the config)")
    parser.add_argument("--baud", type=int, help="baud rate (overrides the config)")


def run(args: argparse.Namespace) -> int:
    def overrides(cfg: VehicleConfig) -> VehicleConfig:
        g = replace_section(cfg.gnss, port=args.port or cfg.gnss.port, baud=args.baud or cfg.gnss.baud)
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


async def main(ctx: ServiceContext) -> None:
    g = ctx.config.gnss
    core = GnssCore(GnssParams(origin_lat_deg=g.origin_lat_deg, origin_lon_deg=g.origin_lon_deg,
                               origin_alt_m=g.origin_alt_m))
    # Emit as soon as position and velocity of an epoch are in; a receiver's
    # epoch takes well under 1/rate, so the timeout is half a period.
    assembler = EpochAssembler(EpochAssemblerParams(required=frozenset({EpochPart.POSITION, EpochPart.VELOCITY}),
                                                    timeout_s=min(0.5 / g.rate_hz, 0.2)))
    decoder = NmeaDecoder()
    fix_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_FIX))
    heading_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_HEADING))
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
            if heading is not None:
                heading_pub.send(heading)
                ctx.diag.tick("gnss/heading", epoch.stamp)

    def on_data(data: bytes, stamp: float) -> None:
        # The hot path: bytes -> sentences -> epoch -> put, nothing else.
        for msg in decoder.feed(data):
            publish(assembler.feed(msg, stamp))

    def on_state(up: bool, why: str) -> None:
        ctx.diag.status = "ok" if up else "device_lost"
        ctx.diag.count("device_connects" if up else "device_losses")

    link = SerialLink(SerialSettings(g.port, g.baud), on_data, on_state, clock=ctx.clock)
    log.info("gnss: reading %s at %d baud", g.port, g.baud)

    async def poll() -> None:
        while True:
            await asyncio.sleep(POLL_PERIOD_S)
            publish(assembler.poll(ctx.clock()))
            _export(ctx, decoder, assembler)  # counters for diagnostics, off the hot path

    async with asyncio.TaskGroup() as tg:
        tg.create_task(link.run())
        tg.create_task(poll())
