"""The Zenoh-to-asyncio bridge, and an in-process fake with the same interface.

Zenoh delivers samples on its own threads. Its callbacks here stamp the receipt
time, admit the sample or drop it at the edge (:class:`Edge`: a payload size
cap checked before the payload is copied out of Zenoh, and a token bucket per
key, so a flood on one key costs microseconds per sample and cannot starve the
others), and hand what is admitted to the event loop with
``loop.call_soon_threadsafe`` into an :class:`Inbox` bounded in count and in
bytes. They never block and never call Zenoh (docs/design.md, Zenoh facts).
Queries are answered from the loop.

Services depend on :class:`Bus` only, so unit tests run them on
:class:`FakeBus` (no network) and integration tests on :class:`ZenohBus`.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import enum
import logging
import threading
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Final, Generic, TypeVar

import msgspec

from rowpilot.protocol import messages
from rowpilot.protocol.keys import ROOT, Signal, keyexpr_intersects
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

# Every inbox is bounded in bytes too: by default this much, or one payload of
# the largest size its keys admit (nav/plan), whichever is more. 256 fixes of
# ~400 bytes are 100 KiB; what is beyond a budget is dropped like a full count.
INBOX_BYTES: Final = 1024 * 1024

# A consumer that finds its inbox full returns this many samples in a row, then
# lets the loop run once (the other keys' consumers, the timers, the callbacks).
FAIR_BATCH: Final = 16


class Overflow(enum.Enum):
    """What a full inbox does with one more item."""

    # Sensor streams: the newest sample is the one that matters; drop the oldest.
    DROP_OLDEST = "drop_oldest"
    # Requests and events: keep what is queued, refuse the newcomer.
    DROP_NEWEST = "drop_newest"


# -- admission at the edge ------------------------------------------------------------

# Each key's nominal rate (docs/design.md key table, at the config's defaults);
# the edge admits EDGE_HEADROOM times that, at least MIN_EDGE_RATE_HZ, with a
# bucket of EDGE_BURST_S of it (a link that stalled one second and delivers its
# backlog at once is still admitted). A 50 Hz stream meets its limit at 250/s;
# a 10 Hz receiver configured up to 20 Hz keeps 5x headroom, up to 100 Hz none
# but the bucket's (subscribe(rate_hz=...) is the override).
NOMINAL_RATE_HZ: Final[dict[str, float]] = {
    Signal.GNSS_FIX.path: 10.0,
    Signal.GNSS_HEADING.path: 10.0,
    Signal.GNSS_SKY.path: 10.0,  # once per epoch
    Signal.GNSS_RTCM.path: 10.0,  # corrections as read (1 Hz epochs of a few frames)
    Signal.GNSS_CORRECTIONS.path: 1.0,  # once a second and on every change
    Signal.COMPASS_ATTITUDE.path: 20.0,
    Signal.NAV_STATE.path: 10.0,  # once per fix
    Signal.NAV_STEER_REQUEST.path: 10.0,  # once per fix
    Signal.NAV_EVENTS.path: 1.0,
    Signal.NAV_PLAN.path: 0.2,
    Signal.SUPERVISOR_LINE_SHIFT.path: 1.0,  # an operator's nudges, through the supervisor
    Signal.STEER_COMMAND.path: 50.0,
    Signal.STEER_STATUS.path: 50.0,
    Signal.SUPERVISOR_MODE.path: 50.0,  # mode_rate_hz, and every change
    Signal.SUPERVISOR_ALARM.path: 1.0,
    Signal.SUPERVISOR_ENGAGE.path: 1.0,  # queries: an operator's requests
    Signal.SUPERVISOR_NUDGE.path: 1.0,
    Signal.SUPERVISOR_EVENTS.path: 1.0,
    Signal.SIM_TRUTH.path: 20.0,
    Signal.SIM_DEVICES.path: 1.0,
    Signal.SIM_CONTROL.path: 1.0,
    "diag": 1.0,  # diag/<service>
}
EDGE_HEADROOM: Final = 5.0
# The grant and the command are signed (protocol/grant.py): a forged one costs its
# consumer (a bridge) a decode and an HMAC, some ten microseconds, and a rogue
# flooding either key shares it with the genuine stream, which the edge cannot
# tell apart. A wider edge there keeps the genuine grant coming through a flood
# of some hundreds a second (bench attack: 600/s) instead of dropping it with
# the forgeries; past 1000/s it starts losing grants (manual: the safe side).
SIGNED_HEADROOM: Final[dict[str, float]] = {
    Signal.SUPERVISOR_MODE.path: 20.0,
    Signal.STEER_COMMAND.path: 20.0,
}
MIN_EDGE_RATE_HZ: Final = 100.0
EDGE_BURST_S: Final = 1.0
EDGE_MAX_KEYS: Final = 256  # keys a wildcard subscription accounts separately; the rest share one entry
_PAYLOAD_TYPES: Final[dict[str, type]] = {
    **{s.path: t for s, t in messages.SIGNAL_TYPES.items()},
    "diag": messages.Diagnostics,
}
_LARGEST_PAYLOAD: Final = max([messages.MAX_PAYLOAD_BYTES, *messages.PAYLOAD_LIMITS.values()])


class _Default(enum.Enum):
    KEY_TABLE = "from the key table"


KEY_TABLE: Final = _Default.KEY_TABLE
"""Default of :meth:`Bus.subscribe` limits: each key's own (:func:`edge_limits`)."""


