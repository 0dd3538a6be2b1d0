"""``rowpilot bench runtime``: what the foundation costs on this machine.

- ``hop_latency_ms``: publisher put -> subscriber inbox (through a router, two
  client sessions in this process, 50 Hz), from the sample's receipt stamp.
- ``liveliness_loss_ms``: SIGKILL of a real service process -> its
  ``health/<service>`` token seen gone by a subscriber.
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

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace
from rowpilot.services.runtime.stats import summary
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohMode, ZenohSettings
from rowpilot.services.runtime.zenoh_session import open_session

KEYS = KeySpace("bench")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=500, help="hop latency samples (50 Hz)")
    parser.add_argument("--kills", type=int, default=10, help="SIGKILL repetitions")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def run(args: argparse.Namespace) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(mode=ZenohMode.ROUTER, connect=(), listen=(endpoint,)))
    try:
        a = await ZenohBus.connect(ZenohSettings(connect=(endpoint,)))
        b = await ZenohBus.connect(ZenohSettings(connect=(endpoint,)))
        try:
            hop = await _hop_latency(a, b, args.samples)
            loss = await _liveliness_loss(b, endpoint, args.kills)
        finally:
            a.close()
            b.close()
    finally:
        router.close()
    return {"hop_latency_ms": summary(hop), "liveliness_loss_ms": summary(loss)}


async def _hop_latency(a: ZenohBus, b: ZenohBus, n: int) -> list[float]:
    key = KEYS.prefix + "/bench/hop"
    inbox = b.subscribe(key, maxsize=n + 10)
    pub = a.publisher(key)
    # wait until the route exists
    while True:
        pub.put(m.encode(m.SupervisorMode(stamp=time.monotonic(), mode=m.Mode.MANUAL)))
        try:
            await asyncio.wait_for(inbox.get(), 0.1)
            break
        except asyncio.TimeoutError:
            continue
    out = []
    for _ in range(n):
        # Both ends on this machine's monotonic clock (the receipt stamp's clock).
        sent = time.monotonic()
        pub.put(m.encode(m.SupervisorMode(stamp=sent, mode=m.Mode.MANUAL)))
        sample = await asyncio.wait_for(inbox.get(), 2.0)
        out.append((sample.received - m.decode(sample.payload, m.SupervisorMode).stamp) * 1000.0)
        await asyncio.sleep(0.02)
    return out


async def _liveliness_loss(bus: ZenohBus, endpoint: str, kills: int) -> list[float]:
    changes = bus.subscribe_liveliness(KEYS.health_all())
    probe = os.path.join(os.path.dirname(__file__), "_probe.py")
    out = []
    for _ in range(kills):
        proc = subprocess.Popen([sys.executable, probe, "--vehicle", KEYS.vehicle, "--connect", endpoint,
                                 "--log-level", "WARNING"], start_new_session=True)
        try:
            while True:
                change = await asyncio.wait_for(changes.get(), 30)
                if change.alive:
                    break
            sent = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            while True:
                change = await asyncio.wait_for(changes.get(), 30)
                if not change.alive:
                    out.append((change.received - sent) * 1000.0)
                    break
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
    return out
