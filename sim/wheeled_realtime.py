"""The wheeled tractor in the real-time simulator: the emulated CAN ECU behind an
slcan adapter on a pseudo-terminal (python-can's ``slcan`` interface opens its
slave path), plus the GNSS receiver and compass ptys of every vehicle."""

from __future__ import annotations

import asyncio
import logging
import os
from pathlib import Path

from rowpilot.services.runtime.service import ServiceContext
from rowpilot.sim.assembly import SimSettings, WheeledAssembly
from rowpilot.sim.realtime import MAX_CATCH_UP_S, announce, apply_controls, drive_when_up, gnss_loop, publish_periodic
from rowpilot.sim.ptys import PtyPort
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter

log = logging.getLogger(__name__)


def _link(device_dir: Path | None, name: str, target: str) -> str:
    if device_dir is None:
        return target
    device_dir.mkdir(parents=True, exist_ok=True)
    link = device_dir / name
    tmp = device_dir / f".{name}.tmp"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(target)
    os.replace(tmp, link)
    return str(link)


async def _ecu_loop(ctx: ServiceContext, assembly: WheeledAssembly, adapter: SlcanPtyAdapter,
                    compass: PtyPort) -> None:
    dt = assembly.dt_s
    t_sim = ctx.clock()
    while True:
        now = ctx.clock()
        if now - t_sim > MAX_CATCH_UP_S:
            ctx.diag.count("ecu_ticks_skipped", int((now - t_sim) / dt))
            t_sim = now
        while t_sim <= now:
            payload = assembly.step(t_sim)
            if payload is not None:
                adapter.send(0x006, payload)
            compass.write(assembly.compass_output(t_sim))
            t_sim += dt
        await asyncio.sleep(max(0.0, min(t_sim - ctx.clock(), 0.002)))


async def run_wheeled(ctx: ServiceContext, settings: SimSettings, device_dir: Path | None,
                      hold: tuple[str, ...] = ()) -> None:
    geometry = ctx.config.wheeled
    assembly = WheeledAssembly(settings, geometry.wheelbase_m, geometry.kingpin_track_m)
    if hold:  # standing until the services are up (drive_when_up)
        assembly.speed_cmd_mps = 0.0
    loop = asyncio.get_running_loop()
    gnss = PtyPort("gnss", "nmea", device_dir)
    compass = PtyPort("compass", "tcm", device_dir)
    adapter = SlcanPtyAdapter(lambda can_id, data, now: assembly.can_input(can_id, data, ctx.clock()))
    adapter.start()
    ecu_path = _link(device_dir, "ecu", adapter.slave_path)
    try:
        compass.start_reading(loop, lambda data: compass.write(assembly.compass_input(data, ctx.clock())))
        devices = announce(ctx, [(gnss.name, gnss.protocol, gnss.path), (compass.name, compass.protocol, compass.path),
                                 ("ecu", "slcan", ecu_path)])
        log.info("sim: wheeled tractor (wheelbase %.2f m) at (%.2f, %.2f) heading %.1f, %.2f km/h",
                 geometry.wheelbase_m, settings.start_east_m, settings.start_north_m, settings.start_heading_deg,
                 settings.speed_mps * 3.6)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(_ecu_loop(ctx, assembly, adapter, compass))
            tg.create_task(gnss_loop(ctx, assembly, gnss))
            tg.create_task(publish_periodic(ctx, assembly, devices))
            tg.create_task(apply_controls(ctx, assembly))
            if hold:
                tg.create_task(drive_when_up(ctx, assembly, hold, settings.speed_mps))
    finally:
        adapter.close()
        for port in (gnss, compass):
            port.close(loop)
