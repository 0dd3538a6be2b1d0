"""``rowpilot bench sensors``: the GNSS path's latency and throughput.

- ``latency_ms``: a real ``rowpilot gnss`` process reads a pseudo-terminal; this
  process writes one emulated RTK epoch at a time and a Zenoh subscriber here
  (another process than the service) stamps the fix's arrival. Latency = arrival
  - the moment the epoch's last sentence (GGA) was written to the pty.
- ``throughput_sentences_per_s``: the parse path the service runs (framer,
  pynmeagps-based decoder, epoch assembler, local frame, msgspec encode) on one
  core, in this process, over a long pre-generated stream.
- ``service_throughput_sentences_per_s``: the same stream pushed through the pty
  into the service, counted as published fixes (x sentences per epoch).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import subprocess
import sys
import time
import tty

import numpy as np

from rowpilot.protocol import messages as m
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.nmea import EpochAssembler, NmeaDecoder
from rowpilot.services.runtime.stats import summary
from rowpilot.services.gnss.core import GnssCore, GnssParams
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohMode, ZenohSettings
from rowpilot.services.runtime.zenoh_session import open_session
from rowpilot.sim.gnss_emulator import GnssEmulator, GnssEmulatorParams, TrueAntenna

KEYS = KeySpace("benchgnss")
ORIGIN = (39.9, 116.3, 50.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--epochs", type=int, default=500, help="latency samples (epochs at 20 Hz)")
    parser.add_argument("--throughput-epochs", type=int, default=8000, help="epochs for the throughput runs")


def _stream(n: int, seed: int = 1) -> tuple[list[bytes], int]:
    emu = GnssEmulator(GnssEmulatorParams(), LocalFrame(*ORIGIN), np.random.default_rng(seed))
    t0 = 1_765_000_000.0
    epochs = [emu.epoch(t0 + i * 0.1, TrueAntenna(i * 0.05, 0.0, 0.0, 0.55, 90.0, 90.0)) for i in range(n)]
    return epochs, epochs[0].count(b"\n")


def parse_throughput(epochs: list[bytes], sentences_per_epoch: int) -> float:
    data = b"".join(epochs)
    decoder, assembler = NmeaDecoder(), EpochAssembler()
    core = GnssCore(GnssParams(*ORIGIN))
    chunk = 4096
    start = time.perf_counter()
    out = 0
    for i in range(0, len(data), chunk):
        now = time.time()
        for msg in decoder.feed(data[i:i + chunk]):
            for epoch in assembler.feed(msg, now):
                fix, heading = core.convert(epoch)
                if fix is not None:
                    m.encode(fix)
                    out += 1
                if heading is not None:
                    m.encode(heading)
    elapsed = time.perf_counter() - start
    return len(epochs) * sentences_per_epoch / elapsed


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def run(args: argparse.Namespace) -> dict:
    epochs, per_epoch = _stream(max(args.throughput_epochs, args.epochs))
    parse_rate = parse_throughput(epochs[: args.throughput_epochs], per_epoch)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(mode=ZenohMode.ROUTER, connect=(), listen=(endpoint,)))
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    bus = await ZenohBus.connect(ZenohSettings(connect=(endpoint,)))
    proc = subprocess.Popen([sys.executable, "-m", "rowpilot", "gnss", "--vehicle", KEYS.vehicle, "--port", path,
                             "--connect", endpoint, "--log-level", "WARNING"], start_new_session=True)
    try:
        # rate_hz=None: the throughput phase floods gnss/fix on purpose (no edge rate limit here)
        fixes = bus.subscribe(KEYS.key(Signal.GNSS_FIX), maxsize=100_000, rate_hz=None)
        emu = GnssEmulator(GnssEmulatorParams(), LocalFrame(*ORIGIN), np.random.default_rng(2))
        t = time.time()
        while True:  # until the service is reading and publishing
            t += 0.1
            os.write(master, emu.epoch(t, TrueAntenna(0.0, 0.0, 0.0, 0.5, 0.0, 0.0)))
            try:
                await asyncio.wait_for(fixes.get(), 0.5)
                break
            except asyncio.TimeoutError:
                continue
        await asyncio.sleep(0.2)
        while fixes.get_nowait() is not None:
            pass
        latencies = []
        for i in range(args.epochs):
            t += 0.1
            data = emu.epoch(t, TrueAntenna(i * 0.05, 0.0, 0.0, 0.55, 90.0, 90.0))
            head, last = data[: data.rindex(b"$")], data[data.rindex(b"$"):]
            os.write(master, head)
            written = time.monotonic()  # the receipt stamp's clock
            os.write(master, last)
            sample = await asyncio.wait_for(fixes.get(), 5.0)
            latencies.append((sample.received - written) * 1000.0)
            await asyncio.sleep(0.05)
        # service throughput: flood the pty
        flood = epochs[: args.throughput_epochs]
        got = 0
        start = time.perf_counter()
        writer = asyncio.get_running_loop().run_in_executor(None, _write_all, master, b"".join(flood))
        while got < len(flood):
            try:
                await asyncio.wait_for(fixes.get(), 5.0)
            except asyncio.TimeoutError:
                break
            got += 1
        elapsed = time.perf_counter() - start
        await writer
        service_rate = got * per_epoch / elapsed
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        bus.close()
        router.close()
        os.close(master)
        os.close(slave)
    return {
        "latency_ms": summary(latencies),
        "throughput_sentences_per_s": round(parse_rate),
        "service_throughput_sentences_per_s": round(service_rate),
        "service_epochs_delivered": got,
        "service_epochs_sent": len(flood),
        "sentences_per_epoch": per_epoch,
    }


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view[:4096])
        view = view[n:]
