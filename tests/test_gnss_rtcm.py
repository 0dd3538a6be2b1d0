"""``rowpilot gnss`` writes gnss/rtcm to the receiver's port: whole, checked
RTCM 3 frames only (RtcmForwarder), end to end through Zenoh and a pty."""

from __future__ import annotations

import asyncio
import time

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.rtcm import RtcmFramer, build_frame
from rowpilot.services.gnss.core import RtcmForwarder
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from support.pty_device import PtyDevice


def frame(number: int, size: int, fill: int = 0) -> bytes:
    return build_frame(bytes((number >> 4, (number & 0x0F) << 4)) + bytes([fill]) * size)


def test_forwarder_writes_only_checked_frames_and_counts_the_rest() -> None:
    good = [frame(1005, 17), frame(1077, 200, 7)]
    bad = good[1][:-1] + b"\x00"
    fw = RtcmForwarder(max_backlog_bytes=1000)
    out = fw.to_write(m.RtcmFrames(stamp=1.0, source="ntrip", seq=1, frames=(good[0], bad, good[1])), 0)
    assert out == good[0] + good[1]
    assert (fw.stats.frames, fw.stats.bad_frames) == (2, 1) and "CRC" in fw.last_error
    # A line still busy with 900 bytes: the 208-byte frame would exceed the backlog.
    assert fw.to_write(m.RtcmFrames(stamp=2.0, source="ntrip", seq=4, frames=(good[1],)), 900) == b""
    assert fw.stats.dropped_backlog == 1 and fw.stats.seq_gaps == 2


@pytest.mark.integration
async def test_gnss_service_writes_gnss_rtcm_to_the_receiver(tmp_path, router_endpoint, processes) -> None:
    dev = PtyDevice(tmp_path / "ttyGNSS")
    keys = KeySpace("rtcmtest")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    try:
        diag = bus.subscribe(keys.diagnostics("gnss"), maxsize=8)
        processes.rowpilot("gnss", "--vehicle", keys.vehicle, "--port", str(dev.link), "--connect",
                           router_endpoint, "--log-level", "WARNING")
        await asyncio.wait_for(diag.get(), 20)  # up and subscribed
        pub = bus.publisher(keys.key(Signal.GNSS_RTCM))
        frames = [frame(1005, 17), frame(1074, 120, 3), frame(1084, 90, 9), frame(1230, 6)]
        framer, got, seq = RtcmFramer(), [], 0
        deadline = time.monotonic() + 20
        while len(got) < 8 and time.monotonic() < deadline:
            seq += 1
            broken = frames[1][:10] + b"\xff" + frames[1][11:]
            pub.send(m.RtcmFrames(stamp=time.time(), source="test", seq=seq, frames=(frames[0], broken, frames[1])))
            await asyncio.sleep(0.1)
            got += framer.feed(dev.read_available())
        assert got[:2] == [frames[0], frames[1]] and set(got) == {frames[0], frames[1]}
        assert framer.stats.bad_crc == 0 and framer.stats.garbage_bytes == 0  # nothing broken reached the port
    finally:
        bus.close()
        dev.close()


@pytest.mark.integration
async def test_rtcm_serial_to_the_receiver_through_gnss(tmp_path, router_endpoint, processes) -> None:
    """A radio modem (a pty here) -> rowpilot rtcm-serial -> gnss/rtcm ->
    rowpilot gnss -> the rover's port: the same frames, garbage between them
    dropped; gnss/corrections says serial and streaming."""
    radio, rover = PtyDevice(tmp_path / "ttyRADIO"), PtyDevice(tmp_path / "ttyGNSS")
    keys = KeySpace("rtcmserial")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    try:
        diag = bus.subscribe(keys.diagnostics("gnss"), maxsize=8)
        reports = bus.subscribe(keys.key(Signal.GNSS_CORRECTIONS), maxsize=64)
        processes.rowpilot("gnss", "--vehicle", keys.vehicle, "--port", str(rover.link), "--connect",
                           router_endpoint, "--log-level", "WARNING")
        processes.rowpilot("rtcm-serial", "--vehicle", keys.vehicle, "--port", str(radio.link), "--baud", "57600",
                           "--connect", router_endpoint, "--log-level", "WARNING")
        await asyncio.wait_for(diag.get(), 20)
        sent = [frame(1005, 17), frame(1074, 100, 1), frame(1124, 80, 2)]
        framer, got = RtcmFramer(), []
        deadline = time.monotonic() + 20
        while len(got) < 6 and time.monotonic() < deadline:
            radio.write(b"\x00noise\xd3\x00" + b"".join(sent))
            await asyncio.sleep(0.2)
            got += framer.feed(rover.read_available())
        assert len(got) >= 6 and set(got) == set(sent) and framer.stats.garbage_bytes == 0
        report = None
        while report is None or report.state != "streaming":
            report = m.decode((await asyncio.wait_for(reports.get(), 10)).payload, m.GnssCorrections)
        assert report.source == "serial" and report.frames >= 3 and report.age_s < 2.0
    finally:
        bus.close()
        radio.close()
        rover.close()


@pytest.mark.integration
async def test_base_station_publishes_its_receivers_rtcm(tmp_path, router_endpoint, processes) -> None:
    """rowpilot gnss --base-station: the base receiver's RTCM among its NMEA goes
    out on gnss/rtcm (source base), its fixes still come out, nothing is
    written back to it."""
    from rowpilot.protocol.nmea import build_sentence

    dev = PtyDevice(tmp_path / "ttyBASE")
    keys = KeySpace("basestation")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    try:
        rtcm = bus.subscribe(keys.key(Signal.GNSS_RTCM), maxsize=256)
        fixes = bus.subscribe(keys.key(Signal.GNSS_FIX), maxsize=256)
        processes.rowpilot("gnss", "--vehicle", keys.vehicle, "--port", str(dev.link), "--base-station",
                           "--connect", router_endpoint, "--log-level", "WARNING")
        sent = [frame(1005, 17), frame(1077, 150, 5)]
        got: list[bytes] = []
        deadline, k = time.monotonic() + 20, 0
        while (len(got) < 4 or fixes.get_nowait() is None) and time.monotonic() < deadline:
            k += 1
            t = f"1200{k % 60:02d}.00"
            dev.write(build_sentence(f"GNRMC,{t},A,3954.00000,N,11618.00000,E,0.0,0.0,131226,,,R,V") + sent[0]
                      + build_sentence(f"GNGGA,{t},3954.00000,N,11618.00000,E,4,12,0.7,50.0,M,0.0,M,1.0,0001")
                      + sent[1])
            await asyncio.sleep(0.2)
            while (s := rtcm.get_nowait()) is not None:
                msg = m.decode(s.payload, m.RtcmFrames)
                assert msg.source == "base"
                got += msg.frames
        assert len(got) >= 4 and set(got) == set(sent)
        assert dev.read_available() == b""  # a base takes no corrections in
    finally:
        bus.close()
        dev.close()
