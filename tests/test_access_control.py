"""The shipped Zenoh configs (deploy/zenoh/) enforced for real on loopback.

A real ``rowpilot router`` process runs deploy/zenoh/router-ipc.json5 with only
its endpoints (127.0.0.1, fresh ports), its TLS certificate (a throwaway CA) and
its users file path rewritten; the clients are built from the shipped
deploy/zenoh/clients/<service>.json5 and laptop-client.json5 (same rewrite), with
their example credentials, and opened with zenoh-python directly.

The access-control model under test (router-ipc.json5, header): every service
logs in as its own user; every service may subscribe to everything, put only the
keys it owns (OWNERS below, written from docs/security.md, not from the config)
and its own diag/<service>, and declare only its own health/<service> token; only
the supervisor may serve supervisor/engage; no service may query; the laptop's
``monitor`` reads everything and asks supervisor/engage, nothing else.

"Not delivered" is asserted with a fence, never a sleep. Zenoh keeps one
session's messages in order over its link, and the router forwards them in
order to the one local session holding both the subscriber and the queryable,
so once a later allowed message of the same session has arrived (the fence: a
service's put on its own diag/<service>, the laptop's engage query), anything
the router let through before it has arrived too. Before the forbidden messages,
the same fence is sent until it arrives, so that a refusal cannot be mistaken
for a route not yet set up. Declarations (liveliness tokens, queryables) are not
forwarded in that order, so for them the router's own table is asked after the
fence (a liveliness query, a query with target ALL), with a genuine declaration
as the positive control.
"""

from __future__ import annotations

import contextlib
import json
import queue
import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import json5
import pytest
import zenoh

from conftest import REPO, free_port
from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from support.certs import CertSet, make_test_certs
from support.examples import EXAMPLES

pytestmark = pytest.mark.integration

ZENOH_DIR = REPO / "deploy" / "zenoh"
KEYS = KeySpace("v1")
ENGAGE = KEYS.key(Signal.SUPERVISOR_ENGAGE)
# docs/design.md, Deployment: nothing remote may put on steer/*, nav/* or supervisor/mode.
FORBIDDEN = (KEYS.key(Signal.STEER_COMMAND), KEYS.key(Signal.NAV_STEER_REQUEST), KEYS.key(Signal.SUPERVISOR_MODE))
WAIT_S = 10.0
# Same priority and congestion control for every message a fence orders.
QOS = {"priority": zenoh.Priority.DATA, "congestion_control": zenoh.CongestionControl.BLOCK}

# Every vehicle-IPC login (deploy/zenoh/clients/<user>.json5). "router" is the
# router's health check: it reads, and puts nothing.
SERVICES = ("router", "gnss", "compass", "navigator", "steering", "bridge-can", "bridge-serial", "supervisor",
            "recorder", "sim")
# Who may put each key (docs/security.md, "Zenoh identities and access control").
# supervisor/engage is a queryable, not a put: nobody puts it.
OWNERS: dict[Signal, frozenset[str]] = {
    Signal.GNSS_FIX: frozenset({"gnss"}),
    Signal.GNSS_HEADING: frozenset({"gnss"}),
    # gnss/* is the gnss login's: rowpilot ntrip (gnss/rtcm, gnss/corrections) has
    # no login of its own yet and runs under it.
    Signal.GNSS_SKY: frozenset({"gnss"}),
    Signal.GNSS_RTCM: frozenset({"gnss"}),
    Signal.GNSS_CORRECTIONS: frozenset({"gnss"}),
    Signal.COMPASS_ATTITUDE: frozenset({"compass"}),
    Signal.NAV_STATE: frozenset({"navigator"}),
    Signal.NAV_STEER_REQUEST: frozenset({"navigator"}),
    Signal.NAV_EVENTS: frozenset({"navigator"}),
    Signal.NAV_PLAN: frozenset({"navigator"}),
    Signal.STEER_COMMAND: frozenset({"steering"}),
    Signal.STEER_STATUS: frozenset({"bridge-can", "bridge-serial"}),
    Signal.SUPERVISOR_MODE: frozenset({"supervisor"}),
    Signal.SUPERVISOR_ALARM: frozenset({"supervisor"}),
    Signal.SUPERVISOR_EVENTS: frozenset({"supervisor"}),
    Signal.SUPERVISOR_ENGAGE: frozenset(),
    Signal.SUPERVISOR_NUDGE: frozenset(),  # a queryable, like engage
    Signal.SUPERVISOR_LINE_SHIFT: frozenset({"supervisor"}),
    Signal.SIM_TRUTH: frozenset({"sim"}),
    Signal.SIM_DEVICES: frozenset({"sim"}),
    Signal.SIM_CONTROL: frozenset({"sim"}),
}


