"""The asyncio side of the bus: inbox overflow policies and the in-process fake."""

import asyncio

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.runtime.bus import FakeBus, Inbox, Overflow
from support.examples import EXAMPLES

KEYS = KeySpace("t1")


def test_drop_oldest_keeps_newest_and_counts():
    inbox: Inbox[int] = Inbox(3, Overflow.DROP_OLDEST)
    for i in range(10):
        inbox.push(i)
    assert inbox.dropped == 7 and inbox.received == 10
    assert [inbox.get_nowait() for _ in range(3)] == [7, 8, 9]


def test_drop_newest_keeps_queue():
    inbox: Inbox[int] = Inbox(2, Overflow.DROP_NEWEST)
    for i in range(5):
        inbox.push(i)
    assert inbox.dropped == 3
    assert [inbox.get_nowait(), inbox.get_nowait(), inbox.get_nowait()] == [0, 1, None]


def test_inbox_size_must_be_positive():
    with pytest.raises(ValueError):
        Inbox(0, Overflow.DROP_OLDEST)


async def test_inbox_wakes_waiter_and_closes():
    inbox: Inbox[str] = Inbox(4, Overflow.DROP_OLDEST)
    loop = asyncio.get_running_loop()
    loop.call_soon(inbox.push, "a")
    assert await asyncio.wait_for(inbox.get(), 1.0) == "a"
    loop.call_soon(inbox.close)
    got = [x async for x in inbox]
    assert got == []


async def test_fake_bus_pub_sub_every_type():
    bus = FakeBus()
    inbox = bus.subscribe(KEYS.everything(), maxsize=64)
    pubs = {s: bus.publisher(KEYS.key(s)) for s in EXAMPLES}
    for signal, msg in EXAMPLES.items():
        pubs[signal].send(msg)
    got = {}
    for _ in EXAMPLES:
        sample = await asyncio.wait_for(inbox.get(), 1.0)
        signal = next(s for s in Signal if KEYS.key(s) == sample.key)
        got[signal] = m.decode_signal(signal, sample.payload, sample.key)
    assert got == EXAMPLES


async def test_fake_bus_liveliness_history_and_loss():
    bus = FakeBus()
    token = bus.liveliness_token(KEYS.health("gnss"))
    changes = bus.subscribe_liveliness(KEYS.health_all())
    first = await asyncio.wait_for(changes.get(), 1.0)
    assert (first.key, first.alive) == (KEYS.health("gnss"), True)
    token.undeclare()
    gone = await asyncio.wait_for(changes.get(), 1.0)
    assert (gone.key, gone.alive) == (KEYS.health("gnss"), False)


async def test_fake_bus_query_answered_from_loop():
    bus = FakeBus()
    requests = bus.queryable(KEYS.key(Signal.SUPERVISOR_ENGAGE))

    async def answer():
        req = await requests.get()
        ask = m.decode(req.payload, m.EngageRequest)
        req.reply(m.encode(m.EngageReply(accepted=False, reason="no RTK", mode=ask.mode)))

    task = asyncio.create_task(answer())
    replies = await bus.query(KEYS.key(Signal.SUPERVISOR_ENGAGE), m.encode(m.EngageRequest(mode=m.Mode.AUTO)))
    await task
    assert [m.decode(r, m.EngageReply).reason for r in replies] == ["no RTK"]


# -- bounded inputs: the byte budget, fairness, the edge (payload caps, token buckets) ---------------

import threading  # noqa: E402
import time  # noqa: E402

from rowpilot.services.runtime import bus as busmod  # noqa: E402
from rowpilot.services.runtime.bus import (  # noqa: E402
    EDGE_HEADROOM, INBOX_BYTES, MIN_EDGE_RATE_HZ, NOMINAL_RATE_HZ, SIGNED_HEADROOM, Edge, Sample, TokenBucket, ZenohBus,
    edge_limits, edge_rate, inbox_bytes_for)
from rowpilot.services.runtime.config import ZenohSettings  # noqa: E402
from rowpilot.services.runtime.diagnostics import Diagnostics  # noqa: E402


def _sample(n: int, i: int = 0) -> Sample:
    return Sample("k", bytes([i % 256]) * n, 0.0)


