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

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime.bus import INPUT_INBOX, Inbox, Overflow, Sample
from rowpilot.protocol.grant import CommandSigner, GrantSigner
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.schedule import ticks
from rowpilot.services.runtime.service import ServiceContext, run_service
from rowpilot.services.steering.core import (
    ActuatorMonitor,
    CurvatureSteering,
    TrackedSteering,
    WheeledSteering,
    WheeledSteeringNode,
    curvature_params_from_config,
    monitor_params_from_config,
    tracked_params_from_config,
    wheeled_params_from_config,
)

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicle-kind", choices=[k.value for k in VehicleKind],
                        help="without --config: the kind of vehicle to steer (default tracked)")


def run(args: argparse.Namespace) -> int:
    kind = VehicleKind(args.vehicle_kind) if args.vehicle_kind else VehicleKind.TRACKED
    return run_service("steering", args, main, default_kind=kind)


class _SignedPublisher:
    """steer/command signed with the vehicle's key on the bridge's latest challenge
    (protocol/grant.py): a bridge takes no other command."""

    def __init__(self, ctx: ServiceContext, signer: CommandSigner) -> None:
        self._pub = ctx.bus.publisher(ctx.keys.key(Signal.STEER_COMMAND))
        self.signer = signer

    def send(self, cmd: m.SteerCommand) -> None:
        self._pub.send(self.signer.sign(cmd))


async def main(ctx: ServiceContext) -> None:
    try:
        signer = CommandSigner(GrantSigner(load_or_create_grant_key(ctx.config.security.grant_key_file),
                                           ctx.config.id))
    except ConfigError as err:
        raise ConfigError(f"steering: {err}") from err
    requests = ctx.bus.subscribe(ctx.keys.key(Signal.NAV_STEER_REQUEST), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
    pub = _SignedPublisher(ctx, signer)
    period = 1.0 / ctx.config.steering.rate_hz
    if ctx.config.kind is VehicleKind.WHEELED:
        await _run_wheeled(ctx, requests, pub, period)
    elif ctx.config.kind is VehicleKind.ISOBUS:
        await _run_curvature(ctx, requests, pub, period)
    else:
        await _run_tracked(ctx, requests, pub, period)


def _ticks(ctx: ServiceContext, period: float):
    return ticks(period, lambda skipped: ctx.diag.count("steer_command_ticks_skipped", skipped))


async def _run_wheeled(ctx: ServiceContext, requests: Inbox[Sample], pub, period: float) -> None:
    node = WheeledSteeringNode(WheeledSteering(wheeled_params_from_config(ctx.config)),
                               ActuatorMonitor(monitor_params_from_config(ctx.config.steering)))
    statuses = ctx.bus.subscribe(ctx.keys.key(Signal.STEER_STATUS), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)

    async def take_requests() -> None:
        async for sample in requests:
            req = ctx.decode(sample, m.SteerRequest, "nav/steer_request")
            if req is not None:
                node.on_request(req, sample.received)

    async def watch_status() -> None:
        async for sample in statuses:
            st = ctx.decode(sample, m.SteerStatus, "steer/status")
            if st is None:
                continue
            pub.signer.saw(st)
            changed = node.on_status(st, sample.received)
            if changed:
                log.error("steering: actuator fault %s: %s", ", ".join(changed),
                          "; ".join(node.monitor.reasons.values()))

    async def publish() -> None:
        async for _ in _ticks(ctx, period):
            now = ctx.clock()
            pub.send(node.command(now))
            ctx.diag.tick("steer/command", now)
            ctx.diag.set_drops("nav/steer_request", requests.dropped)

    async with asyncio.TaskGroup() as tg:
        tg.create_task(take_requests())
        tg.create_task(watch_status())
        tg.create_task(publish())


async def _run_tracked(ctx: ServiceContext, requests: Inbox[Sample], pub, period: float) -> None:
    steering = TrackedSteering(tracked_params_from_config(ctx.config))
    attitude = ctx.bus.subscribe(ctx.keys.key(Signal.COMPASS_ATTITUDE), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
    statuses = ctx.bus.subscribe(ctx.keys.key(Signal.STEER_STATUS), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)

    async def take_challenges() -> None:
        async for sample in statuses:
            st = ctx.decode(sample, m.SteerStatus, "steer/status")
            if st is not None:
                pub.signer.saw(st)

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
        async for _ in _ticks(ctx, period):
            now = ctx.clock()
            pub.send(steering.command(now))
            ctx.diag.tick("steer/command", now)
            ctx.diag.set_drops("compass/attitude", attitude.dropped)

    async with asyncio.TaskGroup() as tg:
        tg.create_task(take_requests())
        tg.create_task(take_heading())
        tg.create_task(take_challenges())
        tg.create_task(publish())


async def _run_curvature(ctx: ServiceContext, requests: Inbox[Sample], pub, period: float) -> None:
    """ISOBUS: the navigator's bicycle angle as a curvature command within the
    tractor's limits (services/steering/core.py CurvatureSteering); the machine's
    own controller closes the loop, so there is no actuator monitor here."""
    steering = CurvatureSteering(curvature_params_from_config(ctx.config))
    statuses = ctx.bus.subscribe(ctx.keys.key(Signal.STEER_STATUS), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)

    async def take_requests() -> None:
        async for sample in requests:
            req = ctx.decode(sample, m.SteerRequest, "nav/steer_request")
            if req is not None:
                steering.on_request(req, sample.received)

    async def watch_status() -> None:
        async for sample in statuses:
            st = ctx.decode(sample, m.SteerStatus, "steer/status")
            if st is not None:
                pub.signer.saw(st)
                steering.on_status(st)

    async def publish() -> None:
        async for _ in _ticks(ctx, period):
            now = ctx.clock()
            pub.send(steering.command(now))
            ctx.diag.tick("steer/command", now)
            ctx.diag.set_drops("nav/steer_request", requests.dropped)

    async with asyncio.TaskGroup() as tg:
        tg.create_task(take_requests())
        tg.create_task(watch_status())
        tg.create_task(publish())
