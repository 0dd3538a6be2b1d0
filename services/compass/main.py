"""``rowpilot compass``: reads a PNI TCM (binary) or NMEA compass and publishes
``compass/attitude`` at the device rate with the mounting offset and declination
applied (services/compass/core.py)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging

from rowpilot.protocol import compass_tcm as tcm
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.nmea import HdgMessage, HdtMessage, NmeaDecoder
from rowpilot.services.compass.core import AttitudeParams, TcmStartup, attitude_from_nmea, attitude_from_tcm
from rowpilot.services.runtime.config import CompassProtocol, VehicleConfig, replace_section
from rowpilot.services.runtime.errors import DeviceError
from rowpilot.services.runtime.serial_link import SerialLink, SerialSettings
from rowpilot.services.runtime.service import ServiceContext, run_service

log = logging.getLogger(__name__)
POLL_PERIOD_S = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", help="device path or pyserial URL (overrides the config)")
    parser.add_argument("--baud", type=int, help="baud rate (overrides the config)")
    parser.add_argument("--protocol", choices=[p.value for p in CompassProtocol], help="device protocol")


def run(args: argparse.Namespace) -> int:
    def overrides(cfg: VehicleConfig) -> VehicleConfig:
        c = cfg.compass
        c = replace_section(c, port=args.port or c.port, baud=args.baud or c.baud,
                            protocol=CompassProtocol(args.protocol) if args.protocol else c.protocol)
        return replace_section(cfg, compass=c)

    return run_service("compass", args, main, adjust=overrides)


async def main(ctx: ServiceContext) -> None:
    c = ctx.config.compass
    params = AttitudeParams(mount_offset_deg=c.mount_offset_deg, declination_deg=c.declination_deg)
    pub = ctx.bus.publisher(ctx.keys.key(Signal.COMPASS_ATTITUDE))
    stream = "compass/attitude"
    link: SerialLink

    def publish(att) -> None:
        pub.send(att)
        ctx.diag.tick(stream, att.stamp)

    def on_state(up: bool, why: str) -> None:
        ctx.diag.status = "ok" if up else "device_lost"
        ctx.diag.count("device_connects" if up else "device_losses")
        if up and c.protocol is CompassProtocol.TCM:
            _write(link, startup.start(ctx.clock()))

    if c.protocol is CompassProtocol.TCM:
        framer = tcm.TcmFramer()
        startup = TcmStartup()

        def on_data(data: bytes, stamp: float) -> None:
            for frame in framer.feed(data):
                _write(link, startup.on_frame(frame, stamp))
                if isinstance(frame, tcm.DataResp):
                    try:
                        publish(attitude_from_tcm(frame.to_compass_data(), params, stamp))
                    except tcm.CompassFrameError as err:  # a DataResp without heading/pitch/roll
                        ctx.diag.decode_error("tcm", err, stamp, log)
            _export_stats(ctx, "tcm", dataclasses.asdict(framer.stats))
    else:
        decoder = NmeaDecoder()

        def on_data(data: bytes, stamp: float) -> None:
            for msg in decoder.feed(data):
                if isinstance(msg, (HdtMessage, HdgMessage)):
                    publish(attitude_from_nmea(msg, params, stamp))
                else:
                    ctx.diag.count("nmea_ignored_sentences")
            _export_stats(ctx, "nmea", dataclasses.asdict(decoder.stats))

    link = SerialLink(SerialSettings(c.port, c.baud), on_data, on_state, clock=ctx.clock)
    log.info("compass: %s protocol on %s at %d baud", c.protocol.value, c.port, c.baud)
    async with asyncio.TaskGroup() as tg:
        tg.create_task(link.run())
        if c.protocol is CompassProtocol.TCM:
            tg.create_task(_poll_startup(ctx, link, startup))


async def _poll_startup(ctx: ServiceContext, link: SerialLink, startup: TcmStartup) -> None:
    while True:
        await asyncio.sleep(POLL_PERIOD_S)
        if link.connected:
            before = startup.restarts
            _write(link, startup.poll(ctx.clock()))
            if startup.restarts != before:
                log.warning("compass: no data from the TCM; restarting its configuration (acquisition mode %d)",
                            int(startup.mode_value))
            ctx.diag.counters["tcm_restarts"] = startup.restarts


def _write(link: SerialLink, frames: list[bytes]) -> None:
    for frame in frames:
        try:
            link.write(frame)
        except DeviceError as err:
            log.debug("compass: %s", err)  # the link reports the loss itself


def _export_stats(ctx: ServiceContext, prefix: str, stats: dict[str, int]) -> None:
    for name, value in stats.items():
        if name in ("frames", "sentences", "decoded", "frames_ok"):
            ctx.diag.counters[f"{prefix}_{name}"] = value
        elif value:
            ctx.diag.decode_errors[f"{prefix}_{name}"] = value
