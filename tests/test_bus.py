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