def edge_rate(nominal_hz: float, headroom: float = EDGE_HEADROOM) -> float:
    """The rate the edge admits for a stream of ``nominal_hz``."""
    return max(MIN_EDGE_RATE_HZ, headroom * nominal_hz)


def _key_path(key: str) -> str:
    """``rowpilot/<v>/gnss/fix`` -> ``gnss/fix``, ``rowpilot/<v>/diag/x`` -> ``diag``;
    any other key as it is (a key expression or a tool's key)."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == ROOT:
        return "diag" if parts[2] == "diag" else f"{parts[2]}/{parts[3]}"
    return key


def _stream_name(key: str) -> str:
    """The name a key's counters go under: the part after the vehicle id."""
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 and parts[0] == ROOT else key


@dataclass(frozen=True)
class EdgeLimits:
    """What a subscription admits from one key. ``max_payload``: bytes (None: no
    cap); ``rate_hz`` and ``burst``: the token bucket (``rate_hz`` None: none)."""

    max_payload: int | None
    rate_hz: float | None
    burst: float = 0.0


def edge_limits(key: str) -> EdgeLimits:
    """The key table's limits for a concrete key: its message type's payload cap
    (messages.payload_limit) and :func:`edge_rate` of its nominal rate. A key
    outside the table (a tool's, a benchmark's) gets the default payload cap and
    no rate limit."""
    path = _key_path(key)
    msg_type = _PAYLOAD_TYPES.get(path)
    max_payload = messages.payload_limit(msg_type) if msg_type is not None else messages.MAX_PAYLOAD_BYTES
    nominal = NOMINAL_RATE_HZ.get(path)
    if nominal is None:
        return EdgeLimits(max_payload, None)
    rate = edge_rate(nominal, SIGNED_HEADROOM.get(path, EDGE_HEADROOM))
    return EdgeLimits(max_payload, rate, rate * EDGE_BURST_S)


class TokenBucket:
    """``rate_hz`` tokens a second, at most ``burst`` of them banked; a sample
    takes one. Times are passed in. Not locked: its :class:`Edge` holds the lock."""

    __slots__ = ("rate_hz", "burst", "tokens", "stamp")

    def __init__(self, rate_hz: float, burst: float, now: float) -> None:
        if rate_hz <= 0.0:
            raise ValueError("token bucket rate must be > 0")
        self.rate_hz = rate_hz
        self.burst = max(1.0, burst)
        self.tokens = self.burst
        self.stamp = now

    def take(self, now: float) -> bool:
        elapsed = now - self.stamp
        if elapsed > 0.0:
            self.tokens = min(self.burst, self.tokens + elapsed * self.rate_hz)
            self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class _KeyEdge:
    __slots__ = ("max_payload", "bucket", "flood", "oversize")

    def __init__(self, max_payload: int | None, bucket: TokenBucket | None) -> None:
        self.max_payload = max_payload
        self.bucket = bucket
        self.flood = 0
        self.oversize = 0