def test_owners_name_every_signal():
    # A new key must be given an owner here (and in router-ipc.json5) on purpose.
    assert set(OWNERS) == set(Signal)
    assert set().union(*OWNERS.values()) <= set(SERVICES)


@dataclass(frozen=True)
class Router:
    tcp: str
    tls: str
    ca: Path


def _load(name: str) -> dict[str, Any]:
    return json5.loads((ZENOH_DIR / name).read_text(encoding="utf-8"))


def _router_config(tmp_path: Path, tcp: str, tls: str) -> tuple[Path, CertSet]:
    certs = make_test_certs(tmp_path / "certs")
    doc = _load("router-ipc.json5")
    assert doc["scouting"]["multicast"]["enabled"] is False
    # The field address named in the file is never dialled: loopback endpoints only.
    doc["listen"]["endpoints"] = [tcp, tls]
    tls_conf = doc["transport"]["link"]["tls"]
    tls_conf["listen_certificate"] = str(certs.server_certificate)
    tls_conf["listen_private_key"] = str(certs.server_private_key)
    doc["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(ZENOH_DIR / "users.txt")
    path = tmp_path / "router.json5"
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path, certs


def client_doc(name: str, endpoint: str, router: Router, *, wait: bool = True) -> dict[str, Any]:
    """A shipped client config pointed at the test router. ``wait``: let Zenoh
    retry until the router answers (it may still be starting); otherwise one try."""
    doc = _load(name)
    assert doc["mode"] == "client" and doc["scouting"]["multicast"]["enabled"] is False
    doc["connect"] = {"endpoints": [endpoint], "timeout_ms": int(WAIT_S * 1000) if wait else 0,
                      "retry": {"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 1.5}}
    tls_conf = doc.get("transport", {}).get("link", {}).get("tls")
    if tls_conf is not None:
        tls_conf["root_ca_certificate"] = str(router.ca)
    return doc


def laptop_doc(router: Router, **kw: bool) -> dict[str, Any]:
    return client_doc("laptop-client.json5", router.tls, router, **kw)


def service_doc(router: Router, service: str, **kw: bool) -> dict[str, Any]:
    """The login of one vehicle service, from deploy/zenoh/clients/<service>.json5."""
    doc = client_doc(f"clients/{service}.json5", router.tcp, router, **kw)
    assert doc["transport"]["auth"]["usrpwd"]["user"] == service
    return doc


@pytest.fixture
def router(processes, tmp_path) -> Router:
    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    config, certs = _router_config(tmp_path, tcp, tls)
    processes.rowpilot("router", "--vehicle", KEYS.vehicle, "--zenoh-config", str(config),
                       "--listen", tcp, "--listen", tls, "--log-level", "WARNING")
    return Router(tcp, tls, certs.ca_certificate)


@pytest.fixture
def sessions() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as stack:
        yield stack


def open_session(stack: contextlib.ExitStack, doc: dict[str, Any]) -> zenoh.Session:
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))
    stack.callback(session.close)
    return session


def put_until_seen(session: zenoh.Session, key: str, payload: bytes, inbox: queue.Queue) -> None:
    """Declarations propagate asynchronously: publish until the subscriber has it."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        session.put(key, payload, **QOS)
        with contextlib.suppress(queue.Empty):
            while True:
                if inbox.get(timeout=0.1) == (key, payload):
                    return
    raise AssertionError(f"{key} never arrived")


def ask(session: zenoh.Session, key: str, payload: bytes, timeout_s: float, **kw: Any) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, payload=payload, timeout=timeout_s, **QOS, **kw)
            if r.ok is not None]


def ask_until_answered(session: zenoh.Session, key: str, payload: bytes) -> list[bytes]:
    """The first get may precede the queryable's declaration at the router."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        replies = ask(session, key, payload, 1.0)
        if replies:
            return replies
    raise AssertionError(f"no reply on {key}")


def live_tokens(session: zenoh.Session, keys: KeySpace = KEYS) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(keys.health_all(), timeout=WAIT_S)
            if r.ok is not None}


