"""The shipped Zenoh configs (deploy/zenoh/) enforced for real on loopback.

A real ``rowpilot router`` process runs deploy/zenoh/router-ipc.json5 with only
its endpoints (127.0.0.1, fresh ports), its TLS certificate (a throwaway CA) and
its users file path rewritten; the clients are built from the shipped
service-client.json5 and laptop-client.json5 (same rewrite), with their example
credentials, and opened with zenoh-python directly.

"Not delivered" is asserted with a fence, never a sleep: after its forbidden
messages the laptop sends an allowed engage query on the same session. Zenoh
keeps one session's messages in order over its link, and the router forwards
them in order to the one local session holding both the subscriber and the
queryable, so once the query has arrived, anything the router let through before
it has arrived too. Declarations (a forged liveliness token) are not forwarded
in that order, so for them the router's own table is asked after the fence
(a liveliness query), with a genuine token as the positive control.
"""

from __future__ import annotations

import contextlib
import json
import queue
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


def service_doc(router: Router) -> dict[str, Any]:
    return client_doc("service-client.json5", router.tcp, router)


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


def ask(session: zenoh.Session, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, payload=payload, timeout=timeout_s, **QOS)
            if r.ok is not None]


def ask_until_answered(session: zenoh.Session, key: str, payload: bytes) -> list[bytes]:
    """The first get may precede the queryable's declaration at the router."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        replies = ask(session, key, payload, 1.0)
        if replies:
            return replies
    raise AssertionError(f"no reply on {key}")


def live_tokens(session: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(KEYS.health_all(), timeout=WAIT_S)
            if r.ok is not None}


def wait_for(inbox: queue.Queue, wanted: Any) -> None:
    while inbox.get(timeout=WAIT_S) != wanted:
        pass


def until_fence(inbox: queue.Queue) -> list[Any]:
    """Everything the local session received before the fence query."""
    items = []
    while (item := inbox.get(timeout=WAIT_S)) != ("fence", ENGAGE):
        items.append(item)
    return items


class LocalSupervisor:
    """A local service session: a subscriber on everything and queryables,
    feeding one ordered inbox."""

    def __init__(self, session: zenoh.Session, queryables: tuple[str, ...] = (ENGAGE,)) -> None:
        self.session = session
        self.inbox: queue.Queue = queue.Queue()
        self._entities = [session.declare_subscriber(KEYS.everything(), self._on_sample)]
        self._entities += [session.declare_queryable(k, self._on_query) for k in queryables]

    def _on_sample(self, sample: Any) -> None:
        self.inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_query(self, query: Any) -> None:
        # Replying from the callback is fine in a test (no asyncio loop here).
        key = str(query.key_expr)
        self.inbox.put(("fence" if key == ENGAGE else "query", key))
        reply = m.EngageReply(accepted=True, reason="test supervisor", mode=m.Mode.AUTO)
        query.reply(key, m.encode(reply))


def test_monitor_role_reads_data_and_liveliness(router, sessions):
    service = open_session(sessions, service_doc(router))
    laptop = open_session(sessions, laptop_doc(router))
    data: queue.Queue = queue.Queue()
    laptop.declare_subscriber(KEYS.everything(),
                              lambda s: data.put((str(s.key_expr), s.payload.to_bytes())))
    tokens: queue.Queue = queue.Queue()
    laptop.liveliness().declare_subscriber(KEYS.health_all(), lambda s: tokens.put(str(s.key_expr)),
                                           history=True)
    token = service.liveliness().declare_token(KEYS.health("gnss"))  # dropped = undeclared
    put_until_seen(service, KEYS.key(Signal.GNSS_FIX), m.encode(EXAMPLES[Signal.GNSS_FIX]), data)
    put_until_seen(service, KEYS.key(Signal.STEER_STATUS), m.encode(EXAMPLES[Signal.STEER_STATUS]), data)
    seen = set()
    while KEYS.health("gnss") not in seen:  # the router's own health/router comes too
        seen.add(tokens.get(timeout=WAIT_S))
    token.undeclare()


def test_laptop_cannot_command_or_impersonate(router, sessions):
    local = LocalSupervisor(open_session(sessions, service_doc(router)))
    service = open_session(sessions, service_doc(router))
    # Positive controls: a vehicle service's token is taken (declared before its
    # puts, so the router holds it once they arrive) and its puts on the very
    # same keys are delivered.
    genuine = service.liveliness().declare_token(KEYS.health("gnss"))  # dropped = undeclared
    for key in FORBIDDEN:
        put_until_seen(service, key, b"from a service", local.inbox)
    laptop = open_session(sessions, laptop_doc(router))
    for key in FORBIDDEN:
        laptop.put(key, b"from the laptop", **QOS)
    # A forged liveliness token would hide a dead service from the supervisor.
    forged = laptop.liveliness().declare_token(KEYS.health("steering"))  # dropped = undeclared
    assert ask_until_answered(laptop, ENGAGE, m.encode(m.EngageRequest(mode=m.Mode.AUTO)))
    before_fence = until_fence(local.inbox)
    assert not [i for i in before_fence if i[1] == b"from the laptop"], before_fence
    # The router took the forged token in before the fence query, if at all; a
    # liveliness query answered from its table now would list it.
    tokens = live_tokens(local.session)
    assert KEYS.health("gnss") in tokens
    assert KEYS.health("steering") not in tokens
    forged.undeclare()
    genuine.undeclare()


def test_wrong_password_missing_password_or_wrong_ca_is_refused(router, sessions, tmp_path):
    open_session(sessions, service_doc(router))  # the router is up and accepting logins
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
    # The same config with the right password and CA opens at the first try.
    open_session(sessions, laptop_doc(router, wait=False))


def test_engage_query_answered_other_queries_denied(router, sessions):
    other = KEYS.key(Signal.NAV_PLAN)
    local = LocalSupervisor(open_session(sessions, service_doc(router)), queryables=(ENGAGE, other))
    service = open_session(sessions, service_doc(router))
    # Positive control: the other queryable answers a vehicle service.
    assert ask_until_answered(service, other, b"")
    wait_for(local.inbox, ("query", other))
    laptop = open_session(sessions, laptop_doc(router))
    replies = ask_until_answered(laptop, ENGAGE, m.encode(m.EngageRequest(mode=m.Mode.AUTO, requester="laptop")))
    assert [m.decode(r, m.EngageReply) for r in replies] == [
        m.EngageReply(accepted=True, reason="test supervisor", mode=m.Mode.AUTO)]
    until_fence(local.inbox)
    assert ask(laptop, other, b"", 0.5) == []
    assert ask_until_answered(laptop, ENGAGE, m.encode(m.EngageRequest(mode=m.Mode.MANUAL)))
    assert ("query", other) not in until_fence(local.inbox)
