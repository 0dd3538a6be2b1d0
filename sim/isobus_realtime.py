"""The steer-ready tractor in the real-time simulator (``rowpilot sim --vehicle-kind
isobus``): its steering controller (sim/isobus_tractor.py) behind an slcan adapter
on a pseudo-terminal at 250 kbit/s with 29-bit identifiers (python-can's ``slcan``
interface opens the slave path), plus the GNSS receiver and compass ptys of
every vehicle. ``sim/control`` ``driver_torque_nm`` is the operator's hand on the
wheel (beyond 2 N m: operator override); ``steering_silent`` unplugs the
controller from the bus."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

from rowpilot.protocol.isobus_guidance import ISOBUS_BITRATE, J1939Frame
from rowpilot.services.runtime.service import ServiceContext
from rowpilot.sim.assembly import SimSettings
from rowpilot.sim.isobus_tractor import IsobusAssembly, SteerReadyParams
from rowpilot.sim.ptys import PtyPort
from rowpilot.sim.realtime import MAX_CATCH_UP_S, announce, apply_controls, drive_when_up, gnss_loop, publish_periodic
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter
from rowpilot.sim.wheeled_realtime import _link

__all__ = ["isobus_adapter", "run_isobus", "tractor_loop"]

log = logging.getLogger(__name__)


def isobus_adapter(assembly: IsobusAssembly, clock) -> SlcanPtyAdapter:
    """The slcan adapter with the tractor's steering controller on its bus."""
    adapter: SlcanPtyAdapter

    def on_frame(can_id: int, data: bytes, _now: float) -> None:
        send(adapter, assembly.can_input(can_id, data, clock()))

    adapter = SlcanPtyAdapter(on_frame, bus_bitrate=ISOBUS_BITRATE, extended=True)
    return adapter


def send(adapter: SlcanPtyAdapter, frames: list[J1939Frame]) -> None:
    for frame in frames:
        adapter.send(frame.can_id, frame.data)


async def tractor_loop(clock, assembly: IsobusAssembly, adapter: SlcanPtyAdapter, compass: PtyPort | None = None,
                       on_skip=None) -> None:
    """The plant and the controller on a fixed grid of ``clock`` (``dt_s``); a stall
    longer than MAX_CATCH_UP_S is skipped (and counted by ``on_skip``)."""
    dt = assembly.dt_s
    send(adapter, assembly.start(clock()))
    t_sim = clock()
    while True:
        now = clock()
        if now - t_sim > MAX_CATCH_UP_S:
            if on_skip is not None:
                on_skip(int((now - t_sim) / dt))
            t_sim = now
        adapter.poll()  # frames that came while this loop was held off count before any timeout
        while t_sim <= now:
            send(adapter, assembly.step(t_sim))
            if compass is not None:
                compass.write(assembly.compass_output(t_sim))
            t_sim += dt
        await asyncio.sleep(max(0.0, min(t_sim - clock(), 0.002)))


async def run_isobus(ctx: ServiceContext, settings: SimSettings, device_dir: Path | None,
                     hold: tuple[str, ...] = ()) -> None:
    cfg = ctx.config
    params = SteerReadyParams(guidance_address=cfg.isobus.address,
                              max_curvature_1pm=max(0.25, cfg.curvature.max_1pm * 1.25))
    assembly = IsobusAssembly(settings, cfg.wheeled.wheelbase_m, params)
    if hold:  # standing until the services are up (drive_when_up)
        assembly.speed_cmd_mps = 0.0
    loop = asyncio.get_running_loop()
    gnss = PtyPort("gnss", "nmea", device_dir)
    compass = PtyPort("compass", "tcm", device_dir)
    adapter = isobus_adapter(assembly, ctx.clock)
    adapter.start()
    isobus_path = _link(device_dir, "isobus", adapter.slave_path)
    try:
        compass.start_reading(loop, lambda data: compass.write(assembly.compass_input(data, ctx.clock())))
        devices = announce(ctx, [(gnss.name, gnss.protocol, gnss.path), (compass.name, compass.protocol, compass.path),
                                 ("isobus", "slcan", isobus_path)])
        log.info("sim: steer-ready tractor (wheelbase %.2f m, steering controller at 0x%02X) at (%.2f, %.2f) "
                 "heading %.1f, %.2f km/h", cfg.wheeled.wheelbase_m, params.address, settings.start_east_m,
                 settings.start_north_m, settings.start_heading_deg, settings.speed_mps * 3.6)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(tractor_loop(ctx.clock, assembly, adapter, compass,
                                        lambda n: ctx.diag.count("plant_steps_skipped", n)))
            tg.create_task(gnss_loop(ctx, assembly, gnss))
            tg.create_task(publish_periodic(ctx, assembly, devices))
            tg.create_task(apply_controls(ctx, assembly))
            if hold:
                tg.create_task(drive_when_up(ctx, assembly, hold, settings.speed_mps))
    finally:
        adapter.close()
        for port in (gnss, compass):
            port.close(loop)
