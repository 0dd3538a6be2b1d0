"""What both real-time simulators share (``rowpilot sim``, tracked and wheeled, and
the CAN-tap variant :mod:`rowpilot.sim.bus_tap`): the device announcement, fault
injection on ``sim/control``, the periodic ``sim/truth`` / ``sim/devices``
publications and the GNSS receiver's epoch loop."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sys

import msgspec

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import Signal
from rowpilot.services.runtime.bus import Overflow
from rowpilot.services.runtime.schedule import ticks
from rowpilot.services.runtime.service import ServiceContext
from rowpilot.sim import corrections
from rowpilot.sim.ptys import PtyPort

log = logging.getLogger(__name__)

TRUTH_PERIOD_S = 0.05
DEVICES_PERIOD_S = 1.0
MAX_CATCH_UP_S = 0.5
"""A simulation loop more than this behind the wall clock skips ahead (counted)
instead of computing the backlog."""


def announce(ctx: ServiceContext, ports: list[tuple[str, str, str]]) -> m.SimDevices:
    """Print one JSON line per device (stdout, flushed) and build sim/devices."""
    devices = [m.DeviceInfo(device=name, protocol=proto, path=path) for name, proto, path in ports]
    for d in devices:
        sys.stdout.write(json.dumps({"device": d.device, "protocol": d.protocol, "path": d.path}) + "\n")
    sys.stdout.flush()
    return m.SimDevices(stamp=ctx.clock(), devices=devices)


async def apply_controls(ctx: ServiceContext, assembly) -> None:
    """sim/control: scenario changes and fault injection."""
    inbox = ctx.bus.subscribe(ctx.keys.key(Signal.SIM_CONTROL), maxsize=32, overflow=Overflow.DROP_NEWEST)
    async for sample in inbox:
        try:
            ctl = m.decode(sample.payload, m.SimControl, sample.key)
        except MessageDecodeError as err:
            ctx.diag.decode_error("sim/control", err, ctx.clock(), log)
            continue
        log.info("sim: control %s", {k: v for k, v in msgspec.structs.asdict(ctl).items()
                                        if v is not None and k != "stamp"})
        if ctl.gnss_quality is not None:
            assembly.set_gnss_quality(ctl.gnss_quality)
        if ctl.gnss_silent is not None:
            assembly.faults.gnss_silent = ctl.gnss_silent
        if ctl.compass_silent is not None:
            assembly.faults.compass_silent = ctl.compass_silent
        if ctl.steering_silent is not None:
            assembly.faults.steering_silent = ctl.steering_silent
        if ctl.driver_torque_nm is not None:
            assembly.faults.driver_torque_nm = ctl.driver_torque_nm
        if ctl.speed_mps is not None:
            assembly.speed_cmd_mps = ctl.speed_mps
        if ctl.caster is not None:
            await corrections.set_caster_mode(assembly, ctl.caster)
        if ctl.corrections_max_age_s is not None and hasattr(assembly, "set_corrections_max_age"):
            assembly.set_corrections_max_age(ctl.corrections_max_age_s)


async def publish_periodic(ctx: ServiceContext, assembly, devices: m.SimDevices) -> None:
    truth_pub = ctx.bus.publisher(ctx.keys.key(Signal.SIM_TRUTH))
    devices_pub = ctx.bus.publisher(ctx.keys.key(Signal.SIM_DEVICES))
    every = max(1, round(DEVICES_PERIOD_S / TRUTH_PERIOD_S))
    n = 0
    async for _ in ticks(TRUTH_PERIOD_S, lambda skipped: ctx.diag.count("truth_ticks_skipped", skipped)):
        now = ctx.clock()
        truth_pub.send(assembly.truth(now))
        ctx.diag.tick("sim/truth", now)
        if n % every == 0:
            devices_pub.send(msgspec.structs.replace(devices, stamp=now))
        n += 1


async def gnss_loop(ctx: ServiceContext, assembly, port: PtyPort) -> None:
    """One epoch per receiver period on the UTC grid, written after the output latency;
    what the host writes back (RTCM) reaches the receiver, and with
    ``caster_port`` the NTRIP caster emulator runs beside it (sim/corrections.py)."""
    await corrections.start(ctx, assembly, port, asyncio.get_running_loop())
    period = assembly.gnss.period_s
    latency = assembly.gnss.params.latency_s
    t_epoch = math.floor(ctx.clock() / period) * period + period
    while True:
        await asyncio.sleep(max(0.0, t_epoch + latency - ctx.clock()))
        port.write(assembly.gnss_epoch(t_epoch))
        ctx.diag.tick("gnss_epochs", ctx.clock())
        t_epoch += period
        if ctx.clock() - t_epoch > MAX_CATCH_UP_S:
            t_epoch = math.floor(ctx.clock() / period) * period + period
            ctx.diag.count("gnss_epochs_skipped")


async def drive_when_up(ctx: ServiceContext, assembly, services: tuple[str, ...], speed_mps: float) -> None:
    """The simulated driver keeps the vehicle standing at its start pose until every
    one of ``services`` holds its liveliness token (health/<service>), then drives
    off at ``speed_mps``, once: an operator can then engage at the row's start
    however long the stack took to come up (a compose stack starts service after
    service, each waiting on the previous one's healthcheck)."""
    wanted = set(services)
    changes = ctx.bus.subscribe_liveliness(ctx.keys.health_all())
    alive: set[str] = set()
    log.info("sim: standing at the start until %s are up", ", ".join(sorted(wanted)))
    async for change in changes:
        (alive.add if change.alive else alive.discard)(change.key.rsplit("/", 1)[-1])
        if wanted <= alive:
            break
    assembly.speed_cmd_mps = speed_mps
    log.info("sim: every service is up: driving off at %.2f km/h", speed_mps * 3.6)