def test_byte_budget_drop_oldest_makes_room():
    inbox: Inbox[Sample] = Inbox(100, Overflow.DROP_OLDEST, "k", max_bytes=1000)
    for i in range(5):
        inbox.push(_sample(300, i))
    # 1000 bytes hold three of 300: each push beyond drops the oldest
    assert len(inbox) == 3 and inbox.queued_bytes == 900 and inbox.peak_bytes == 900
    assert inbox.dropped == 2 and inbox.bytes_dropped == 2
    inbox.push(_sample(1000, 9))  # exactly the budget: everything else goes
    assert len(inbox) == 1 and inbox.queued_bytes == 1000 and inbox.dropped == 5
    assert inbox.get_nowait().payload[0] == 9 and inbox.queued_bytes == 0


def test_byte_budget_drop_newest_refuses_and_oversize_never_queues():
    inbox: Inbox[Sample] = Inbox(100, Overflow.DROP_NEWEST, "k", max_bytes=1000)
    for i in range(5):
        inbox.push(_sample(300, i))
    assert [s.payload[0] for s in (inbox.get_nowait() for _ in range(3))] == [0, 1, 2]
    assert inbox.dropped == 2 and inbox.bytes_dropped == 2 and inbox.queued_bytes == 0
    inbox.push(_sample(1001))
    assert len(inbox) == 0 and inbox.dropped == 3 and inbox.bytes_dropped == 3


def test_count_bound_still_holds_with_a_byte_budget():
    inbox: Inbox[Sample] = Inbox(3, Overflow.DROP_OLDEST, "k", max_bytes=10_000)
    for i in range(10):
        inbox.push(_sample(10, i))
    assert len(inbox) == 3 and inbox.dropped == 7 and inbox.bytes_dropped == 0 and inbox.queued_bytes == 30


async def test_queued_bytes_follow_get():
    inbox: Inbox[Sample] = Inbox(10, Overflow.DROP_OLDEST, "k", max_bytes=1000)
    inbox.push(_sample(100))
    inbox.push(_sample(200))
    await inbox.get()
    assert inbox.queued_bytes == 200


def test_default_budgets():
    keys = KeySpace("t1")
    assert inbox_bytes_for(keys.key(Signal.GNSS_FIX)) == INBOX_BYTES == 1024 * 1024
    assert inbox_bytes_for(keys.key(Signal.NAV_PLAN)) == m.payload_limit(m.NavPlan)  # one plan fits
    assert inbox_bytes_for(keys.everything()) == m.payload_limit(m.NavPlan)
    assert FakeBus().subscribe(keys.key(Signal.GNSS_FIX)).max_bytes == INBOX_BYTES


async def test_a_backlog_does_not_starve_other_consumers():
    """A consumer whose inbox is full yields to the loop every FAIR_BATCH items."""
    flooded: Inbox[int] = Inbox(10_000, Overflow.DROP_OLDEST)
    quiet: Inbox[int] = Inbox(4, Overflow.DROP_OLDEST)
    for i in range(5000):
        flooded.push(i)
    order: list[str] = []

    async def drain():
        for _ in range(5000):
            await flooded.get()
            order.append("flood")

    async def other():
        await quiet.get()
        order.append("other")

    task = asyncio.create_task(other())
    asyncio.get_running_loop().call_soon(quiet.push, 1)
    await asyncio.gather(drain(), task)
    assert order.index("other") <= busmod.FAIR_BATCH + 1


def test_token_bucket_burst_then_rate():
    bucket = TokenBucket(100.0, 50.0, now=0.0)
    assert sum(bucket.take(0.0) for _ in range(200)) == 50  # the burst
    assert sum(bucket.take(0.1) for _ in range(200)) == 10  # 0.1 s of 100/s
    assert sum(bucket.take(100.0) for _ in range(200)) == 50  # refill stops at the burst
    assert not bucket.take(99.0)  # a clock going backwards earns nothing
    with pytest.raises(ValueError):
        TokenBucket(0.0, 1.0, 0.0)


def test_edge_rates_follow_the_key_table():
    keys = KeySpace("t1")
    for path, nominal in NOMINAL_RATE_HZ.items():
        key = keys.diagnostics("x") if path == "diag" else f"{keys.prefix}/{path}"
        lim = edge_limits(key)
        assert lim.rate_hz == edge_rate(nominal, SIGNED_HEADROOM.get(path, EDGE_HEADROOM)), path
        assert lim.rate_hz >= max(MIN_EDGE_RATE_HZ, EDGE_HEADROOM * nominal), path
        assert lim.burst == lim.rate_hz  # one second of it
    assert edge_limits(keys.key(Signal.STEER_STATUS)).rate_hz == 250.0
    assert edge_limits(keys.key(Signal.SUPERVISOR_MODE)).rate_hz == 1000.0  # signed: a wider edge
    assert edge_limits(keys.key(Signal.GNSS_FIX)).rate_hz == 100.0
    assert edge_limits(keys.key(Signal.NAV_PLAN)).max_payload == m.payload_limit(m.NavPlan)
    assert edge_limits(keys.key(Signal.GNSS_FIX)).max_payload == m.MAX_PAYLOAD_BYTES
    tool = edge_limits(f"{keys.prefix}/test/bus")  # not in the key table: no rate limit, the default cap
    assert tool.rate_hz is None and tool.max_payload == m.MAX_PAYLOAD_BYTES


