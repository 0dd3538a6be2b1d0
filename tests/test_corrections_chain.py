"""The corrections chain, every real component in one process on the real clock:
caster emulator -> rowpilot ntrip's main (FakeBus) -> gnss/rtcm -> the gnss
service's RtcmForwarder -> the receiver emulator's port -> its NMEA -> decoder,
EpochAssembler, GnssCore -> the supervisor core (the other streams healthy).

Acceptance (caster down): RTK fixed -> float within the configured corrections
age -> manual (the float grace) -> caster back -> fixed -> engage accepted."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import GgaFixQuality, Mode
from rowpilot.protocol.nmea import EpochAssembler, NmeaDecoder
from rowpilot.protocol.rtcm import build_frame
from rowpilot.services.gnss.core import GnssCore, GnssParams, RtcmForwarder
from rowpilot.services.ntrip import main as ntrip_main
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import default_vehicle_config, replace_section
from rowpilot.services.runtime.service import serve
from rowpilot.services.supervisor.core import Supervisor, SupervisorParams
from rowpilot.sim.gnss_emulator import (
    CorrectionsModel,
    CorrectionsParams,
    GnssEmulator,
    GnssEmulatorParams,
    TrueAntenna,
    worse_quality,
)
from rowpilot.sim.ntrip_caster import CasterEmulator, Mountpoint

FIXED, FLOAT, SINGLE = GgaFixQuality.RTK_FIXED, GgaFixQuality.RTK_FLOAT, GgaFixQuality.GPS
FRAME = build_frame(bytes((1005 >> 4, (1005 & 15) << 4)) + bytes(17))


def test_corrections_model_fixed_float_single_and_back() -> None:
    c = CorrectionsModel(CorrectionsParams(max_age_s=5.0, float_age_s=30.0, convergence_s=5.0))
    assert c.quality(0.0) == SINGLE and c.age_s(0.0) is None
    assert c.feed(FRAME[:10], 0.0) == 0 and c.quality(0.0) == SINGLE  # half a frame is nothing
    c.feed(FRAME[10:], 0.0)
    assert c.quality(0.0) == FLOAT  # converging
    for t in range(1, 11):
        c.feed(FRAME, float(t))
    assert c.quality(10.0) == FIXED
    assert c.quality(15.0) == FIXED and c.quality(15.1) == FLOAT  # the outage
    assert c.error_scale(15.1) > 1.0 and c.error_scale(40.0) == 5.0
    assert c.quality(40.1) == SINGLE
    c.feed(FRAME, 50.0)
    assert c.quality(50.0) == FLOAT and c.quality(54.9) == FLOAT
    c.feed(FRAME, 55.0)
    assert c.quality(55.0) == FIXED  # converged again
    assert worse_quality(FIXED, FLOAT) == FLOAT and worse_quality(SINGLE, FIXED) == SINGLE


def test_emulator_quality_follows_the_corrections_and_the_injected_limit() -> None:
    emu = GnssEmulator(GnssEmulatorParams(noise=False), LocalFrame(39.9, 116.3, 50.0), np.random.default_rng(1))
    emu.model_corrections(CorrectionsParams(max_age_s=1.0, convergence_s=0.0))
    truth = TrueAntenna(0.0, 0.0, 1.0, 0.5, 0.0, 0.0)
    assert b",1,18," in emu.epoch(1000.0, truth) and b"M,,*" in emu.epoch(1000.0, truth)  # single, no diff age
    emu.rtcm_in(FRAME, 1000.0)
    assert b",4,18," in emu.epoch(1000.5, truth) and b",0.5,0001*" in emu.epoch(1000.5, truth)
    emu.set_quality(FLOAT)  # sim/control: a limit, not the solution
    assert b",5,18," in emu.epoch(1000.6, truth)
    emu.set_quality(FIXED)
    assert b",4,18," in emu.epoch(1000.7, truth)


@pytest.mark.integration
async def test_caster_down_float_manual_then_fixed_and_engage_again() -> None:
    caster = CasterEmulator([Mountpoint("SIM", 39.9, 116.3)], rate_hz=10.0)
    await caster.start()
    cfg = default_vehicle_config("chain")
    cfg = replace_section(cfg, ntrip=replace_section(cfg.ntrip, caster=f"127.0.0.1:{caster.port}", mountpoint="SIM",
                                                     stall_timeout_s=1.0, backoff_initial_s=0.2,
                                                     failures_before_slow=20))
    bus, stop, keys = FakeBus(), asyncio.Event(), KeySpace("chain")
    frame = LocalFrame(39.9, 116.3, 50.0)
    emu = GnssEmulator(GnssEmulatorParams(), frame, np.random.default_rng(4))
    max_age = 1.0
    emu.model_corrections(CorrectionsParams(max_age_s=max_age, float_age_s=20.0, convergence_s=1.0))
    params = SupervisorParams.from_config(cfg)
    sup = Supervisor(params, time.monotonic())
    for name in params.required_services:
        sup.on_liveliness(name, True, time.monotonic())
    core, decoder, assembler = GnssCore(GnssParams(origin_lat_deg=39.9, origin_lon_deg=116.3)), NmeaDecoder(), \
        EpochAssembler()
    forwarder = RtcmForwarder()
    seen: list[tuple[float, int, Mode]] = []  # (time, fix quality, mode)

    async def rtcm_to_receiver() -> None:
        inbox = bus.subscribe(keys.key(Signal.GNSS_RTCM), maxsize=64)
        async for sample in inbox:
            emu.rtcm_in(forwarder.to_write(m.decode(sample.payload, m.RtcmFrames), 0), time.monotonic())

    async def corrections_to_supervisor() -> None:
        inbox = bus.subscribe(keys.key(Signal.GNSS_CORRECTIONS), maxsize=64)
        async for sample in inbox:
            sup.on_corrections(m.decode(sample.payload, m.GnssCorrections), time.monotonic())

    async def receiver() -> None:
        t = time.monotonic()
        while True:
            t += 0.1
            await asyncio.sleep(max(0.0, t - time.monotonic()))
            now = time.monotonic()
            for msg in decoder.feed(emu.epoch(now, TrueAntenna(0.0, 0.0, 1.0, 0.5, 0.0, 0.0))):
                for epoch in assembler.feed(msg, now):
                    fix, _ = core.convert(epoch)
                    if fix is not None:
                        sup.on_fix(fix, now)
                        seen.append((now, fix.quality, sup.mode))
            for epoch in assembler.poll(now + 1.0):  # the burst is over: close it now
                fix, _ = core.convert(epoch)
                if fix is not None:
                    sup.on_fix(fix, now)
                    seen.append((now, fix.quality, sup.mode))

    async def healthy_streams() -> None:
        counter = 0
        while True:
            await asyncio.sleep(0.02)
            now = time.monotonic()
            counter = (counter + 1) % 16
            sup.on_heading(m.GnssHeading(stamp=now, heading_deg=0.0, quality=4), now)
            sup.on_attitude(m.CompassAttitude(stamp=now, heading_deg=0.0), now)
            sup.on_nav_state(m.NavState(stamp=now, xte_m=0.0, heading_error_deg=0.0, segment=0, progress=0.1,
                                        done=False, ready=True), now)
            sup.on_steer_request(now)
            sup.on_steer_status(m.SteerStatus(stamp=now, mode=sup.mode, torque_mv=0.0, counter=counter,
                                              link_ok=True), now)

    async def until(cond, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, "timed out"
            await asyncio.sleep(0.02)
        return time.monotonic()

    def quality() -> int | None:
        return seen[-1][1] if seen else None

    marks: dict[str, float] = {}

    async def script() -> None:
        try:
            await until(lambda: quality() == FIXED, 10.0)
            reply = sup.request(Mode.AUTO, time.monotonic(), "test").reply
            assert reply.accepted, reply.reason
            marks["down"] = time.monotonic()
            await caster.set_mode("down")
            marks["float"] = await until(lambda: quality() == FLOAT, 5.0)
            marks["manual"] = await until(lambda: sup.mode is Mode.MANUAL, 5.0)
            assert "GNSS_FLOAT_GRACE_EXCEEDED" in sup._reason or "GNSS" in sup._reason
            await caster.set_mode("up")
            marks["up"] = time.monotonic()
            marks["fixed"] = await until(lambda: quality() == FIXED, 15.0)
            reply = sup.request(Mode.AUTO, time.monotonic(), "test").reply
            assert reply.accepted, reply.reason
            marks["engaged"] = time.monotonic()
        finally:
            stop.set()

    tasks = [asyncio.ensure_future(c) for c in (rtcm_to_receiver(), corrections_to_supervisor(), receiver(),
                                                healthy_streams())]
    try:
        await asyncio.gather(serve("ntrip", cfg, ntrip_main.main, bus=bus, stop=stop), script())
    finally:
        for t in tasks:
            t.cancel()
        await caster.stop()
    to_float = marks["float"] - marks["down"]
    assert max_age <= to_float <= max_age + 0.5  # float within the configured age (+ an epoch, + reads)
    assert marks["manual"] - marks["float"] <= params.rtk_float_grace_s + 0.3
    print(f"caster down -> float {to_float:.2f} s, -> manual {marks['manual'] - marks['down']:.2f} s; "
          f"caster up -> fixed {marks['fixed'] - marks['up']:.2f} s")