class Edge:
    """A subscription's admission control, run in the Zenoh callback before the
    payload is copied: per key, the payload size cap and a token bucket, and
    the counts of what they dropped (``oversize_dropped``, ``flood_dropped``).

    Limits are the key table's (:func:`edge_limits`) unless ``max_payload`` or
    ``rate_hz`` override them for every key of the subscription (``None``: no
    cap, no rate limit). The key table's rate applies to a subscription to one
    key, a consumer of that stream; a wildcard subscription is a tool's (the
    recorder, the monitor: every key, replays at full speed included) and has
    none unless ``rate_hz`` is given, only the payload caps and its inbox's
    bounds. Thread-safe: Zenoh may call from several threads.
    """

    def __init__(self, name: str, *, max_payload: int | None | _Default = KEY_TABLE,
                 rate_hz: float | None | _Default = KEY_TABLE, burst_s: float = EDGE_BURST_S,
                 clock: Callable[[], float] = monotonic) -> None:
        if isinstance(rate_hz, (int, float)) and rate_hz <= 0.0:
            raise ValueError("rate_hz must be > 0 (None: no rate limit)")
        if rate_hz is KEY_TABLE and "*" in name:
            rate_hz = None
        self.name = name
        self.flood_dropped = 0
        self.oversize_dropped = 0
        self._max_payload = max_payload
        self._rate_hz = rate_hz
        self._burst_s = burst_s
        self._clock = clock
        self._lock = threading.Lock()
        self._keys: dict[str, _KeyEdge] = {}
        self._shared: _KeyEdge | None = None

    def limits(self, key: str) -> EdgeLimits:
        table = edge_limits(key)
        max_payload = table.max_payload if self._max_payload is KEY_TABLE else self._max_payload
        if self._rate_hz is KEY_TABLE:
            return EdgeLimits(max_payload, table.rate_hz, table.burst)
        rate = self._rate_hz
        return EdgeLimits(max_payload, rate, 0.0 if rate is None else rate * self._burst_s)

    def _entry(self, key: str, now: float) -> _KeyEdge:
        if len(self._keys) >= EDGE_MAX_KEYS:
            if self._shared is None:
                self._shared = self._new_entry(key, now)
            return self._shared
        entry = self._keys[key] = self._new_entry(key, now)
        return entry

    def _new_entry(self, key: str, now: float) -> _KeyEdge:
        lim = self.limits(key)
        bucket = None if lim.rate_hz is None else TokenBucket(lim.rate_hz, lim.burst, now)
        return _KeyEdge(lim.max_payload, bucket)

    def admit(self, key: str, size: int, now: float | None = None) -> bool:
        """Whether a sample of ``size`` bytes on ``key`` goes on to the inbox."""
        if now is None:
            now = self._clock()
        with self._lock:
            entry = self._keys.get(key)
            if entry is None:
                entry = self._entry(key, now)
            if entry.max_payload is not None and size > entry.max_payload:
                entry.oversize += 1
                self.oversize_dropped += 1
                return False
            if entry.bucket is not None and not entry.bucket.take(now):
                entry.flood += 1
                self.flood_dropped += 1
                return False
            return True

    def counters(self) -> dict[str, int]:
        """Nonzero drop counts per stream: ``{"flood_dropped:gnss/heading": n, ...}``."""
        with self._lock:
            entries = list(self._keys.items())
            if self._shared is not None:
                entries.append(("(other keys)", self._shared))
        out: dict[str, int] = {}
        for key, entry in entries:
            stream = _stream_name(key)
            if entry.flood:
                out[f"flood_dropped:{stream}"] = out.get(f"flood_dropped:{stream}", 0) + entry.flood
            if entry.oversize:
                out[f"oversize_dropped:{stream}"] = out.get(f"oversize_dropped:{stream}", 0) + entry.oversize
        return out


def inbox_bytes_for(keyexpr: str, max_payload: int | None | _Default = KEY_TABLE) -> int:
    """The default byte budget of a subscription to ``keyexpr``: INBOX_BYTES, or
    one payload of the largest size it admits."""
    if max_payload is None:
        return max(INBOX_BYTES, _LARGEST_PAYLOAD)
    if max_payload is KEY_TABLE:
        if "*" in keyexpr:
            return max(INBOX_BYTES, _LARGEST_PAYLOAD)
        max_payload = edge_limits(keyexpr).max_payload or INBOX_BYTES
    return max(INBOX_BYTES, max_payload)


# The edges and inboxes of this process's Zenoh sessions, for its diagnostics
# (one service per process): what the edge dropped is counted where nothing
# else could count it.
_LIVE_EDGES: "weakref.WeakSet[Edge]" = weakref.WeakSet()
_LIVE_INBOXES: "weakref.WeakSet[Inbox[Any]]" = weakref.WeakSet()


