"""Corrections in the real-time simulator: the NTRIP caster emulator
(sim/ntrip_caster.py) next to the vehicle, and the receiver emulator reading the
RTCM that ``rowpilot gnss`` writes to its port (sim/gnss_emulator.py
CorrectionsModel). ``rowpilot sim --ntrip-caster PORT`` turns both on."""

from __future__ import annotations

import logging

from rowpilot.services.runtime.service import ServiceContext
from rowpilot.sim.ntrip_caster import MODES, CasterEmulator, Mountpoint
from rowpilot.sim.ptys import PtyPort

log = logging.getLogger(__name__)

MOUNTPOINT = "SIM"
"""The caster emulator's mountpoint: a base station beside the local origin."""


async def start(ctx: ServiceContext, assembly, port: PtyPort, loop) -> CasterEmulator | None:
    """Read the receiver's port (RTCM in) and, with ``caster_port``, start the caster."""
    def rtcm_in(data: bytes) -> None:
        if assembly.gnss_rtcm(data, ctx.clock()):
            ctx.diag.tick("rtcm_frames_in", ctx.clock())

    port.start_reading(loop, rtcm_in)
    s = assembly.settings
    if not getattr(s, "caster_port", 0):
        return None
    caster = CasterEmulator([Mountpoint(MOUNTPOINT, s.origin_lat_deg + 0.002, s.origin_lon_deg + 0.002,
                                        s.origin_alt_m, station_id=1)], port=s.caster_port)
    await caster.start()
    assembly.caster = caster
    log.info("sim: NTRIP caster emulator on 127.0.0.1:%d, mountpoint %s", caster.port, MOUNTPOINT)
    return caster


async def set_caster_mode(assembly, mode: str) -> None:
    """sim/control ``caster``: up, down, stall, wrong_password, no_mountpoint."""
    caster = getattr(assembly, "caster", None)
    if caster is None:
        log.warning("sim: caster %r asked, but no caster runs (rowpilot sim --ntrip-caster PORT)", mode)
        return
    if mode not in MODES:
        log.warning("sim: caster mode %r is not one of %s", mode, ", ".join(MODES))
        return
    await caster.set_mode(mode)
    log.info("sim: caster %s", mode)
