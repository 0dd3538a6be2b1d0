"""``rowpilot rtcm-serial``: RTCM 3 corrections from a serial port (a radio modem
receiving a base station's broadcast, a base receiver's RTCM output) onto
gnss/rtcm, which ``rowpilot gnss`` writes to the rover receiver.

``rowpilot rtcm-serial --vehicle V --port /dev/ttyUSB2 [--baud 57600]
--connect ENDPOINT``, or the ``[rtcm_serial]`` section of the vehicle config.
Bytes are framed and CRC-checked (protocol/rtcm.py); whole frames go out with a
``seq``; gnss/corrections (source ``serial``) reports the link once a second:
``streaming`` while frames arrive, ``stalled`` after ``stall_timeout_s``
without one, ``device_lost`` while the port is gone (reopened with backoff).
"""

from __future__ import annotations

import argparse
import asyncio
import logging

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal
from rowpilot.services.ntrip.core import CorrectionsState
from rowpilot.services.runtime.config import VehicleConfig, replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.serial_link import SerialLink, SerialSettings
from rowpilot.services.runtime.service import ServiceContext, run_service

log = logging.getLogger(__name__)
REPORT_PERIOD_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", help="device path or pyserial URL (overrides [rtcm_serial] port)")
    parser.add_argument("--baud", type=int, help="baud rate (overrides [rtcm_serial] baud)")


def run(args: argparse.Namespace) -> int:
    def overrides(cfg: VehicleConfig) -> VehicleConfig:
        changes = {k: v for k, v in {"port": args.port, "baud": args.baud}.items() if v is not None}
        section = replace_section(cfg.rtcm_serial, source="command line", **changes)
        if not section.port:
            raise ConfigError("no port: give --port DEVICE or [rtcm_serial] port")
        return replace_section(cfg, rtcm_serial=section)

    return run_service("rtcm-serial", args, main, adjust=overrides)


async def main(ctx: ServiceContext) -> None:
    c = ctx.config.rtcm_serial
    state = CorrectionsState("serial", mountpoint=c.port)
    state.state = "connecting"
    rtcm_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_RTCM))
    report_pub = ctx.bus.publisher(ctx.keys.key(Signal.GNSS_CORRECTIONS))

    def report() -> None:
        now = ctx.clock()
        if state.connected:
            stale = state.last_frame_at is None or now - state.last_frame_at > c.stall_timeout_s
            state.state = "stalled" if stale and state.frames else ("connecting" if stale else "streaming")
        report_pub.send(state.report(now, now))
        ctx.diag.counters["frames"], ctx.diag.counters["bad_frames"] = state.frames, state.bad_frames
        ctx.diag.status = "ok" if state.state == "streaming" else state.state

    def on_data(data: bytes, stamp: float) -> None:
        frames = state.feed(data, stamp)
        if frames:
            state.seq += 1
            rtcm_pub.send(m.RtcmFrames(stamp=stamp, source="serial", seq=state.seq, frames=tuple(frames)))

    def on_state(up: bool, why: str) -> None:
        state.connected = up
        state.state = "connecting" if up else "device_lost"
        state.error = "" if up else why
        if up:
            state.new_connection()
        else:
            state.reconnects += 1
        report()

    link = SerialLink(SerialSettings(c.port, c.baud), on_data, on_state, clock=ctx.clock)
    log.info("rtcm-serial: reading %s at %d baud", c.port, c.baud)

    async def reporter() -> None:
        while True:
            await asyncio.sleep(REPORT_PERIOD_S)
            report()

    async with asyncio.TaskGroup() as tg:
        tg.create_task(link.run())
        tg.create_task(reporter())
