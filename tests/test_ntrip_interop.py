"""NTRIP against an independent implementation, pygnssutils (semuconsulting):
its client against our caster emulator, our client against its server in
NTRIP caster mode, both revisions; and the acceptance chain with real
processes: rowpilot ntrip -> gnss/rtcm -> rowpilot gnss -> the receiver's
port, byte-identical frames, GGA uploaded, from a revision-1-only and a
revision-2-only caster."""

from __future__ import annotations

import asyncio
import queue
import socket
import threading
import time

import pytest
from pygnssutils.gnssntripclient import GNSSNTRIPClient
from pygnssutils.socket_server import ClientHandler, SocketServer

from rowpilot.protocol.keys import KeySpace
from rowpilot.protocol.nmea import build_sentence
from rowpilot.protocol.rtcm import RtcmFramer
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from rowpilot.sim.ntrip_caster import CasterEmulator, Mountpoint
from rowpilot.sim.rtcm_source import BaseStation
from support.pty_device import PtyDevice
from support.ntrip_client import frames_of, run_client


def contiguous_in(got: list[bytes], sent: list[bytes]) -> bool:
    """``got`` is a run of ``sent``, byte for byte (a client joins mid-stream)."""
    if not got:
        return False
    for start in (i for i, f in enumerate(sent) if f == got[0]):
        if sent[start:start + len(got)] == got:
            return True
    return False


@pytest.mark.parametrize("version", ["1.0", "2.0"])
async def test_pygnssutils_client_against_our_caster(version: str) -> None:
    caster = CasterEmulator([Mountpoint("FARM", 39.9, 116.3)], user="farmer", password="pw", rate_hz=10.0)
    caster.record_sent = True
    await caster.start()
    out: queue.Queue = queue.Queue()
    stop = threading.Event()
    client = GNSSNTRIPClient(timeout=5, retries=0)
    got: list[bytes] = []
    try:
        await asyncio.to_thread(client.run, server="127.0.0.1", port=caster.port, mountpoint="FARM", version=version,
                                ntripuser="farmer", ntrippassword="pw", ggainterval=1, ggamode=1, reflat=39.91,
                                reflon=116.31, refalt=50.0, output=out, stopevent=stop)
        deadline = time.monotonic() + 15
        while (len(got) < 12 or not caster.stats.gga) and time.monotonic() < deadline:
            try:
                raw, _parsed = await asyncio.to_thread(out.get, True, 0.5)
            except queue.Empty:
                continue
            if raw[:1] == b"\xd3":  # the client also outputs the GGA it sends
                got.append(raw)
    finally:
        stop.set()
        await caster.stop()
    assert len(got) >= 12 and contiguous_in(got, caster.sent["FARM"])
    assert caster.stats.gga and b"GGA" in caster.stats.gga[0][2]


class _Server:
    """pygnssutils' SocketServer in NTRIP caster mode on loopback, fed frames."""

    def __init__(self, version: str) -> None:
        self.q: queue.Queue = queue.Queue()
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.server = SocketServer(None, 1, 4, self.q, ("127.0.0.1", self.port), ClientHandler,
                                   ntripversion=version, ntripuser="farmer", ntrippassword="pw")
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.sent: list[bytes] = []
        self.stop = threading.Event()
        self.feeder = threading.Thread(target=self._feed, daemon=True)

    def _feed(self) -> None:
        base, t = BaseStation(3, 39.9, 116.3, 50.0), time.time()
        while not self.stop.is_set():
            for frame in base.epoch(t):
                self.sent.append(frame)
                self.q.put(frame)
            t += 0.1
            time.sleep(0.1)

    def __enter__(self) -> _Server:
        self.thread.start()
        self.feeder.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.server.shutdown()
        self.server.server_close()
        self.q.put(None)


@pytest.mark.parametrize("revision, version", [(1, "1.0"), (2, "2.0")])
async def test_our_client_against_pygnssutils_caster(revision: int, version: str) -> None:
    with _Server(version) as server:
        caster = type("Caster", (), {"port": server.port})()
        bus = await run_client(caster, lambda b: len(frames_of(b)) >= 12, mountpoint="pygnssutils",
                               user="farmer", password="pw", revision=revision)
        got = frames_of(bus)
        assert len(got) >= 12 and contiguous_in(got, list(server.sent))


@pytest.mark.integration
async def test_receiver_port_gets_byte_identical_frames_from_rev1_and_rev2_casters(
        tmp_path, router_endpoint, processes) -> None:
    """Acceptance: rowpilot ntrip + rowpilot gnss (real processes) against a
    revision-1-only and a revision-2-only caster: the frames on the receiver's
    port are the caster's, byte for byte, and the caster logged our GGA."""
    dev = PtyDevice(tmp_path / "ttyGNSS")
    keys = KeySpace("interop")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    try:
        diag = bus.subscribe(keys.diagnostics("gnss"), maxsize=8)
        processes.rowpilot("gnss", "--vehicle", keys.vehicle, "--port", str(dev.link), "--connect", router_endpoint,
                           "--log-level", "WARNING")
        await asyncio.wait_for(diag.get(), 20)
        for revision in (1, 2):
            caster = CasterEmulator([Mountpoint("FARM", 39.9, 116.3)], user="u", password="p", rate_hz=5.0,
                                    revisions=(revision,))
            caster.record_sent = True
            await caster.start()
            proc = processes.rowpilot("ntrip", "--vehicle", keys.vehicle, "--caster", f"127.0.0.1:{caster.port}",
                                      "--mountpoint", "FARM", "--user", "u", "--password", "p", "--revision",
                                      str(revision), "--gga-interval", "1", "--connect", router_endpoint,
                                      "--log-level", "WARNING")
            framer, got, k = RtcmFramer(), [], 0
            deadline = time.monotonic() + 25
            while (len(got) < 9 or not caster.stats.gga) and time.monotonic() < deadline:
                k += 1  # the receiver's own epochs, for the fix the GGA upload is made of
                t = f"12{k // 300:02d}{k // 5 % 60:02d}.{k % 5 * 20:02d}"
                dev.write(build_sentence(f"GNRMC,{t},A,3954.00000,N,11618.00000,E,0.5,90.0,131226,,,R,V")
                          + build_sentence(f"GNGGA,{t},3954.00000,N,11618.00000,E,4,12,0.7,50.0,M,0.0,M,1.0,0001"))
                await asyncio.sleep(0.2)
                got += framer.feed(dev.read_available())
            proc.terminate()
            await caster.stop()
            sent = caster.sent["FARM"]
            assert len(got) >= 9 and got == sent[:len(got)], f"revision {revision}"
            assert framer.stats.bad_crc == 0 and framer.stats.garbage_bytes == 0
            assert caster.stats.gga, f"revision {revision}: no GGA uploaded"
            await asyncio.sleep(0.3)
            dev.read_available()
    finally:
        bus.close()
        dev.close()