def wait_for(inbox: queue.Queue, wanted: Any) -> None:
    while inbox.get(timeout=WAIT_S) != wanted:
        pass


def until(inbox: queue.Queue, fence: Any) -> list[Any]:
    """Everything the local session received before ``fence``."""
    items = []
    while (item := inbox.get(timeout=WAIT_S)) != fence:
        items.append(item)
    return items


FENCE_REQUEST = m.encode(m.EngageRequest(mode=m.Mode.MANUAL, requester="fence"))


def until_fence(inbox: queue.Queue) -> list[Any]:
    """Everything the local session received before the laptop's fence query."""
    return until(inbox, ("query", ENGAGE, FENCE_REQUEST))


class Receiver:
    """A local service session: a subscriber on every vehicle's keys, and
    queryables (the supervisor's engage), feeding one ordered inbox of
    ``(key, payload)`` samples and ``("query", key, payload)`` queries."""

    def __init__(self, session: zenoh.Session, queryables: tuple[str, ...] = ()) -> None:
        self.session = session
        self.inbox: queue.Queue = queue.Queue()
        self._entities = [session.declare_subscriber("rowpilot/**", self._on_sample)]
        self._entities += [session.declare_queryable(k, self._on_query) for k in queryables]

    def _on_sample(self, sample: Any) -> None:
        self.inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_query(self, query: Any) -> None:
        # Replying from the callback is fine in a test (no asyncio loop here).
        key = str(query.key_expr)
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self.inbox.put(("query", key, payload))
        reply = m.EngageReply(accepted=True, reason="test supervisor", mode=m.Mode.AUTO)
        query.reply(key, m.encode(reply))


def local_supervisor(sessions: contextlib.ExitStack, router: Router) -> Receiver:
    """The supervisor's own login, with the engage queryable."""
    return Receiver(open_session(sessions, service_doc(router, "supervisor")), queryables=(ENGAGE,))


class Fence:
    """A service's fence: its own diag/<service> (the one key every service may
    put), seen by ``receiver``."""

    def __init__(self, session: zenoh.Session, service: str, keys: KeySpace, receiver: Receiver) -> None:
        self.session, self.key, self.receiver = session, keys.diagnostics(service), receiver
        self._n = 0

    def _payload(self) -> bytes:
        return f"fence {self._n}".encode()

    def open(self) -> None:
        """The route from this session to the receiver is up."""
        put_until_seen(self.session, self.key, self._payload(), self.receiver.inbox)

    def close(self) -> list[Any]:
        """Everything the receiver got between :meth:`open` and now."""
        self._n += 1
        self.session.put(self.key, self._payload(), **QOS)
        return until(self.receiver.inbox, (self.key, self._payload()))


# -- the laptop ----------------------------------------------------------------------------


def test_monitor_role_reads_data_and_liveliness(router, sessions):
    gnss = open_session(sessions, service_doc(router, "gnss"))
    bridge = open_session(sessions, service_doc(router, "bridge-serial"))
    laptop = open_session(sessions, laptop_doc(router))
    data: queue.Queue = queue.Queue()
    laptop.declare_subscriber(KEYS.everything(),
                              lambda s: data.put((str(s.key_expr), s.payload.to_bytes())))
    tokens: queue.Queue = queue.Queue()
    laptop.liveliness().declare_subscriber(KEYS.health_all(), lambda s: tokens.put(str(s.key_expr)),
                                           history=True)
    token = gnss.liveliness().declare_token(KEYS.health("gnss"))  # dropped = undeclared
    put_until_seen(gnss, KEYS.key(Signal.GNSS_FIX), m.encode(EXAMPLES[Signal.GNSS_FIX]), data)
    put_until_seen(bridge, KEYS.key(Signal.STEER_STATUS), m.encode(EXAMPLES[Signal.STEER_STATUS]), data)
    seen = set()
    while KEYS.health("gnss") not in seen:  # the router's own health/router comes too
        seen.add(tokens.get(timeout=WAIT_S))
    token.undeclare()