@pytest.mark.parametrize("signal", [Signal.STEER_STATUS, Signal.STEER_COMMAND, Signal.SUPERVISOR_MODE,
                                    Signal.COMPASS_ATTITUDE, Signal.GNSS_FIX])
def test_a_legitimate_stream_is_never_dropped(signal):
    """Its nominal rate (50 Hz for the control streams) with jitter, and the
    backlog of a link that stalled for a second arriving at once."""
    import random

    nominal = NOMINAL_RATE_HZ[signal.path]
    key = KeySpace("t1").key(signal)
    edge = Edge(key)
    rnd = random.Random(1)
    t = 0.0
    for i in range(int(60 * nominal)):
        t += (1.0 / nominal) * rnd.uniform(0.5, 1.5)
        if i == int(30 * nominal):
            for _ in range(int(nominal)):  # one second's worth, in one go
                assert edge.admit(key, 300, t)
        assert edge.admit(key, 300, t), (i, t)
    assert edge.flood_dropped == 0


def test_edge_drops_a_flood_on_one_key_only():
    keys = KeySpace("t1")
    edge = Edge(keys.everything(), rate_hz=100.0)  # a wildcard subscription: one bucket per key
    flood, other = keys.key(Signal.GNSS_HEADING), keys.key(Signal.GNSS_FIX)
    admitted = sum(edge.admit(flood, 50, i / 10_000) for i in range(20_000))  # 10k/s for 2 s
    assert admitted == pytest.approx(100 + 200, abs=2)  # the burst, then 100/s
    assert all(edge.admit(other, 50, 2.0 + i / 10) for i in range(20))
    assert edge.flood_dropped == 20_000 - admitted
    assert edge.counters() == {"flood_dropped:gnss/heading": 20_000 - admitted}


def test_edge_oversize_is_checked_first_and_costs_no_token():
    key = KeySpace("t1").key(Signal.GNSS_FIX)
    edge = Edge(key)
    for size in (2 * 1024 * 1024, 10 * 1024 * 1024, m.MAX_PAYLOAD_BYTES + 1):
        assert not edge.admit(key, size, 0.0)
    assert edge.oversize_dropped == 3 and edge.flood_dropped == 0
    assert edge.admit(key, m.MAX_PAYLOAD_BYTES, 0.0)
    assert sum(edge.admit(key, 10, 0.0) for _ in range(200)) == 99  # the whole burst but the one above
    assert edge.counters() == {"oversize_dropped:gnss/fix": 3, "flood_dropped:gnss/fix": 101}


def test_edge_overrides_and_limits():
    key = KeySpace("t1").key(Signal.GNSS_FIX)
    unlimited = Edge(key, rate_hz=None, max_payload=None)
    assert all(unlimited.admit(key, 100 * 1024 * 1024, 0.0) for _ in range(10_000))
    wildcard = Edge(KeySpace("t1").everything())  # a tool's: no rate limit unless asked
    assert all(wildcard.admit(key, 10, 0.0) for _ in range(10_000))
    assert not wildcard.admit(key, m.MAX_PAYLOAD_BYTES + 1, 0.0)
    with pytest.raises(ValueError):
        Edge(key, rate_hz=0.0)


def test_edge_bounds_the_keys_it_tracks():
    edge = Edge("rowpilot/**", rate_hz=100.0)
    for i in range(5 * busmod.EDGE_MAX_KEYS):
        edge.admit(f"rowpilot/t1/x/k{i}", 10, 0.0)
    assert len(edge._keys) == busmod.EDGE_MAX_KEYS
    assert "flood_dropped:(other keys)" in edge.counters()


