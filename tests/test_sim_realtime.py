"""`rowpilot sim` (real time): names its devices, and the real readers work on them."""

import asyncio
import json
import time

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings

pytestmark = pytest.mark.integration
KEYS = KeySpace("simtest")


async def _read_devices(proc, n: int) -> dict[str, dict]:
    devices = {}
    loop = asyncio.get_running_loop()
    while len(devices) < n:
        line = await asyncio.wait_for(loop.run_in_executor(None, proc.stdout.readline), 30)
        assert line, "sim exited before naming its devices"
        doc = json.loads(line)
        devices[doc["device"]] = doc
    return devices


async def test_tracked_sim_devices_and_readers(router_endpoint, processes, tmp_path):
    import subprocess

    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    try:
        fixes = bus.subscribe(KEYS.key(Signal.GNSS_FIX), maxsize=64)
        attitude = bus.subscribe(KEYS.key(Signal.COMPASS_ATTITUDE), maxsize=64)
        truth = bus.subscribe(KEYS.key(Signal.SIM_TRUTH), maxsize=64)
        published = bus.subscribe(KEYS.key(Signal.SIM_DEVICES), maxsize=4)
        sim = processes.rowpilot("sim", "--vehicle", KEYS.vehicle, "--connect", router_endpoint, "--start",
                                 "10,20,90", "--device-dir", str(tmp_path / "dev"), "--log-level", "WARNING",
                                 stdout=subprocess.PIPE, text=True)
        devices = await _read_devices(sim, 3)
        assert {d: devices[d]["protocol"] for d in devices} == {"gnss": "nmea", "compass": "tcm",
                                                                "steering": "rs232"}
        assert (tmp_path / "dev" / "gnss").is_symlink()
        listed = m.decode((await asyncio.wait_for(published.get(), 10)).payload, m.SimDevices)
        assert {d.device for d in listed.devices} == {"gnss", "compass", "steering"}
        processes.rowpilot("gnss", "--vehicle", KEYS.vehicle, "--port", devices["gnss"]["path"],
                           "--connect", router_endpoint, "--log-level", "WARNING")
        processes.rowpilot("compass", "--vehicle", KEYS.vehicle, "--port", devices["compass"]["path"],
                           "--connect", router_endpoint, "--log-level", "WARNING")
        fix = m.decode((await asyncio.wait_for(fixes.get(), 30)).payload, m.GnssFix)
        assert fix.quality == 4
        att = m.decode((await asyncio.wait_for(attitude.get(), 30)).payload, m.CompassAttitude)
        assert abs(((att.heading_deg - 90.0 + 180.0) % 360.0) - 180.0) < 3.0  # 0.3 deg RMS noise
        t = m.decode((await asyncio.wait_for(truth.get(), 10)).payload, m.SimTruth)
        assert t.east_m > 9.9 and abs(t.north_m - 20.0) < 0.2
        # fault injection: GNSS quality change reaches the fix stream
        ctl = bus.publisher(KEYS.key(Signal.SIM_CONTROL))
        deadline = time.monotonic() + 15
        seen_float = False
        while time.monotonic() < deadline and not seen_float:
            ctl.send(m.SimControl(stamp=time.time(), gnss_quality=5))
            sample = await asyncio.wait_for(fixes.get(), 5)
            seen_float = m.decode(sample.payload, m.GnssFix).quality == 5
        assert seen_float
    finally:
        bus.close()


async def test_wheeled_sim_ecu_answers_on_slcan(router_endpoint, processes):
    """The ECU emulator answers 0x005 with 0x006 at 50 Hz over slcan on the pty,
    steers in auto, and enforces its own 200 ms timeout."""
    import subprocess

    import can

    from rowpilot.protocol import steering_can as sc

    sim = processes.rowpilot("sim", "--vehicle", KEYS.vehicle, "--vehicle-kind", "wheeled", "--connect",
                             router_endpoint, "--speed-kmh", "0", "--log-level", "WARNING",
                             stdout=subprocess.PIPE, text=True)
    devices = await _read_devices(sim, 3)
    assert devices["ecu"]["protocol"] == "slcan"
    loop = asyncio.get_running_loop()

    def exercise() -> dict:
        bus = can.Bus(interface="slcan", channel=devices["ecu"]["path"], bitrate=500_000, sleep_after_open=0)
        try:
            statuses = []
            t0 = time.monotonic()
            manual = sc.encode_host_command(sc.HostCommand(sc.EcuMode.MANUAL, 0.0, 255))
            auto = sc.encode_host_command(sc.HostCommand(sc.EcuMode.AUTO, 10.0, 255))
            next_tx = t0
            phase_auto_at = t0 + 0.5
            stop_tx_at = t0 + 2.5
            end = t0 + 3.2
            silence_manual_at = None
            while time.monotonic() < end:
                now = time.monotonic()
                if now >= next_tx and now < stop_tx_at:
                    bus.send(can.Message(arbitration_id=0x005, data=auto if now >= phase_auto_at else manual,
                                         is_extended_id=False))
                    next_tx += 0.02
                msg = bus.recv(timeout=0.005)
                if msg is not None and msg.arbitration_id == 0x006:
                    st = sc.decode_ecu_status(bytes(msg.data))
                    statuses.append((time.monotonic(), st))
                    if now > stop_tx_at and silence_manual_at is None and st.mode is sc.EcuMode.MANUAL:
                        silence_manual_at = time.monotonic() - stop_tx_at
            return {"statuses": statuses, "silence_manual_s": silence_manual_at}
        finally:
            bus.shutdown()

    result = await loop.run_in_executor(None, exercise)
    statuses = result["statuses"]
    span = statuses[-1][0] - statuses[0][0]
    assert 40 <= len(statuses) / span <= 60  # 50 Hz
    in_auto = [st for _t, st in statuses if st.mode is sc.EcuMode.AUTO]
    assert in_auto, "ECU never entered auto"
    assert max(st.wheel_angle_deg for st in in_auto) > 8.0  # steering towards +10 deg at the top rate
    assert result["silence_manual_s"] is not None and result["silence_manual_s"] < 0.3
    last = statuses[-1][1]
    assert last.mode is sc.EcuMode.MANUAL and last.faults & sc.EcuFault.COMMS_TIMEOUT
