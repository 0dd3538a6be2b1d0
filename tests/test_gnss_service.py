"""GNSS service: epoch -> fix conversion, and end to end through a pty and Zenoh
(real receiver captures, emulator streams with quality changes, garbage, replug)."""

import asyncio
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import GgaFixQuality
from rowpilot.protocol.nmea import EpochAssembler, NmeaDecoder
from rowpilot.services.gnss.core import GnssCore, GnssParams
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from rowpilot.sim.gnss_emulator import GnssEmulator, GnssEmulatorParams, TrueAntenna
from support.pty_device import PtyDevice

DATA = Path(__file__).resolve().parent / "data" / "nmea"


def _nmea_deg(text: str, hemi: str) -> float:
    """Degrees from an NMEA ddmm.mmmm field, computed independently of the codec."""
    dot = text.index(".")
    deg = float(text[: dot - 2]) if dot > 2 else 0.0
    value = deg + float(text[dot - 2:]) / 60.0
    return -value if hemi in "SW" else value


def _epochs(data: bytes, t0: float = 1000.0):
    dec, asm = NmeaDecoder(), EpochAssembler()
    out = []
    for msg in dec.feed(data):
        out += asm.feed(msg, t0)
    return out + asm.poll(t0 + 10.0)


def test_real_um981_capture_converts_exactly():
    raw = (DATA / "unicore_um981.log").read_bytes()
    core = GnssCore(GnssParams())
    fixes = [core.convert(e)[0] for e in _epochs(raw)]
    ggas = re.findall(rb"\$GNGGA,([\d.]+),([\d.]+),([NS]),([\d.]+),([EW]),(\d)", raw)
    assert len(fixes) == len(ggas) >= 2
    for fix, (_t, lat, ns, lon, ew, q) in zip(fixes, ggas):
        assert abs(fix.lat_deg - _nmea_deg(lat.decode(), ns.decode())) < 1e-9
        assert abs(fix.lon_deg - _nmea_deg(lon.decode(), ew.decode())) < 1e-9
        assert fix.quality == int(q) == 1
        assert fix.east_m is None  # no configured origin and no RTK fix yet
    assert fixes[0].speed_mps == pytest.approx(0.097 * 1852 / 3600)
    assert fixes[0].course_deg == pytest.approx(125.7)
    assert fixes[0].receiver_time_s == pytest.approx(
        __import__("datetime").datetime(2026, 2, 24, 13, 0, 58, tzinfo=__import__("datetime").timezone.utc).timestamp())


def test_origin_is_first_rtk_fix_when_not_configured():
    frame = LocalFrame(45.0, 7.0, 300.0)
    emu = GnssEmulator(GnssEmulatorParams(noise=False), frame, np.random.default_rng(0))
    core = GnssCore(GnssParams())
    emu.set_quality(GgaFixQuality.RTK_FLOAT)
    f0 = core.convert(_epochs(emu.epoch(1000.0, TrueAntenna(5.0, 5.0, 0.0, 0.0, 0.0, 0.0)))[0])[0]
    assert f0.east_m is None and f0.quality == 5
    emu.set_quality(GgaFixQuality.RTK_FIXED)
    f1 = core.convert(_epochs(emu.epoch(1000.1, TrueAntenna(10.0, 20.0, 0.0, 0.0, 0.0, 0.0)))[0])[0]
    f2 = core.convert(_epochs(emu.epoch(1000.2, TrueAntenna(13.0, 24.0, 0.0, 0.0, 0.0, 0.0)))[0])[0]
    assert core.origin_from_fix
    assert (f1.east_m, f1.north_m) == (pytest.approx(0.0, abs=1e-6), pytest.approx(0.0, abs=1e-6))
    assert math.hypot(f2.east_m, f2.north_m) == pytest.approx(5.0, abs=1e-4)


def test_configured_origin_is_millimetre_accurate_over_2km():
    frame = LocalFrame(39.9, 116.3, 50.0)
    emu = GnssEmulator(GnssEmulatorParams(noise=False), frame, np.random.default_rng(0))
    core = GnssCore(GnssParams(origin_lat_deg=39.9, origin_lon_deg=116.3, origin_alt_m=50.0))
    for east, north in [(2000.0, 0.0), (0.0, -2000.0), (1414.2, 1414.2)]:
        fix, heading = core.convert(_epochs(emu.epoch(2000.0, TrueAntenna(east, north, 1.5, 1.0, 90.0, 91.0)))[0])
        assert fix.east_m == pytest.approx(east, abs=1e-3) and fix.north_m == pytest.approx(north, abs=1e-3)
        assert fix.up_m == pytest.approx(1.5, abs=1e-3)
        assert heading.heading_deg == pytest.approx(91.0) and heading.quality == 4