def test_laptop_cannot_command_or_impersonate(router, sessions):
    local = local_supervisor(sessions, router)
    # Positive controls: the owners' puts on the very same keys are delivered, and a
    # vehicle service's token is taken (declared before its puts, so the router
    # holds it once they arrive).
    owners = {key: open_session(sessions, service_doc(router, service))
              for key, service in zip(FORBIDDEN, ("steering", "navigator", "supervisor"))}
    gnss = open_session(sessions, service_doc(router, "gnss"))
    genuine = gnss.liveliness().declare_token(KEYS.health("gnss"))  # dropped = undeclared
    put_until_seen(gnss, KEYS.key(Signal.GNSS_FIX), b"from gnss", local.inbox)
    for key, owner in owners.items():
        put_until_seen(owner, key, b"from a service", local.inbox)
    laptop = open_session(sessions, laptop_doc(router))
    assert ask_until_answered(laptop, ENGAGE, m.encode(m.EngageRequest(mode=m.Mode.AUTO)))
    for key in (*FORBIDDEN, KEYS.key(Signal.SUPERVISOR_ALARM), KEYS.diagnostics("gnss")):
        laptop.put(key, b"from the laptop", **QOS)
    # A forged liveliness token would hide a dead service from the supervisor.
    forged = laptop.liveliness().declare_token(KEYS.health("steering"))  # dropped = undeclared
    assert ask(laptop, ENGAGE, FENCE_REQUEST, WAIT_S)
    before_fence = until_fence(local.inbox)
    assert not [i for i in before_fence if i[-1] == b"from the laptop"], before_fence
    # The router took the forged token in before the fence query, if at all; a
    # liveliness query answered from its table now would list it.
    tokens = live_tokens(local.session)
    assert KEYS.health("gnss") in tokens
    assert KEYS.health("steering") not in tokens
    forged.undeclare()
    genuine.undeclare()


