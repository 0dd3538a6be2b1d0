"""``rowpilot bench corrections``: RTCM from the caster to the receiver's port.

Real processes on loopback: a Zenoh router (in this process), ``rowpilot ntrip``
and ``rowpilot gnss`` (its receiver port a pseudo-terminal whose other end this
process reads), and the NTRIP caster emulator (sim/ntrip_caster.py, in this
process, revision 2 unless ``--revision 1``).

- ``latency_ms``: a frame written to the client's socket by the caster -> the
  same bytes read from the receiver's port (the caster's 1005 repeats, so only
  MSM frames, each unique, are timed). One clock (this process's monotonic).
- ``reconnect_s``: the caster killed (port closed, streams cut) and back after
  ``--down-s``: from the caster back up to the first frame on the receiver's
  port (``outage_s``: from the kill). ``rowpilot ntrip`` runs with its defaults:
  1 s first retry, doubling, never under 10 s once 3 attempts in a row failed,
  and a connection counts as good after 30 s, so restarts close together
  back off as a public caster wants them to.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import subprocess
import sys
import time

from rowpilot.protocol.rtcm import RtcmFramer, message_number
from rowpilot.services.runtime.config import ZenohMode, ZenohSettings
from rowpilot.services.runtime.stats import summary
from rowpilot.services.runtime.zenoh_session import open_session
from rowpilot.sim.ntrip_caster import CasterEmulator, Mountpoint
from rowpilot.sim.ptys import PtyPort


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=200, help="latency samples (MSM frames)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="caster epochs per second (2 MSM frames each)")
    parser.add_argument("--restarts", type=int, default=3, help="caster restarts")
    parser.add_argument("--down-s", type=float, default=0.5, help="how long the caster stays down")
    parser.add_argument("--revision", type=int, choices=(1, 2), default=2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rowpilot", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


async def run(args: argparse.Namespace) -> dict:
    if args.samples < 1 or args.restarts < 0 or not 0.1 <= args.rate_hz <= 50 or args.down_s < 0:
        raise SystemExit("bench corrections: --samples >= 1, --restarts >= 0, --rate-hz 0.1..50, --down-s >= 0")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(mode=ZenohMode.ROUTER, connect=(), listen=(endpoint,)))
    caster = CasterEmulator([Mountpoint("BENCH", 39.9, 116.3)], rate_hz=args.rate_hz)
    caster.record_sent = True
    port = await caster.start()
    pty = PtyPort("gnss", "nmea")
    loop = asyncio.get_running_loop()
    framer = RtcmFramer()
    arrivals: list[tuple[float, bytes]] = []
    got = asyncio.Event()

    def on_data(data: bytes) -> None:
        now = time.monotonic()
        for frame in framer.feed(data):
            arrivals.append((now, frame))
            got.set()

    pty.start_reading(loop, on_data)
    procs = [
        _spawn("gnss", "--vehicle", "bench", "--port", pty.slave_path, "--connect", endpoint, "--log-level", "ERROR"),
        _spawn("ntrip", "--vehicle", "bench", "--caster", f"127.0.0.1:{port}", "--mountpoint", "BENCH",
               "--revision", str(args.revision), "--connect", endpoint, "--log-level", "ERROR"),
    ]
    try:
        await _latency(caster, arrivals, got, 20)  # warm-up: processes connecting, first Zenoh samples
        latency = await _latency(caster, arrivals, got, args.samples)
        restarts = [await _restart(caster, arrivals, got, args.down_s) for _ in range(args.restarts)]
    finally:
        for proc in procs:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        await caster.stop()
        pty.close(loop)
        router.close()
    return {
        "revision": args.revision,
        "caster_rate_hz": args.rate_hz,
        "latency_ms": summary(latency),
        "frames_checked": len(arrivals),
        "bad_frames_at_receiver": framer.stats.bad_crc,
        "reconnect_s": summary([r["reconnect_s"] for r in restarts]) if restarts else {},
        "restarts": restarts,
    }


async def _latency(caster: CasterEmulator, arrivals: list, got: asyncio.Event, n: int) -> list[float]:
    out: list[float] = []
    seen = len(arrivals)
    deadline = time.monotonic() + 60 + n / 10
    while len(out) < n:
        if time.monotonic() > deadline:
            raise SystemExit(f"bench corrections: only {len(out)} of {n} frames reached the receiver's port")
        got.clear()
        try:
            await asyncio.wait_for(got.wait(), 1.0)
        except asyncio.TimeoutError:
            continue
        for at, frame in arrivals[seen:]:
            sent = caster.sent_at.get(frame)
            if sent is not None and message_number(frame) != 1005:
                out.append((at - sent) * 1000.0)
        seen = len(arrivals)
    return out[:n]


async def _restart(caster: CasterEmulator, arrivals: list, got: asyncio.Event, down_s: float) -> dict:
    down_at = time.monotonic()
    await caster.set_mode("down")
    await asyncio.sleep(down_s)
    await caster.set_mode("up")
    up_at = time.monotonic()
    count = len(arrivals)
    deadline = up_at + 120.0
    while len(arrivals) == count or arrivals[-1][0] < up_at:
        if time.monotonic() > deadline:
            raise SystemExit("bench corrections: no frame 120 s after the caster came back")
        got.clear()
        try:
            await asyncio.wait_for(got.wait(), 1.0)
        except asyncio.TimeoutError:
            pass
    first = next(at for at, _ in arrivals[count:] if at >= up_at)
    await asyncio.sleep(0.5)  # let the stream settle before the next kill
    return {"reconnect_s": round(first - up_at, 3), "outage_s": round(first - down_at, 3)}
