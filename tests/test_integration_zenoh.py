"""Real Zenoh sessions on loopback: every message type end to end, liveliness on
SIGKILL, clean exit on SIGTERM."""

import asyncio
import signal
import sys
import time
from pathlib import Path

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from support.examples import EXAMPLES

pytestmark = pytest.mark.integration

KEYS = KeySpace("itest")
PROBE = Path(__file__).resolve().parent / "support" / "probe_service.py"


async def _connect(endpoint: str) -> ZenohBus:
    return await ZenohBus.connect(ZenohSettings(connect=(endpoint,)))


async def _wait_for(predicate, timeout_s: float, poll) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError("condition not met in time")
        await poll(remaining)


async def test_every_message_type_crosses_real_zenoh(router_endpoint):
    a = await _connect(router_endpoint)
    b = await _connect(router_endpoint)
    try:
        inbox = b.subscribe(KEYS.everything(), maxsize=64)
        pubs = {s: a.publisher(KEYS.key(s)) for s in EXAMPLES}
        got: dict[Signal, object] = {}
        deadline = time.monotonic() + 10.0
        # Subscriptions propagate through the router asynchronously: publish
        # until everything has been seen once (no sleeps, bounded by a deadline).
        while len(got) < len(EXAMPLES) and time.monotonic() < deadline:
            for signal_, msg in EXAMPLES.items():
                if signal_ not in got:
                    pubs[signal_].send(msg)
            try:
                while True:
                    sample = await asyncio.wait_for(inbox.get(), 0.2)
                    signal_ = next(s for s in Signal if KEYS.key(s) == sample.key)
                    got[signal_] = m.decode_signal(signal_, sample.payload, sample.key)
                    assert sample.timestamp is not None  # HLC timestamping is on
            except asyncio.TimeoutError:
                pass
        assert got == EXAMPLES
    finally:
        a.close()
        b.close()


async def test_engage_style_query_over_zenoh(router_endpoint):
    a = await _connect(router_endpoint)
    b = await _connect(router_endpoint)
    try:
        requests = a.queryable(KEYS.key(Signal.SUPERVISOR_ENGAGE))

        async def answer_all():
            async for req in requests:
                ask = m.decode(req.payload, m.EngageRequest)
                req.reply(m.encode(m.EngageReply(accepted=True, reason="ok", mode=ask.mode)))

        server = asyncio.create_task(answer_all())
        replies: list[bytes] = []
        deadline = time.monotonic() + 10.0
        while not replies and time.monotonic() < deadline:
            replies = await b.query(KEYS.key(Signal.SUPERVISOR_ENGAGE),
                                    m.encode(m.EngageRequest(mode=m.Mode.AUTO)), timeout_s=1.0)
        server.cancel()
        assert [m.decode(r, m.EngageReply) for r in replies] == [
            m.EngageReply(accepted=True, reason="ok", mode=m.Mode.AUTO)]
    finally:
        a.close()
        b.close()


def _probe(processes, endpoint):
    return processes.start([sys.executable, str(PROBE), "--vehicle", KEYS.vehicle, "--connect", endpoint,
                            "--log-level", "WARNING"])


async def _liveliness_timeline(endpoint, processes, stop_signal):
    bus = await _connect(endpoint)
    try:
        changes = bus.subscribe_liveliness(KEYS.health_all())
        diag = bus.subscribe(KEYS.diagnostics("probe"), maxsize=4)
        proc = _probe(processes, endpoint)
        change = await asyncio.wait_for(changes.get(), 20.0)
        assert (change.key, change.alive) == (KEYS.health("probe"), True)
        sample = await asyncio.wait_for(diag.get(), 10.0)
        report = m.decode(sample.payload, m.Diagnostics)
        assert report.service == "probe" and report.uptime_s > 0
        sent = time.monotonic()  # the receipt stamp's clock
        proc.send_signal(stop_signal)
        gone = await asyncio.wait_for(changes.get(), 15.0)
        assert (gone.key, gone.alive) == (KEYS.health("probe"), False)
        return proc, gone.received - sent
    finally:
        bus.close()


async def test_sigkill_removes_liveliness_token(router_endpoint, processes):
    proc, latency_s = await _liveliness_timeline(router_endpoint, processes, signal.SIGKILL)
    # Zenoh sees the TCP link close; docs/design.md measured ~2 ms. Generous bound for CI.
    assert latency_s < 2.0, latency_s
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL


async def test_sigterm_is_a_clean_exit(router_endpoint, processes):
    proc, _latency = await _liveliness_timeline(router_endpoint, processes, signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
