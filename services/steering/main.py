"""``rowpilot steering``: nav/steer_request -> steer/command at 50 Hz.

Wheeled: the bicycle angle becomes the right-wheel set-point in the ECU's own
sensor frame (Ackermann, calibration, clamps; services/steering/core.py), and
the actuator monitor compares it with the ECU's reported wheel angle
(steer/status) to catch a stuck or runaway actuator. Tracked: the heading PID
runs on every compass/attitude sample and drives the valves.

The mode a command carries is what steering *wants* (auto while its inputs are
fresh and no actuator fault is latched); whether the vehicle actually steers is
decided by the supervisor's grant, which the bridge enforces.
"""

from __future__ import annotations

import argparse
import asyncio
import logging

import msgspec

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.messages import Mode, VehicleKind
from rowpilot.services.runtime.bus import INPUT_INBOX, Inbox, Overflow, Sample
from rowpilot.services.runtime.service import ServiceContext, run_service
from rowpilot.services.steering.core import (ActuatorMonitor, TrackedSteering, WheeledSteering, monitor_params_from_config,
                                    tracked_params_from_config, wheeled_params_from_config)

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicle-kind", choices=[k.value for k in VehicleKind],
                        help="without --config: the kind of vehicle to steer (default tracked)")


def run(args: argparse.Namespace) -> int:
    kind = VehicleKind(args.vehicle_kind) if args.vehicle_kind else VehicleKind.TRACKED
    return run_service("steering", args, main, default_kind=kind)



async def main(ctx: ServiceContext) -> None:
    requests = ctx.bus.subscribe(ctx.keys.key(Signal.NAV_STEER_REQUEST), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
    pub = ctx.bus.publisher(ctx.keys.key(Signal.STEER_COMMAND))
    period = 1.0 / ctx.config.steering.rate_hz
    if ctx.config.kind is VehicleKind.WHEELED:
        await _run_wheeled(ctx, requests, pub, period)
    else:
        await _run_tracked(ctx, requests, pub, period)


async def _tick(period: float, clock):
    """A drift-free schedule: yields at start + k * period (skipping ahead after a stall)."""
    loop = asyncio.get_running_loop()
    next_t = loop.time()
    while True:
        next_t += period
        delay = next_t - loop.time()
        if delay < -period:
            next_t = loop.time()
            delay = 0.0
        await asyncio.sleep(max(0.0, delay))
        yield clock()


async def _run_wheeled(ctx: ServiceContext, requests: Inbox[Sample], pub, period: float) -> None:
    steering = WheeledSteering(wheeled_params_from_config(ctx.config))
    monitor = ActuatorMonitor(monitor_params_from_config(ctx.config.steering))
    statuses = ctx.bus.subscribe(ctx.keys.key(Signal.STEER_STATUS), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
    faults: list[str] = []

    async def take_requests() -> None:
        async for sample in requests:
            req = ctx.decode(sample, m.SteerRequest, "nav/steer_request")
            if req is not None:
                steering.setpoint(req, sample.received)

    async def watch_status() -> None:
        nonlocal faults
        async for sample in statuses:
            st = ctx.decode(sample, m.SteerStatus, "steer/status")
            if st is None or st.wheel_angle_deg is None:
                continue
            sp = steering.last_setpoint
            found = monitor.update(sp.ecu_target_deg, sp.rate_radps, st.wheel_angle_deg,
                                   st.mode is Mode.AUTO, sample.received)
            new = sorted(f.value for f in found)
            if new != faults:
                if new:
                    log.error("steering: actuator fault %s: %s", ", ".join(new),
                              "; ".join(monitor.reasons.values()))
                faults = new

    async def publish() -> None:
        async for now in _tick(period, ctx.clock):
            cmd = steering.command(now)
            if faults:
                cmd = msgspec.structs.replace(cmd, mode=Mode.MANUAL, faults=list(faults))
            pub.send(cmd)
            ctx.diag.tick("steer/command", now)
            ctx.diag.set_drops("nav/steer_request", requests.dropped)

    async with asyncio.TaskGroup() as tg:
        tg.create_task(take_requests())
        tg.create_task(watch_status())
        tg.create_task(publish())


async def _run_tracked(ctx: ServiceContext, requests: Inbox[Sample], pub, period: float) -> None:
    steering = TrackedSteering(tracked_params_from_config(ctx.config))
    attitude = ctx.bus.subscribe(ctx.keys.key(Signal.COMPASS_ATTITUDE), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)

    async def take_requests() -> None:
        async for sample in requests:
            req = ctx.decode(sample, m.SteerRequest, "nav/steer_request")
            if req is not None:
                steering.on_request(req, sample.received)

    async def take_heading() -> None:
        async for sample in attitude:
            att = ctx.decode(sample, m.CompassAttitude, "compass/attitude")
            if att is not None:
                steering.on_heading(att.heading_deg, sample.received)

    async def publish() -> None:
        async for now in _tick(period, ctx.clock):
            pub.send(steering.command(now))
            ctx.diag.tick("steer/command", now)
            ctx.diag.set_drops("compass/attitude", attitude.dropped)

    async with asyncio.TaskGroup() as tg:
        tg.create_task(take_requests())
        tg.create_task(take_heading())
        tg.create_task(publish())
