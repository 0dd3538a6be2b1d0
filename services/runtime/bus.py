"""The Zenoh-to-asyncio bridge, and an in-process fake with the same interface.

Zenoh delivers samples on its own threads. Its callbacks here do exactly one
thing: stamp the receipt time and hand the sample to the event loop with
``loop.call_soon_threadsafe`` into a bounded :class:`Inbox`. They never block and
never call Zenoh (docs/design.md, Zenoh facts). Queries are answered from the loop.

Services depend on :class:`Bus` only, so unit tests run them on
:class:`FakeBus` (no network) and integration tests on :class:`ZenohBus`.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import enum
import logging
from dataclasses import dataclass
from typing import Any, Callable, Generic, TypeVar

import msgspec

from rowpilot.protocol import messages
from rowpilot.protocol.keys import keyexpr_intersects
from rowpilot.services.runtime.clock import WALL_CLOCK_MIN_S, monotonic, to_wall
from rowpilot.services.runtime.config import ZenohSettings
from rowpilot.services.runtime.errors import TransportError

log = logging.getLogger(__name__)

T = TypeVar("T")


# Inbox size for the streams a control service judges. Drop-oldest keeps the
# newest, but a burst of malformed samples (tests/test_fault_injection.py) must
# not push a valid sample out before the consumer has run: the inbox holds a
# burst's worth; the consumer decodes (and counts) garbage in microseconds.
INPUT_INBOX = 256


class Overflow(enum.Enum):
    """What a full inbox does with one more item."""

    # Sensor streams: the newest sample is the one that matters; drop the oldest.
    DROP_OLDEST = "drop_oldest"
    # Requests and events: keep what is queued, refuse the newcomer.
    DROP_NEWEST = "drop_newest"


@dataclass(frozen=True)
class Sample:
    key: str
    payload: bytes
    received: float  # time.monotonic() at the callback (receipt stamp; runtime/clock.py)
    timestamp: float | None = None  # Zenoh HLC time of the sample, UNIX seconds
    deleted: bool = False


@dataclass(frozen=True)
class LivelinessChange:
    key: str
    alive: bool
    received: float


class Inbox(Generic[T]):
    """Bounded queue filled from the loop thread (via ``call_soon_threadsafe``).

    Counts what it drops. Iterate with ``async for`` or ``await inbox.get()``.
    """

    def __init__(self, maxsize: int, overflow: Overflow, name: str = "") -> None:
        if maxsize < 1:
            raise ValueError("inbox maxsize must be >= 1")
        self.name = name
        self.maxsize = maxsize
        self.overflow = overflow
        self.dropped = 0
        self.received = 0
        self._items: collections.deque[T] = collections.deque()
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False

    def push(self, item: T) -> None:
        """Loop thread only."""
        if self._closed:
            return
        self.received += 1
        if len(self._items) >= self.maxsize:
            self.dropped += 1
            if self.overflow is Overflow.DROP_NEWEST:
                return
            self._items.popleft()
        self._items.append(item)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def close(self) -> None:
        self._closed = True
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def get_nowait(self) -> T | None:
        return self._items.popleft() if self._items else None

    def __len__(self) -> int:
        return len(self._items)

    async def get(self) -> T:
        while not self._items:
            if self._closed:
                raise EOFError(f"inbox {self.name!r} closed")
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._items.popleft()

    def __aiter__(self) -> "Inbox[T]":
        return self

    async def __anext__(self) -> T:
        try:
            return await self.get()
        except EOFError:
            raise StopAsyncIteration from None


class Request:
    """A query received on a queryable, answered from the loop."""

    def __init__(self, key: str, payload: bytes, responder: Callable[[str, bytes], None],
                 finisher: Callable[[], None]) -> None:
        self.key = key
        self.payload = payload
        self._responder = responder
        self._finisher = finisher
        self.answered = False

    def reply(self, payload: bytes) -> None:
        if self.answered:
            raise RuntimeError("request already answered")
        self.answered = True
        try:
            self._responder(self.key, payload)
        finally:
            self._finisher()


class Token(abc.ABC):
    @abc.abstractmethod
    def undeclare(self) -> None: ...


def on_the_wire(msg: msgspec.Struct) -> msgspec.Struct:
    """``msg`` with its time fields on the wall clock (runtime/clock.py): inside a
    process ``stamp`` and ``grant_until`` are monotonic, on the wire UNIX seconds."""
    stamp = getattr(msg, "stamp", None)
    changes: dict[str, float] = {}
    if stamp is not None and stamp < WALL_CLOCK_MIN_S:
        changes["stamp"] = to_wall(stamp)
    until = getattr(msg, "grant_until", None)
    if until is not None and until < WALL_CLOCK_MIN_S:
        changes["grant_until"] = to_wall(until)
    return msgspec.structs.replace(msg, **changes) if changes else msg


class Publisher(abc.ABC):
    @abc.abstractmethod
    def put(self, payload: bytes) -> None: ...

    def send(self, msg: msgspec.Struct) -> None:
        self.put(messages.encode(on_the_wire(msg)))

    @abc.abstractmethod
    def undeclare(self) -> None: ...


class Bus(abc.ABC):
    """What a service sees of Zenoh."""

    @abc.abstractmethod
    def publisher(self, key: str, *, block: bool = False) -> Publisher:
        """``block``: wait for a congested link instead of dropping (bulk replays;
        live streams keep the default: the newest sample matters, not a backlog)."""

    @abc.abstractmethod
    def subscribe(self, keyexpr: str, *, maxsize: int = 16,
                  overflow: Overflow = Overflow.DROP_OLDEST) -> Inbox[Sample]: ...

    @abc.abstractmethod
    def liveliness_token(self, key: str) -> Token: ...

    @abc.abstractmethod
    def subscribe_liveliness(self, keyexpr: str, *, maxsize: int = 64) -> Inbox[LivelinessChange]: ...

    @abc.abstractmethod
    def queryable(self, key: str, *, maxsize: int = 16) -> Inbox[Request]: ...

    @abc.abstractmethod
    async def query(self, key: str, payload: bytes, timeout_s: float = 2.0) -> list[bytes]: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def put(self, key: str, msg: msgspec.Struct) -> None:
        """One-off publication (prefer a :meth:`publisher` on hot paths)."""
        pub = self.publisher(key)
        try:
            pub.send(msg)
        finally:
            pub.undeclare()


# -- Zenoh implementation --------------------------------------------------------------


def _hlc_seconds(ts: Any) -> float | None:
    if ts is None:
        return None
    try:
        return ts.get_time().timestamp()
    except (AttributeError, ValueError, OSError):
        return None


class _ZenohToken(Token):
    def __init__(self, token: Any) -> None:
        self._token = token

    def undeclare(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None


class _ZenohPublisher(Publisher):
    def __init__(self, pub: Any) -> None:
        self._pub = pub

    def put(self, payload: bytes) -> None:
        import zenoh

        try:
            self._pub.put(payload)
        except zenoh.ZError as err:
            raise TransportError(f"put failed: {err}") from err

    def undeclare(self) -> None:
        if self._pub is not None:
            self._pub.undeclare()
            self._pub = None


class ZenohBus(Bus):
    """A :class:`Bus` over one open Zenoh session, bound to the running loop."""

    def __init__(self, session: Any, loop: asyncio.AbstractEventLoop) -> None:
        self._session = session
        self._loop = loop
        self._declared: list[Any] = []

    @classmethod
    async def connect(cls, settings: ZenohSettings, *, retry_max_s: float = 5.0) -> "ZenohBus":
        """Open the session; a client retries (with backoff) until its router answers."""
        from rowpilot.services.runtime.zenoh_session import open_session

        loop = asyncio.get_running_loop()
        delay = 0.2
        warned = False
        while True:
            try:
                session = open_session(settings)
                if warned:
                    log.info("connected to Zenoh router %s", ", ".join(settings.connect) or "(from the Zenoh config)")
                return cls(session, loop)
            except TransportError as err:
                if settings.mode.value != "client":
                    raise
                if not warned:
                    log.warning("%s; retrying until the router answers", err)
                    warned = True
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, retry_max_s)

    def _hand_over(self, inbox: Inbox[Any], item: Any) -> None:
        # Runs on a Zenoh thread. Nothing here may block or touch Zenoh.
        try:
            self._loop.call_soon_threadsafe(inbox.push, item)
        except RuntimeError:
            pass  # loop closed during shutdown: the sample has nowhere to go

    def publisher(self, key: str, *, block: bool = False) -> Publisher:
        import zenoh

        # express: no batching delay; every rowpilot stream is small and latency-bound.
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        return _ZenohPublisher(self._session.declare_publisher(key, express=True, congestion_control=congestion))

    def subscribe(self, keyexpr: str, *, maxsize: int = 16,
                  overflow: Overflow = Overflow.DROP_OLDEST) -> Inbox[Sample]:
        import zenoh

        inbox: Inbox[Sample] = Inbox(maxsize, overflow, keyexpr)

        def on_sample(s: Any) -> None:
            item = Sample(str(s.key_expr), s.payload.to_bytes(), monotonic(),
                          _hlc_seconds(s.timestamp), s.kind == zenoh.SampleKind.DELETE)
            self._hand_over(inbox, item)

        self._declared.append(self._session.declare_subscriber(keyexpr, on_sample))
        return inbox

    def liveliness_token(self, key: str) -> Token:
        return _ZenohToken(self._session.liveliness().declare_token(key))

    def subscribe_liveliness(self, keyexpr: str, *, maxsize: int = 64) -> Inbox[LivelinessChange]:
        import zenoh

        inbox: Inbox[LivelinessChange] = Inbox(maxsize, Overflow.DROP_NEWEST, keyexpr)

        def on_change(s: Any) -> None:
            self._hand_over(inbox, LivelinessChange(str(s.key_expr), s.kind == zenoh.SampleKind.PUT, monotonic()))

        self._declared.append(self._session.liveliness().declare_subscriber(keyexpr, on_change, history=True))
        return inbox

    def queryable(self, key: str, *, maxsize: int = 16) -> Inbox[Request]:
        inbox: Inbox[Request] = Inbox(maxsize, Overflow.DROP_NEWEST, key)

        def on_query(q: Any) -> None:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            req = Request(str(q.key_expr), payload, lambda k, p, q=q: q.reply(k, p), q.drop)
            self._hand_over(inbox, req)

        self._declared.append(self._session.declare_queryable(key, on_query))
        return inbox

    async def query(self, key: str, payload: bytes, timeout_s: float = 2.0) -> list[bytes]:
        import zenoh

        replies: list[bytes] = []
        done = self._loop.create_future()

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                self._loop.call_soon_threadsafe(replies.append, data)

        def on_done() -> None:
            self._loop.call_soon_threadsafe(lambda: done.done() or done.set_result(None))

        try:
            self._session.get(key, zenoh.handlers.Callback(on_reply, on_done), payload=payload,
                              timeout=timeout_s)
        except zenoh.ZError as err:
            raise TransportError(f"query {key} failed: {err}") from err
        await asyncio.wait_for(done, timeout_s + 1.0)
        return replies

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - shutting down; nothing to recover
                log.debug("undeclare failed during close", exc_info=True)
        self._declared.clear()
        self._session.close()


# -- in-process fake -------------------------------------------------------------------


@dataclass
class _FakeSub:
    keyexpr: str
    inbox: Inbox[Any]


class _FakeToken(Token):
    def __init__(self, bus: "FakeBus", key: str) -> None:
        self._bus = bus
        self.key = key
        self._alive = True

    def undeclare(self) -> None:
        if self._alive:
            self._alive = False
            self._bus._set_alive(self.key, False)


class _FakePublisher(Publisher):
    def __init__(self, bus: "FakeBus", key: str) -> None:
        self._bus = bus
        self._key = key

    def put(self, payload: bytes) -> None:
        self._bus.deliver(self._key, payload)

    def undeclare(self) -> None:
        pass


class FakeBus(Bus):
    """Same interface as :class:`ZenohBus`, delivering in-process on the loop.

    Several services may share one FakeBus in a test. Delivery goes through
    ``loop.call_soon`` so, as with Zenoh, a publisher never runs a subscriber's
    code synchronously.
    """

    def __init__(self, clock: Callable[[], float] = monotonic) -> None:
        self._clock = clock
        self._subs: list[_FakeSub] = []
        self._live_subs: list[_FakeSub] = []
        self._alive: dict[str, int] = {}
        self._queryables: list[_FakeSub] = []
        self.published: list[tuple[str, bytes]] = []

    def deliver(self, key: str, payload: bytes) -> None:
        self.published.append((key, payload))
        now = self._clock()
        loop = asyncio.get_running_loop()
        for sub in self._subs:
            if keyexpr_intersects(sub.keyexpr, key):
                loop.call_soon(sub.inbox.push, Sample(key, payload, now, now))

    def _set_alive(self, key: str, alive: bool) -> None:
        count = self._alive.get(key, 0) + (1 if alive else -1)
        self._alive[key] = max(count, 0)
        if (alive and count == 1) or (not alive and count == 0):
            loop = asyncio.get_running_loop()
            for sub in self._live_subs:
                if keyexpr_intersects(sub.keyexpr, key):
                    loop.call_soon(sub.inbox.push, LivelinessChange(key, alive, self._clock()))

    def publisher(self, key: str, *, block: bool = False) -> Publisher:
        return _FakePublisher(self, key)  # in-process delivery never drops

    def subscribe(self, keyexpr: str, *, maxsize: int = 16,
                  overflow: Overflow = Overflow.DROP_OLDEST) -> Inbox[Sample]:
        inbox: Inbox[Sample] = Inbox(maxsize, overflow, keyexpr)
        self._subs.append(_FakeSub(keyexpr, inbox))
        return inbox

    def liveliness_token(self, key: str) -> Token:
        self._set_alive(key, True)
        return _FakeToken(self, key)

    def subscribe_liveliness(self, keyexpr: str, *, maxsize: int = 64) -> Inbox[LivelinessChange]:
        inbox: Inbox[LivelinessChange] = Inbox(maxsize, Overflow.DROP_NEWEST, keyexpr)
        self._live_subs.append(_FakeSub(keyexpr, inbox))
        now = self._clock()
        for key, count in self._alive.items():
            if count > 0 and keyexpr_intersects(keyexpr, key):
                inbox.push(LivelinessChange(key, True, now))  # history, as Zenoh's history=True
        return inbox

    def alive(self, key: str) -> bool:
        return self._alive.get(key, 0) > 0

    def queryable(self, key: str, *, maxsize: int = 16) -> Inbox[Request]:
        inbox: Inbox[Request] = Inbox(maxsize, Overflow.DROP_NEWEST, key)
        self._queryables.append(_FakeSub(key, inbox))
        return inbox

    async def query(self, key: str, payload: bytes, timeout_s: float = 2.0) -> list[bytes]:
        replies: list[bytes] = []
        finished: list[asyncio.Future[None]] = []
        loop = asyncio.get_running_loop()
        for q in self._queryables:
            if keyexpr_intersects(q.keyexpr, key):
                fut: asyncio.Future[None] = loop.create_future()
                finished.append(fut)
                q.inbox.push(Request(key, payload, lambda _k, p: replies.append(p),
                                     lambda fut=fut: fut.done() or fut.set_result(None)))
        if finished:
            await asyncio.wait(finished, timeout=timeout_s)
        return replies

    def close(self) -> None:
        for sub in self._subs + self._live_subs + self._queryables:
            sub.inbox.close()