async def _next_fix(inbox, timeout=20.0):
    sample = await asyncio.wait_for(inbox.get(), timeout)
    return m.decode(sample.payload, m.GnssFix, sample.key)


@pytest.mark.integration
async def test_gnss_service_end_to_end(tmp_path, router_endpoint, processes):
    dev = PtyDevice(tmp_path / "ttyGNSS")
    keys = KeySpace("gtest")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    frame = LocalFrame(39.9, 116.3, 50.0)
    emu = GnssEmulator(GnssEmulatorParams(), frame, np.random.default_rng(3))
    try:
        fixes = bus.subscribe(keys.key(Signal.GNSS_FIX), maxsize=256)
        headings = bus.subscribe(keys.key(Signal.GNSS_HEADING), maxsize=256)
        diag = bus.subscribe(keys.diagnostics("gnss"), maxsize=8)
        # No config file at all: --port/--vehicle/--connect and defaults.
        processes.rowpilot("gnss", "--vehicle", keys.vehicle, "--port", str(dev.link), "--connect", router_endpoint,
                           "--log-level", "WARNING")
        t = time.time()
        # 1. the service is up when it publishes; write until the first fix arrives
        first = None
        while first is None:
            t += 0.1
            dev.write(emu.epoch(t, TrueAntenna(1.0, 2.0, 0.0, 0.5, 0.0, 0.0)))
            try:
                first = await _next_fix(fixes, 0.3)
            except asyncio.TimeoutError:
                pass
        # 2. exact lat/lon and quality for fixed and float epochs
        for quality in (GgaFixQuality.RTK_FIXED, GgaFixQuality.RTK_FLOAT, GgaFixQuality.RTK_FIXED):
            emu.set_quality(quality)
            t += 0.1
            raw = emu.epoch(t, TrueAntenna(3.0, 4.0, 0.0, 0.5, 0.0, 0.0))
            dev.write(raw)
            fix = await _next_fix(fixes)
            lat, ns, lon, ew = re.search(rb"GGA,[\d.]+,([\d.]+),([NS]),([\d.]+),([EW])", raw).groups()
            assert abs(fix.lat_deg - _nmea_deg(lat.decode(), ns.decode())) < 1e-9
            assert abs(fix.lon_deg - _nmea_deg(lon.decode(), ew.decode())) < 1e-9
            assert fix.quality == int(quality)
            assert fix.stamp <= time.time() and fix.utc_tod_s is not None
        # 3. garbage interleaved with valid epochs: every epoch comes out
        emu.set_quality(GgaFixQuality.RTK_FIXED)
        rng = np.random.default_rng(5)
        n = 20
        while fixes.get_nowait() is not None:
            pass
        for i in range(n):
            t += 0.1
            junk = bytes(rng.integers(0, 256, int(rng.integers(1, 80)), dtype=np.uint8))
            dev.write(junk + b"\r\n$GNGGA,bad*00\r\n" + emu.epoch(t, TrueAntenna(float(i), 0.0, 0.0, 0.5, 90.0, 90.0)))
        got = [await _next_fix(fixes) for _ in range(n)]
        assert len({f.utc_tod_s for f in got}) == n
        report = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            report = m.decode((await asyncio.wait_for(diag.get(), 5)).payload, m.Diagnostics)
            if report.decode_errors.get("nmea_bad_checksum", 0) >= n:
                break
        assert report.decode_errors.get("nmea_bad_checksum", 0) >= n
        assert report.decode_errors.get("nmea_garbage_bytes", 0) > 0
        assert headings.get_nowait() is not None  # HDT in RTK epochs -> gnss/heading
        # 4. unplug and replug: resumes without a restart
        dev.unplug()
        report = None
        while report is None or report.status != "device_lost":
            report = m.decode((await asyncio.wait_for(diag.get(), 5)).payload, m.Diagnostics)
        dev.plug()
        fix = None
        deadline = time.monotonic() + 20
        while fix is None and time.monotonic() < deadline:
            t += 0.1
            try:
                dev.write(emu.epoch(t, TrueAntenna(9.0, 9.0, 0.0, 0.5, 0.0, 0.0)))
            except OSError:
                pass
            try:
                fix = await _next_fix(fixes, 0.3)
            except asyncio.TimeoutError:
                pass
        assert fix is not None and fix.quality == 4
    finally:
        bus.close()
        dev.close()