def test_wrong_password_missing_password_or_wrong_ca_is_refused(router, sessions, tmp_path):
    open_session(sessions, service_doc(router, "router"))  # the router is up and accepting logins
    wrong = laptop_doc(router, wait=False)
    wrong["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    with pytest.raises(zenoh.ZError):
        open_session(sessions, wrong)
    anonymous = laptop_doc(router, wait=False)
    del anonymous["transport"]["auth"]
    with pytest.raises(zenoh.ZError):
        open_session(sessions, anonymous)
    # A router whose certificate another CA signed is not the vehicle's.
    stranger = laptop_doc(router, wait=False)
    stranger["transport"]["link"]["tls"]["root_ca_certificate"] = str(
        make_test_certs(tmp_path / "other-ca").ca_certificate)
    with pytest.raises(zenoh.ZError):
        open_session(sessions, stranger)
    # One service's password is not another's.
    borrowed = service_doc(router, "navigator", wait=False)
    borrowed["transport"]["auth"]["usrpwd"]["user"] = "supervisor"
    with pytest.raises(zenoh.ZError):
        open_session(sessions, borrowed)
    # The same config with the right password and CA opens at the first try.
    open_session(sessions, laptop_doc(router, wait=False))


def test_engage_query_answered_other_queries_denied(router, sessions):
    local = local_supervisor(sessions, router)
    laptop = open_session(sessions, laptop_doc(router))
    replies = ask_until_answered(laptop, ENGAGE, m.encode(m.EngageRequest(mode=m.Mode.AUTO, requester="laptop")))
    assert [m.decode(r, m.EngageReply) for r in replies] == [
        m.EngageReply(accepted=True, reason="test supervisor", mode=m.Mode.AUTO)]
    # Another key, and a wildcard that would reach the engage queryable: the rule
    # covers supervisor/engage exactly.
    assert ask(laptop, KEYS.key(Signal.NAV_PLAN), b"other", 0.5) == []
    assert ask(laptop, f"{KEYS.prefix}/supervisor/**", b"wildcard", 0.5) == []
    assert ask(laptop, ENGAGE, FENCE_REQUEST, WAIT_S)
    assert [i for i in until_fence(local.inbox) if i[0] == "query" and i[2] in (b"other", b"wildcard")] == []


def test_service_logins_get_nothing_over_the_field_link_nor_the_monitor_over_tcp(router, sessions):
    """Subjects are bound to their link: a service's password presented over the
    field link (tls), or the monitor's over loopback tcp, logs in but matches no
    subject, and may do nothing. With nothing allowed such a session has no fence
    of its own: its puts are repeated for a second while the genuine navigator's,
    on the same key, keep arriving (the positive control, in the same second)."""
    local = local_supervisor(sessions, router)
    navigator = open_session(sessions, service_doc(router, "navigator"))
    key = KEYS.key(Signal.NAV_STEER_REQUEST)
    put_until_seen(navigator, key, b"navigator", local.inbox)
    over_tls = client_doc("clients/navigator.json5", router.tls, router)
    over_tls["transport"]["link"] = laptop_doc(router)["transport"]["link"]
    stray = open_session(sessions, over_tls)
    monitor_tcp = client_doc("laptop-client.json5", router.tcp, router)
    del monitor_tcp["transport"]["link"]
    monitor = open_session(sessions, monitor_tcp)
    assert ask(monitor, ENGAGE, b"monitor over tcp", 0.5) == []
    seen: list[Any] = []
    genuine = 0
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        stray.put(key, b"navigator over tls", **QOS)
        stray.put(KEYS.diagnostics("navigator"), b"navigator over tls", **QOS)
        monitor.put(key, b"monitor over tcp", **QOS)
        mark = f"navigator {genuine}".encode()
        navigator.put(key, mark, **QOS)
        seen += until(local.inbox, (key, mark))
        genuine += 1
    assert genuine > 10
    assert not [i for i in seen if i[-1] in (b"navigator over tls", b"monitor over tcp")], seen


# -- the vehicle services --------------------------------------------------------------------


@pytest.mark.parametrize("service", [s for s in SERVICES if s != "router"])
def test_service_puts_only_its_own_keys_and_declares_only_its_own_token(router, sessions, service):
    """Each login puts on every key of the key table and every diag/<service>, and
    declares every health/<service> token; a subscriber logged in as the bridge
    receives exactly the puts the OWNERS table gives that login, and the router
    holds exactly its own token. (The "router" login puts nothing and so has no
    fence: test_deploy checks that its policy holds the read rules alone.)"""
    keys = KeySpace(f"acl-{service}")
    bridge = Receiver(open_session(sessions, service_doc(router, "bridge-serial")))
    session = open_session(sessions, service_doc(router, service))
    fence = Fence(session, service, keys, bridge)
    fence.open()
    payload = f"from {service}".encode()
    wanted = {keys.key(s) for s, owners in OWNERS.items() if service in owners} | {keys.diagnostics(service)}
    tokens = [session.liveliness().declare_token(keys.health(s)) for s in SERVICES]
    for signal in Signal:
        session.put(keys.key(signal), payload, **QOS)
    for other in SERVICES:
        session.put(keys.diagnostics(other), payload, **QOS)
    got = {key for key, data in (i for i in fence.close() if len(i) == 2) if data == payload}
    assert got == wanted, f"{service}: refused {sorted(wanted - got)}, let through {sorted(got - wanted)}"
    assert live_tokens(bridge.session, keys) == {keys.health(service)}
    for token in tokens:
        token.undeclare()


def test_commands_and_grants_only_from_their_owner(router, sessions):
    """The tester's finding, as the bridge sees it, through declared publishers as
    the services publish: neither the navigator nor the steering service can put
    supervisor/mode, the navigator cannot put steer/command; the supervisor and the
    steering service can put theirs."""
    bridge = Receiver(open_session(sessions, service_doc(router, "bridge-serial")))
    mode, command = KEYS.key(Signal.SUPERVISOR_MODE), KEYS.key(Signal.STEER_COMMAND)
    cases = {"navigator": set(), "steering": {command}, "supervisor": {mode}}
    for service, wanted in cases.items():
        session = open_session(sessions, service_doc(router, service))
        fence = Fence(session, service, KEYS, bridge)
        fence.open()
        publishers = [session.declare_publisher(k, **QOS) for k in (mode, command)]
        # A client publisher drops its puts until it knows of a subscriber: wait
        # until both know of the bridge's (the router sends every service the
        # subscribers' declarations), so that a put not delivered was refused.
        deadline = time.monotonic() + WAIT_S
        while not all(p.matching_status.matching for p in publishers):
            assert time.monotonic() < deadline, f"{service}: the publishers never matched the bridge"
            time.sleep(0.02)
        for p in publishers:
            p.put(service.encode())
        got = {i[0] for i in fence.close() if len(i) == 2 and i[1] == service.encode()}
        assert got == wanted, (service, got)
        for p in publishers:
            p.undeclare()


def test_nudge_query_answered_from_the_laptop(router, sessions):
    """The laptop's other question (docs/planning.md, "Nudge and return"), served by the supervisor alone."""
    nudge = KEYS.key(Signal.SUPERVISOR_NUDGE)
    Receiver(open_session(sessions, service_doc(router, "supervisor")), queryables=(nudge,))
    laptop = open_session(sessions, laptop_doc(router))
    assert ask_until_answered(laptop, nudge, m.encode(m.NudgeRequest(offset_m=0.05, requester="laptop")))


def test_only_the_supervisor_serves_engage_and_no_service_queries(router, sessions):
    local = local_supervisor(sessions, router)
    laptop = open_session(sessions, laptop_doc(router))
    assert ask_until_answered(laptop, ENGAGE, m.encode(m.EngageRequest(mode=m.Mode.AUTO)))
    forgers = {s: open_session(sessions, service_doc(router, s)) for s in ("navigator", "steering", "bridge-serial")}
    forged_replies: list[str] = []
    queryables = []
    for service, session in forgers.items():
        fence = Fence(session, service, KEYS, local)
        fence.open()
        # No service asks the supervisor anything.
        assert ask(session, ENGAGE, f"asked by {service}".encode(), 0.5) == []
        # A forged engage queryable would answer (accept) engage requests.
        queryables.append(session.declare_queryable(
            ENGAGE, lambda q, s=service: (forged_replies.append(s), q.reply(ENGAGE, b"forged"))))
        assert [i for i in fence.close() if i[0] == "query"] == []
    # After the forgers' fences the router has taken their declarations in, if at
    # all: a query to every queryable reaches the supervisor's alone.
    replies = ask(laptop, ENGAGE, m.encode(m.EngageRequest(mode=m.Mode.AUTO)), WAIT_S,
                  target=zenoh.QueryTarget.ALL)
    assert replies and b"forged" not in replies, replies
    assert forged_replies == []


# -- login attempts --------------------------------------------------------------------------


def wrong_password_logins(router: Router, n: int, *, parallel: int = 1) -> float:
    """Seconds taken by ``n`` refused logins of the laptop over tls (the field link),
    ``parallel`` at a time, with zenoh-python's own client."""
    doc = laptop_doc(router, wait=False)
    doc["transport"]["auth"]["usrpwd"]["password"] = "guess"
    config = json.dumps(doc)
    refused = []

    def attempts(count: int) -> None:
        for _ in range(count):
            try:
                zenoh.open(zenoh.Config.from_json5(config)).close()
            except zenoh.ZError:
                refused.append(1)

    threads = [threading.Thread(target=attempts, args=(n // parallel,)) for _ in range(parallel)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - start
    assert len(refused) == n // parallel * parallel
    return elapsed


def test_failed_logins_are_neither_delayed_nor_locked_out(router, sessions, record_property):
    """What Zenoh does about password guessing: nothing. Each refused login is
    answered at once, the hundredth as fast as the first, and the right password
    still opens at the first try afterwards (no lock-out). Hence the firewall rate
    limit of deploy/INSTALL.md, "Login attempts". The figures are recorded
    (``pytest --junitxml``; printed with ``-s``)."""
    open_session(sessions, laptop_doc(router))  # the router is up
    durations = []
    for _ in range(10):
        durations.append(wrong_password_logins(router, 10))
    first, last = durations[0], durations[-1]
    parallel = wrong_password_logins(router, 100, parallel=10)
    figures = {"sequential_per_s": 10 / statistics.median(durations), "parallel10_per_s": 100 / parallel}
    for name, value in figures.items():
        record_property(name, round(value, 1))
    print(f"\nrefused logins over tls on loopback: {figures['sequential_per_s']:.0f}/s one at a time, "
          f"{figures['parallel10_per_s']:.0f}/s ten at a time")
    # No back-off: the last ten refusals took no longer than three times the first ten.
    assert last < 3 * first + 0.5, durations
    # No lock-out: the right password still opens at once.
    open_session(sessions, laptop_doc(router, wait=False))
