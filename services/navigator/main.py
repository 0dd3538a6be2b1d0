"""``rowpilot navigator``: gnss/fix + heading + attitude -> nav/steer_request and nav/state.

Once per fix the navigator core (services/navigator/core.py, NavigatorNode)
picks the heading (dual-antenna gnss/heading when fresh, else the compass), moves
the antenna position to the control point with the lever arm and the compass's
roll and pitch, resumes a restarted mission where the vehicle is, and tracks the
path; this shell only moves messages. It refuses to produce a request from stale or non-RTK input
and says why in nav/state (ready false); what that means for the vehicle is the
supervisor's decision. Mission events go to nav/events, and the plan is
published on nav/plan (at start and every few seconds, for monitors that join late).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.controllers import VehicleModel, make_controller
from rowpilot.services.navigator.core import Navigator, NavigatorNode, NavigatorParams
from rowpilot.services.navigator.mission import Mission, MissionError, load_mission, save_mission
from rowpilot.services.navigator.nudge import Nudge
from rowpilot.services.runtime.bus import INPUT_INBOX, Overflow
from rowpilot.services.runtime.config import replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.schedule import ticks
from rowpilot.services.runtime.service import EXIT_CONFIG, ServiceContext, resolve_config, run_service, setup_logging

log = logging.getLogger(__name__)

PLAN_PERIOD_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", help="mission file (overrides the config's navigator.mission)")
    parser.add_argument("--controller", help="path-tracking controller (overrides the config)")
    parser.add_argument("--vehicle-kind", choices=[k.value for k in VehicleKind],
                        help="without --config: the kind of vehicle (default tracked)")


def run(args: argparse.Namespace) -> int:
    kind = VehicleKind(args.vehicle_kind) if args.vehicle_kind else VehicleKind.TRACKED
    try:
        cfg = resolve_config(args, default_kind=kind)
        nav = replace_section(cfg.navigator, mission=args.mission or cfg.navigator.mission,
                              controller=args.controller or cfg.navigator.controller)
        cfg = replace_section(cfg, navigator=nav)
        if not nav.mission:
            raise ConfigError("navigator: no mission (navigator.mission in the config, or --mission FILE)")
        mission = load_mission(nav.mission)
        # The vehicle model decides how the navigator steers: an ISOBUS tractor is a
        # wheeled (bicycle) vehicle to it, whatever takes the command downstream.
        model = VehicleModel.from_config(cfg)
        controller = make_controller(nav.controller, model.kind, model)
    except (ConfigError, MissionError) as err:
        setup_logging(args.log_level)
        log.error("%s", err)
        return EXIT_CONFIG
    except Exception as err:  # ControllerError and PathError are ServiceErrors too
        setup_logging(args.log_level)
        log.error("navigator: %s", err)
        return EXIT_CONFIG

    async def entry(ctx: ServiceContext) -> None:
        await main(ctx, mission, controller)

    return run_service("navigator", args, entry, config=cfg)


async def main(ctx: ServiceContext, mission: Mission, controller) -> None:
    cfg = ctx.config
    nav = Navigator(NavigatorParams.from_config(cfg), controller, controller.vehicle.kind)
    node = NavigatorNode(nav, mission.path, mission.mission_id, cfg.antenna,
                         nudge=Nudge(mission.nudge_east_m, mission.nudge_north_m))
    keys = ctx.keys
    fixes = ctx.bus.subscribe(keys.key(Signal.GNSS_FIX), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
    headings = ctx.bus.subscribe(keys.key(Signal.GNSS_HEADING), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
    attitudes = ctx.bus.subscribe(keys.key(Signal.COMPASS_ATTITUDE), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
    nudges = ctx.bus.subscribe(keys.key(Signal.SUPERVISOR_LINE_SHIFT), maxsize=16)
    req_pub = ctx.bus.publisher(keys.key(Signal.NAV_STEER_REQUEST))
    state_pub = ctx.bus.publisher(keys.key(Signal.NAV_STATE))
    events_pub = ctx.bus.publisher(keys.key(Signal.NAV_EVENTS), block=True)  # few, and none may be lost
    plan_pub = ctx.bus.publisher(keys.key(Signal.NAV_PLAN))
    loaded = node.start(ctx.clock())
    events_pub.send(loaded)
    log.info("navigator: %s with the %s controller", loaded.detail, controller.name)

    async def take_headings() -> None:
        async for sample in headings:
            msg = ctx.decode(sample, m.GnssHeading, "gnss/heading")
            if msg is not None:
                node.on_heading(msg, sample.received)

    async def take_attitude() -> None:
        async for sample in attitudes:
            msg = ctx.decode(sample, m.CompassAttitude, "compass/attitude")
            if msg is not None:
                node.on_attitude(msg, sample.received)

    async def take_nudges() -> None:
        """supervisor/line_shift (the supervisor's checks passed): shift the mission, store the shift with it."""
        nonlocal mission
        async for sample in nudges:
            msg = ctx.decode(sample, m.LineShift, "supervisor/line_shift")
            if msg is None:
                continue
            shift = node.on_nudge(msg, ctx.clock())
            mission = dataclasses.replace(mission, nudge_east_m=shift.east_m, nudge_north_m=shift.north_m)
            log.info("navigator: nudge %s %+.3f m from %s: the mission is shifted (%+.3f, %+.3f) m", msg.action.value,
                     msg.offset_m, msg.requester or "?", shift.east_m, shift.north_m)
            if cfg.navigator.mission:
                try:
                    await asyncio.to_thread(save_mission, mission, cfg.navigator.mission)
                except MissionError as err:
                    log.error("navigator: the nudge is applied but could not be stored: %s", err)

    async def publish_plan() -> None:
        # The path as driven: nudged when the line has been shifted.
        plan_pub.send(dataclasses.replace(mission, path=node.path).nav_plan(ctx.clock()))
        async for _ in ticks(PLAN_PERIOD_S):
            plan_pub.send(dataclasses.replace(mission, path=node.path).nav_plan(ctx.clock()))

    async def take_fixes() -> None:
        async for sample in fixes:
            fix = ctx.decode(sample, m.GnssFix, "gnss/fix")
            if fix is not None:
                now = ctx.clock()
                out = node.on_fix(fix, sample.received, now)
                if out.steer_request is not None:
                    req_pub.send(out.steer_request)
                    ctx.diag.tick("nav/steer_request", now)
                state_pub.send(out.state)
                for event in out.events:
                    events_pub.send(event)
                    log.info("navigator: %s%s", event.kind.value, f" row {event.row}" if event.row is not None else "")
            ctx.diag.set_drops("gnss/fix", fixes.dropped)

    async with asyncio.TaskGroup() as tg:
        tg.create_task(publish_plan())
        tg.create_task(take_headings())
        tg.create_task(take_attitude())
        tg.create_task(take_nudges())
        tg.create_task(take_fixes())