def test_edge_is_thread_safe():
    key = KeySpace("t1").key(Signal.STEER_STATUS)
    edge = Edge(key, rate_hz=1000.0, burst_s=1.0, clock=lambda: 0.0)
    got: list[int] = []

    def hammer():
        got.append(sum(edge.admit(key, 10) for _ in range(5000)))

    threads = [threading.Thread(target=hammer) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert sum(got) == 1000 and edge.flood_dropped == 19_000


async def test_fake_bus_edge():
    """FakeBus applies the payload caps always, a rate limit only when asked."""
    bus = FakeBus(clock=lambda: 0.0)
    key = KEYS.key(Signal.GNSS_FIX)
    plain = bus.subscribe(key, maxsize=1000)
    limited = bus.subscribe(key, maxsize=1000, rate_hz=100.0)
    pub = bus.publisher(key)
    pub.put(b"x" * (m.MAX_PAYLOAD_BYTES + 1))
    for _ in range(300):
        pub.put(b"{}")
    await asyncio.sleep(0)
    assert len(plain) == 300 and plain.edge.oversize_dropped == 1
    assert len(limited) == 100 and limited.edge.flood_dropped == 200


def test_diagnostics_report_the_edge_and_trim_after_a_burst(monkeypatch):
    class FakeTrim:
        calls = 0

        def __call__(self, now):
            self.calls += 1
            return True

    trim = FakeTrim()
    counters = {"flood_dropped": 0}
    monkeypatch.setattr("rowpilot.services.runtime.diagnostics.edge_counters", lambda: dict(counters))
    diag = Diagnostics("x", 0.0, trim=trim)
    diag.snapshot(1.0)
    assert trim.calls == 0  # nothing dropped: no trim
    counters.update({"flood_dropped": 5, "flood_dropped:gnss/heading": 5})
    snap = diag.snapshot(2.0)
    assert snap.counters["flood_dropped:gnss/heading"] == 5 and trim.calls == 1
    assert snap.counters["memory_trims"] == 1
    diag.snapshot(3.0)
    assert trim.calls == 1  # no new drop since


def test_memory_trim_is_rate_limited():
    from rowpilot.services.runtime.diagnostics import MemoryTrim

    trim = MemoryTrim(min_interval_s=1.0)
    if not trim.available:
        pytest.skip("no malloc_trim (not glibc)")
    assert trim(10.0) and not trim(10.5) and trim(11.0)
    assert trim.trims == 2 and trim.last_ms < 100.0


# -- the edge in the Zenoh callback, on a real session ------------------------------------------------


async def test_zenoh_edge_drops_before_copying_and_counts(router_endpoint):
    """Over a real router: a 10 MB payload is dropped in the callback (never
    copied out of Zenoh), a 10k/s flood on one key is cut at its bucket, and the
    other key's samples all arrive; the process's edge counters show both."""
    keys = KeySpace(f"edge{id(object())}")
    rx = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    tx = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    try:
        copied: list[int] = []
        fixes = rx.subscribe(keys.key(Signal.GNSS_FIX), maxsize=1000)
        flood = rx.subscribe(keys.key(Signal.GNSS_HEADING), maxsize=10_000)
        big_pub = tx.publisher(keys.key(Signal.GNSS_FIX), block=True)
        flood_pub = tx.publisher(keys.key(Signal.GNSS_HEADING), block=True)
        while len(fixes) == 0:  # the route exists
            big_pub.put(b"{}")
            await asyncio.sleep(0.05)
        while fixes.get_nowait() is not None:
            pass
        start = time.monotonic()
        for i in range(3):
            big_pub.put(b"x" * (10 * 1024 * 1024))
        for i in range(5000):
            flood_pub.put(b'{"flood": 1}')
            if i % 250 == 0:
                big_pub.put(b'{"ok": %d}' % i)
        elapsed = time.monotonic() - start
        deadline = time.monotonic() + 5.0
        while (fixes.edge.oversize_dropped < 3 or len(fixes) < 20) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)
        copied = [len(s.payload) for s in (fixes.get_nowait() for _ in range(len(fixes)))]
        assert fixes.edge.oversize_dropped == 3 and max(copied) < 100 and len(copied) == 20
        admitted = len(flood)
        assert admitted <= 100 + 100 * (elapsed + 1.0) + 1, (admitted, elapsed)
        assert flood.edge.flood_dropped == 5000 - admitted
        counters = busmod.edge_counters()
        assert counters["oversize_dropped:gnss/fix"] >= 3
        assert counters["flood_dropped:gnss/heading"] >= 5000 - admitted
    finally:
        rx.close()
        tx.close()
