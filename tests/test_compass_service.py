"""Compass service: corrections, TCM start-up, and end to end through a pty and Zenoh."""

import asyncio
import os
import select
import threading
import time

import numpy as np
import pytest

from rowpilot.protocol import compass_tcm as tcm
from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.nmea import HdgMessage, HdtMessage
from rowpilot.services.compass.core import (AttitudeParams, StartupState, TcmStartup, attitude_from_nmea,
                                   attitude_from_tcm)
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from rowpilot.sim.compass_emulator import TcmEmulator, TcmEmulatorParams
from support.pty_device import PtyDevice


def test_tcm_corrections():
    data = tcm.CompassData(heading_deg=355.0, pitch_deg=1.0, roll_deg=-2.0)
    att = attitude_from_tcm(data, AttitudeParams(mount_offset_deg=2.0, declination_deg=4.5), 10.0)
    assert att.heading_deg == pytest.approx(1.5)  # 355 + 2 + 4.5 wraps to 1.5
    assert (att.pitch_deg, att.roll_deg) == (pytest.approx(1.0), pytest.approx(-2.0))
    assert att.reference == "true" and att.declination_deg == 4.5 and att.mount_offset_deg == 2.0


def test_nmea_corrections():
    p = AttitudeParams(mount_offset_deg=-1.0, declination_deg=3.0)
    hdt = attitude_from_nmea(HdtMessage("HE", 10.0), p, 1.0)
    assert hdt.heading_deg == pytest.approx(9.0) and hdt.declination_deg == 0.0 and hdt.pitch_deg is None
    own_var = attitude_from_nmea(HdgMessage("HC", 100.0, 0.0, -5.0), p, 1.0)
    assert own_var.heading_deg == pytest.approx(94.0) and own_var.declination_deg == -5.0
    cfg_var = attitude_from_nmea(HdgMessage("HC", 100.0, None, None), p, 1.0)
    assert cfg_var.heading_deg == pytest.approx(102.0) and cfg_var.declination_deg == 3.0


def _run_startup(emulator: TcmEmulator, startup: TcmStartup, t0: float):
    framer = tcm.TcmFramer()
    to_device = startup.start(t0)
    now = t0
    att = (90.0, 0.0, 0.0)
    for _ in range(50):
        replies = b"".join(emulator.receive(b, now, att) for b in to_device)
        to_device = []
        for frame in framer.feed(replies):
            to_device += startup.on_frame(frame, now)
        now += 0.01
        to_device += startup.poll(now)
        data = emulator.poll(now, att)
        for frame in framer.feed(data):
            startup.on_frame(frame, now)
        if startup.data_seen():
            return now
    return None


def test_startup_configures_the_emulated_tcm():
    emu = TcmEmulator(TcmEmulatorParams(), np.random.default_rng(1))
    startup = TcmStartup()
    assert _run_startup(emu, startup, 100.0) is not None
    assert startup.state is StartupState.STREAMING and emu.streaming
    assert emu.acq.sample_delay_s == pytest.approx(0.05)


def test_startup_flips_acquisition_mode_when_no_data():
    # A unit that reads the mode flag the other way round (docs/compass-tcm.md).
    class Inverted(TcmEmulator):
        def _answer(self, frame, now, attitude):
            if isinstance(frame, tcm.StartContinuousMode):
                self.streaming = self.acq.mode is tcm.AcquisitionMode.POLLED
                self._next_sample = now + self.period_s
                return b""
            return super()._answer(frame, now, attitude)

    emu = Inverted(TcmEmulatorParams(), np.random.default_rng(1))
    startup = TcmStartup()
    t = _run_startup(emu, startup, 0.0)
    assert t is None  # nothing within 0.5 s
    now = 0.5
    framer = tcm.TcmFramer()
    out = []
    for _ in range(400):
        now += 0.01
        out = startup.poll(now) + out
        replies = b"".join(emu.receive(b, now, (0.0, 0.0, 0.0)) for b in out)
        out = []
        for frame in framer.feed(replies + emu.poll(now, (0.0, 0.0, 0.0))):
            out += startup.on_frame(frame, now)
        if startup.data_seen():
            break
    assert startup.data_seen() and startup.restarts == 1
    assert startup.mode_value is tcm.AcquisitionMode.POLLED


class _TcmDeviceThread:
    """The emulated TCM on the master side of a pty, in a thread (the device)."""

    def __init__(self, dev: PtyDevice, attitude=(123.4, 1.0, -2.0)) -> None:
        self.dev = dev
        self.emu = TcmEmulator(TcmEmulatorParams(heading_noise_deg=0.0, pitch_noise_deg=0.0, roll_noise_deg=0.0,
                                                 declination_deg=0.0), np.random.default_rng(0))
        self.attitude = attitude
        self.garbage = False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            master = self.dev.master
            if master < 0:
                time.sleep(0.01)
                continue
            try:
                ready = select.select([master], [], [], 0.005)[0]
                now = time.time()
                if ready:
                    data = os.read(master, 4096)
                    reply = self.emu.receive(data, now, self.attitude)
                    if reply:
                        os.write(master, reply)
                out = self.emu.poll(now, self.attitude)
                if out:
                    os.write(master, (os.urandom(7) if self.garbage else b"") + out)
            except OSError:
                time.sleep(0.01)


@pytest.mark.integration
async def test_compass_service_end_to_end(tmp_path, router_endpoint, processes):
    dev = PtyDevice(tmp_path / "ttyCOMPASS")
    device = _TcmDeviceThread(dev)
    keys = KeySpace("ctest")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    try:
        inbox = bus.subscribe(keys.key(Signal.COMPASS_ATTITUDE), maxsize=64)
        diag = bus.subscribe(keys.diagnostics("compass"), maxsize=8)
        processes.rowpilot("compass", "--vehicle", keys.vehicle, "--port", str(dev.link), "--baud", "38400",
                           "--protocol", "tcm", "--connect", router_endpoint, "--log-level", "WARNING")
        sample = await asyncio.wait_for(inbox.get(), 30)
        att = m.decode(sample.payload, m.CompassAttitude)
        assert att.heading_deg == pytest.approx(123.4, abs=0.051)
        assert att.pitch_deg == pytest.approx(1.0, abs=0.051) and att.roll_deg == pytest.approx(-2.0, abs=0.051)
        assert att.source == "tcm"
        # ~20 Hz: count a second's worth
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 1.0:
            await asyncio.wait_for(inbox.get(), 2)
            n += 1
        assert 15 <= n <= 25, n
        # garbage between frames: frames keep coming, errors counted
        device.garbage = True
        for _ in range(20):
            await asyncio.wait_for(inbox.get(), 2)
        seen_errors = False
        for _ in range(10):
            report = m.decode((await asyncio.wait_for(diag.get(), 5)).payload, m.Diagnostics)
            if report.decode_errors.get("tcm_garbage_bytes", 0) > 0:
                seen_errors = True
                break
        assert seen_errors
        device.garbage = False
        # unplug and replug: the service reconfigures the new device by itself
        dev.unplug()
        await asyncio.sleep(0.3)  # let it notice; not a synchronisation point
        while inbox.get_nowait() is not None:
            pass
        device.emu.streaming = False
        dev.plug()
        sample = await asyncio.wait_for(inbox.get(), 30)
        assert m.decode(sample.payload, m.CompassAttitude).heading_deg == pytest.approx(123.4, abs=0.051)
    finally:
        device.stop.set()
        bus.close()
        dev.close()