def edge_counters() -> dict[str, int]:
    """Drops of this process's Zenoh subscriptions, nonzero only: the totals
    ``flood_dropped``, ``oversize_dropped``, ``inbox_bytes_dropped`` and the same
    per stream (``flood_dropped:gnss/heading``)."""
    out: collections.Counter[str] = collections.Counter()
    for edge in list(_LIVE_EDGES):
        out["flood_dropped"] += edge.flood_dropped
        out["oversize_dropped"] += edge.oversize_dropped
        out.update(edge.counters())
    for inbox in list(_LIVE_INBOXES):
        if inbox.bytes_dropped:
            out["inbox_bytes_dropped"] += inbox.bytes_dropped
            out[f"inbox_bytes_dropped:{_stream_name(inbox.name)}"] += inbox.bytes_dropped
    return {k: v for k, v in out.items() if v}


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


def _payload_size(item: Any) -> int:
    payload = getattr(item, "payload", None)
    return len(payload) if isinstance(payload, (bytes, bytearray, memoryview)) else 0


class Inbox(Generic[T]):
    """Bounded queue filled from the loop thread (via ``call_soon_threadsafe``).

    Bounded in count (``maxsize``) and, for items with a ``payload``, in bytes
    (``max_bytes``, None: count only): a full inbox drops by its ``overflow``
    policy, as many of the oldest as it takes, or the newcomer. An item larger
    than the whole budget is dropped. Counts what it drops (``dropped``; those
    for the byte budget also in ``bytes_dropped``). Iterate with ``async for`` or
    ``await inbox.get()``; a consumer with a backlog yields to the loop every
    FAIR_BATCH items.
    """

    def __init__(self, maxsize: int, overflow: Overflow, name: str = "", *, max_bytes: int | None = None,
                 sizeof: Callable[[Any], int] = _payload_size) -> None:
        if maxsize < 1:
            raise ValueError("inbox maxsize must be >= 1")
        if max_bytes is not None and max_bytes < 1:
            raise ValueError("inbox max_bytes must be >= 1 (None: no byte budget)")
        self.name = name
        self.maxsize = maxsize
        self.max_bytes = max_bytes
        self.overflow = overflow
        self.dropped = 0
        self.bytes_dropped = 0  # of ``dropped``: for the byte budget
        self.received = 0
        self.queued_bytes = 0
        self.peak_bytes = 0
        self.edge: Edge | None = None  # the subscription's admission control (ZenohBus, FakeBus)
        self._sizeof = sizeof
        self._items: collections.deque[tuple[T, int]] = collections.deque()
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self._streak = 0

    def push(self, item: T) -> None:
        """Loop thread only."""
        if self._closed:
            return
        self.received += 1
        size = self._sizeof(item) if self.max_bytes is not None else 0
        if self.max_bytes is not None and size > self.max_bytes:
            self.dropped += 1
            self.bytes_dropped += 1
            return
        while len(self._items) >= self.maxsize or (
                self.max_bytes is not None and self.queued_bytes + size > self.max_bytes):
            self.dropped += 1
            if len(self._items) < self.maxsize:
                self.bytes_dropped += 1
            if self.overflow is Overflow.DROP_NEWEST:
                return
            _old, old_size = self._items.popleft()
            self.queued_bytes -= old_size
        self._items.append((item, size))
        self.queued_bytes += size
        if self.queued_bytes > self.peak_bytes:
            self.peak_bytes = self.queued_bytes
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def close(self) -> None:
        self._closed = True
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def _pop(self) -> T:
        item, size = self._items.popleft()
        self.queued_bytes -= size
        return item

    def get_nowait(self) -> T | None:
        return self._pop() if self._items else None

    def __len__(self) -> int:
        return len(self._items)

    async def get(self) -> T:
        if self._items:
            self._streak += 1
            if self._streak >= FAIR_BATCH:
                self._streak = 0
                await asyncio.sleep(0)  # a backlog must not keep the loop from everything else
        while not self._items:
            self._streak = 0
            if self._closed:
                raise EOFError(f"inbox {self.name!r} closed")
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._pop()

    def __aiter__(self) -> "Inbox[T]":
        return self

    async def __anext__(self) -> T:
        try:
            return await self.get()
        except EOFError:
            raise StopAsyncIteration from None


