"""``rowpilot sim``: the real-time simulator the real services are pointed at.

It creates the vehicle's devices as pseudo-terminals (NMEA receiver, PNI TCM
compass, and the RS232 steering controller of the tracked sprayer or the CAN
steering ECU behind an slcan adapter for the wheeled vehicle), prints one JSON
line per device on stdout (``{"device": "gnss", "protocol": "nmea", "path":
"/dev/pts/5"}``), publishes the same on ``sim/devices`` and the ground truth on
``sim/truth``, takes scenario and fault injection on ``sim/control``, and runs
until stopped. The plant advances on a fixed grid of the wall clock
(``dt_s``); a late wake-up is caught up, a stall longer than 0.5 s is skipped
and counted.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import math
from pathlib import Path

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime.config import VehicleConfig, replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.service import EXIT_CONFIG, ServiceContext, resolve_config, run_service, setup_logging
from rowpilot.sim.assembly import SimSettings, TrackedAssembly
from rowpilot.sim.ptys import PtyPort
from rowpilot.sim.realtime import MAX_CATCH_UP_S, announce, apply_controls, drive_when_up, gnss_loop, publish_periodic

log = logging.getLogger(__name__)



def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicle-kind", choices=[k.value for k in VehicleKind],
                        help="simulate this kind with built-in defaults (else the config's kind)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (runs are reproducible)")
    parser.add_argument("--speed-kmh", type=float, default=2.0, help="travel speed")
    parser.add_argument("--start", metavar="EAST,NORTH,HEADING", default="0,0,0",
                        help="start pose of the control point in the local frame (m, m, deg)")
    parser.add_argument("--terrain-slope-deg", type=float, default=0.0, help="rolling terrain amplitude")
    parser.add_argument("--no-noise", action="store_true", help="ideal sensors and plant")
    parser.add_argument("--origin", metavar="LAT,LON[,ALT]", default=None,
                        help="local frame origin in deg, deg, m (overrides the config's gnss.origin_*; "
                             "default 39.9,116.3, the demo's)")
    parser.add_argument("--hold-until-up", action="store_true",
                        help="stand at the start until every service of the config's [launch] services is up "
                             "(its health token), then drive off")
    parser.add_argument("--ntrip-caster", type=int, default=0, metavar="PORT",
                        help="run the NTRIP caster emulator on 127.0.0.1:PORT (mountpoint SIM, RTCM 1005 + MSM4 "
                             "at 1 Hz); the receiver then holds RTK fixed only with fresh corrections")
    parser.add_argument("--corrections-max-age", type=float, default=5.0, metavar="S",
                        help="with --ntrip-caster: corrections older than this drop the receiver to RTK float")
    parser.add_argument("--corrections-convergence", type=float, default=5.0, metavar="S",
                        help="with --ntrip-caster: fresh corrections for this long bring float back to fixed")
    parser.add_argument("--device-dir", type=Path, default=None,
                        help="also make stable symlinks <DIR>/gnss, compass, steering to the ptys")


def _settings(cfg: VehicleConfig, args: argparse.Namespace) -> SimSettings:
    try:
        east, north, heading = (float(v) for v in args.start.split(","))
    except ValueError as err:
        raise ConfigError(f"--start {args.start!r}: expected EAST,NORTH,HEADING in m, m, deg") from err
    if not all(math.isfinite(v) for v in (east, north, heading)):
        raise ConfigError(f"--start {args.start!r}: values must be finite")
    if not 0.0 <= args.speed_kmh <= 15.0:
        raise ConfigError(f"--speed-kmh {args.speed_kmh}: must be within 0..15 km/h")
    g = cfg.gnss
    if args.origin:
        try:
            parts = [float(v) for v in args.origin.split(",")]
        except ValueError:
            parts = []
        if len(parts) not in (2, 3):
            raise ConfigError(f"--origin {args.origin!r}: expected LAT,LON or LAT,LON,ALT (deg, deg, m)")
        g = replace_section(g, source="--origin", **dict(zip(("origin_lat_deg", "origin_lon_deg", "origin_alt_m"),
                                                            parts)))
    if not 0 <= args.ntrip_caster <= 65535:
        raise ConfigError(f"--ntrip-caster {args.ntrip_caster}: a TCP port, 1..65535 (0: none)")
    if not 0.5 <= args.corrections_max_age <= 60.0:
        raise ConfigError(f"--corrections-max-age {args.corrections_max_age}: must be within 0.5..60 s")
    if not 0.0 <= args.corrections_convergence <= 300.0:
        raise ConfigError(f"--corrections-convergence {args.corrections_convergence}: must be within 0..300 s")
    origin_lat = 39.9 if math.isnan(g.origin_lat_deg) else g.origin_lat_deg
    origin_lon = 116.3 if math.isnan(g.origin_lon_deg) else g.origin_lon_deg
    return SimSettings(kind=cfg.kind, seed=args.seed, speed_mps=args.speed_kmh / 3.6, start_east_m=east,
                       start_north_m=north, start_heading_deg=heading % 360.0, origin_lat_deg=origin_lat,
                       origin_lon_deg=origin_lon, origin_alt_m=g.origin_alt_m,
                       antenna_height_m=cfg.antenna.height_m, antenna_forward_m=cfg.antenna.forward_m,
                       antenna_left_m=cfg.antenna.left_m, terrain_slope_deg=args.terrain_slope_deg,
                       noise=not args.no_noise, caster_port=args.ntrip_caster,
                       corrections_max_age_s=args.corrections_max_age,
                       corrections_convergence_s=args.corrections_convergence)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = resolve_config(args, default_kind=VehicleKind(args.vehicle_kind or "tracked"), kind_overrides=True)
        if args.vehicle_kind:
            cfg = replace_section(cfg, kind=VehicleKind(args.vehicle_kind))
        settings = _settings(cfg, args)
    except ConfigError as err:
        setup_logging(args.log_level)
        log.error("%s", err)
        return EXIT_CONFIG
    hold = tuple(cfg.launch.services) if args.hold_until_up else ()
    if args.hold_until_up and not hold:
        setup_logging(args.log_level)
        log.error("--hold-until-up: the vehicle config names no [launch] services to wait for")
        return EXIT_CONFIG
    if settings.kind is VehicleKind.ISOBUS:
        from rowpilot.sim.isobus_realtime import run_isobus

        return run_service("sim", args, lambda ctx: run_isobus(ctx, settings, args.device_dir, hold), config=cfg)
    if settings.kind is VehicleKind.WHEELED:
        from rowpilot.sim.wheeled_realtime import run_wheeled

        return run_service("sim", args, lambda ctx: run_wheeled(ctx, settings, args.device_dir, hold), config=cfg)
    return run_service("sim", args, lambda ctx: run_tracked(ctx, settings, args.device_dir, hold), config=cfg)


async def plant_loop(ctx: ServiceContext, assembly, steering: PtyPort, compass: PtyPort) -> None:
    dt = assembly.settings.dt_s
    t_sim = ctx.clock()
    while True:
        now = ctx.clock()
        if now - t_sim > MAX_CATCH_UP_S:
            ctx.diag.count("plant_steps_skipped", int((now - t_sim) / dt))
            t_sim = now
        while t_sim <= now:
            status, comp = assembly.step(t_sim)
            steering.write(status)
            compass.write(comp)
            t_sim += dt
        await asyncio.sleep(max(0.0, t_sim - ctx.clock()))


async def run_tracked(ctx: ServiceContext, settings: SimSettings, device_dir: Path | None,
                      hold: tuple[str, ...] = ()) -> None:
    assembly = TrackedAssembly(settings)
    if hold:  # standing until the services are up (drive_when_up)
        assembly.speed_cmd_mps = 0.0
        assembly.state = dataclasses.replace(assembly.state, speed_mps=0.0, drive_speed_mps=0.0)
    loop = asyncio.get_running_loop()
    gnss = PtyPort("gnss", "nmea", device_dir)
    compass = PtyPort("compass", "tcm", device_dir)
    steering = PtyPort("steering", "rs232", device_dir)
    try:
        compass.start_reading(loop, lambda data: compass.write(assembly.compass_input(data, ctx.clock())))
        steering.start_reading(loop, lambda data: assembly.steering_input(data, ctx.clock()))
        devices = announce(ctx, [(p.name, p.protocol, p.path) for p in (gnss, compass, steering)])
        log.info("sim: tracked sprayer at (%.2f, %.2f) heading %.1f, %.2f km/h",
                 settings.start_east_m, settings.start_north_m, settings.start_heading_deg, settings.speed_mps * 3.6)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(plant_loop(ctx, assembly, steering, compass))
            tg.create_task(gnss_loop(ctx, assembly, gnss))
            tg.create_task(publish_periodic(ctx, assembly, devices))
            tg.create_task(apply_controls(ctx, assembly))
            if hold:
                tg.create_task(drive_when_up(ctx, assembly, hold, settings.speed_mps))
    finally:
        for port in (gnss, compass, steering):
            port.close(loop)