def _new_inbox(keyexpr: str, maxsize: int, overflow: Overflow, max_bytes: int | None | _Default,
               max_payload: int | None | _Default) -> Inbox[Sample]:
    budget = inbox_bytes_for(keyexpr, max_payload) if max_bytes is KEY_TABLE else max_bytes
    return Inbox(maxsize, overflow, keyexpr, max_bytes=budget)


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
    def subscribe(self, keyexpr: str, *, maxsize: int = 16, overflow: Overflow = Overflow.DROP_OLDEST,
                  max_bytes: int | None | _Default = KEY_TABLE, max_payload: int | None | _Default = KEY_TABLE,
                  rate_hz: float | None | _Default = KEY_TABLE) -> Inbox[Sample]:
        """Samples on ``keyexpr``. Bounded: ``maxsize`` samples and ``max_bytes``
        of payload (default :func:`inbox_bytes_for`); at the edge, payloads over
        ``max_payload`` and samples beyond ``rate_hz`` per key (defaults: each
        key's own, :func:`edge_limits`; None: no cap / no limit) are dropped and
        counted. FakeBus applies a rate limit only when ``rate_hz`` is given."""

    @abc.abstractmethod
    def liveliness_token(self, key: str) -> Token: ...

    @abc.abstractmethod
    def subscribe_liveliness(self, keyexpr: str, *, maxsize: int = 64) -> Inbox[LivelinessChange]: ...

    @abc.abstractmethod
    def queryable(self, key: str, *, maxsize: int = 16) -> Inbox[Request]:
        """Queries on ``key``, admitted at the edge as samples are (the key's
        payload cap and rate); a query dropped there gets no reply."""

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

    def subscribe(self, keyexpr: str, *, maxsize: int = 16, overflow: Overflow = Overflow.DROP_OLDEST,
                  max_bytes: int | None | _Default = KEY_TABLE, max_payload: int | None | _Default = KEY_TABLE,
                  rate_hz: float | None | _Default = KEY_TABLE) -> Inbox[Sample]:
        import zenoh

        inbox = _new_inbox(keyexpr, maxsize, overflow, max_bytes, max_payload)
        edge = inbox.edge = Edge(keyexpr, max_payload=max_payload, rate_hz=rate_hz)
        _LIVE_EDGES.add(edge)
        _LIVE_INBOXES.add(inbox)
        delete = zenoh.SampleKind.DELETE

        def on_sample(s: Any) -> None:
            # Zenoh thread. The length is read off the ZBytes: a payload dropped
            # here is never copied into Python bytes.
            received = monotonic()
            key = str(s.key_expr)
            payload = s.payload
            if not edge.admit(key, len(payload), received):
                return
            item = Sample(key, payload.to_bytes(), received, _hlc_seconds(s.timestamp), s.kind == delete)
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
        inbox: Inbox[Request] = Inbox(maxsize, Overflow.DROP_NEWEST, key, max_bytes=inbox_bytes_for(key))
        edge = inbox.edge = Edge(key)
        _LIVE_EDGES.add(edge)
        _LIVE_INBOXES.add(inbox)

        def on_query(q: Any) -> None:
            zbytes = q.payload
            if not edge.admit(str(q.key_expr), 0 if zbytes is None else len(zbytes)):
                return  # no reply: the querier's get() ends at its timeout (or when Zenoh drops the query)
            payload = zbytes.to_bytes() if zbytes is not None else b""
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
                edge = sub.inbox.edge
                if edge is None or edge.admit(key, len(payload), now):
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

    def subscribe(self, keyexpr: str, *, maxsize: int = 16, overflow: Overflow = Overflow.DROP_OLDEST,
                  max_bytes: int | None | _Default = KEY_TABLE, max_payload: int | None | _Default = KEY_TABLE,
                  rate_hz: float | None | _Default = KEY_TABLE) -> Inbox[Sample]:
        inbox = _new_inbox(keyexpr, maxsize, overflow, max_bytes, max_payload)
        # As on Zenoh, but in-process publishers are the tests' own: no rate limit
        # unless one is asked for (times from this bus's clock).
        inbox.edge = Edge(keyexpr, max_payload=max_payload, rate_hz=None if rate_hz is KEY_TABLE else rate_hz,
                          clock=self._clock)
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
        inbox: Inbox[Request] = Inbox(maxsize, Overflow.DROP_NEWEST, key, max_bytes=inbox_bytes_for(key))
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
