"""The docker-compose simulation on a real Docker engine (marker ``docker``).

A private dockerd (tests/support/docker_engine.py: vfs, no iptables, no IP
forwarding, loopback-only published ports; or the engine DOCKER_HOST names)
builds the image from deploy/Dockerfile on the offline base
(deploy/build-base-image.sh) with the host's wheelhouse and no network, then
``docker-compose up`` runs deploy/docker-compose.yml plus
deploy/docker-compose.laptop.yml (the router's tls listener published on
127.0.0.1 only). The test waits until every container's healthcheck is healthy,
engages through supervisor/engage from this host as the laptop does (user
"monitor" over tls, the router's access control), follows the mission with
``rowpilot monitor --once --json`` until it is complete, then
``docker-compose down -v`` and checks that no container, network or volume is
left and that the private dockerd is stopped.

The tracked sprayer's run also kills the navigator twice during the mission:
``docker kill`` (an operator's kill: Docker then leaves the container stopped,
by design, until started again: ``docker start``), and a SIGKILL of its process from
the host (a crash, as the OOM killer or a fault would: the restart policy brings
the container back). Each time the supervisor must be in manual within 250 ms,
and auto must be engaged again once the navigator is back.

Where no engine can be started (not root, no dockerd) the tests are skipped
with one line saying why; under CI (CI set) that is a failure.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import json5
import pytest
import zenoh

from conftest import REPO, free_port
from support import docker_engine as de
from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal

pytestmark = [pytest.mark.docker, pytest.mark.integration, pytest.mark.timeout(1500)]

DEPLOY = REPO / "deploy"
COMPOSE_FILES = (DEPLOY / "docker-compose.yml", DEPLOY / "docker-compose.laptop.yml")
HEALTHY_TIMEOUT_S = 180.0
ENGAGE_TIMEOUT_S = 60.0
MANUAL_WITHIN_S = 0.25
APP_UID = 10001  # the image's rowpilot user
FIGURES: dict[str, Any] = {}


@dataclass(frozen=True)
class Profile:
    vehicle_file: str  # deploy/vehicles/<name>.toml
    vehicle_id: str
    mission: str  # deploy/missions/<name>
    speed_kmh: float
    services: tuple[str, ...]  # the compose services of this vehicle
    profiles: tuple[str, ...] = ()
    mission_timeout_s: float = 400.0


TRACKED = Profile("orchard-sprayer", "orchard1", "mission.json", 2.0,
                  ("router", "sim", "gnss", "compass", "navigator", "steering", "bridge-serial", "supervisor"))
WHEELED = Profile("tractor", "tractor1", "tractor.json", 5.0,
                  ("router", "sim", "gnss", "navigator", "steering", "bridge-can", "supervisor"), ("wheeled",))


def _unavailable(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"docker tests cannot run under CI: {reason}")
    pytest.skip(f"no Docker engine here: {reason}")


# -- engine and image ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def engine() -> Iterator[de.Engine]:
    if shutil.which("docker-compose") is None:
        _unavailable("docker-compose is not installed (apt-get install docker-compose)")
    try:
        eng = de.find_engine()
    except de.EngineUnavailable as err:
        _unavailable(str(err))
    # A SIGTERM (a CI job's timeout, a runner stopping) must still run the
    # teardowns: down -v, and stopping the private dockerd, which runs in a
    # session of its own and would outlive this process.
    def on_term(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield eng
    finally:
        signal.signal(signal.SIGTERM, previous)
        eng.stop()
        assert eng.is_stopped(), "the private dockerd is still running"


@pytest.fixture(scope="module")
def image(engine, tmp_path_factory) -> str:
    try:
        base = de.ensure_base_image(engine)
    except de.EngineUnavailable as err:
        _unavailable(str(err))
    wheels = de.ensure_wheelhouse()
    context = de.build_context(tmp_path_factory.mktemp("context"), wheels)
    FIGURES["base_image"] = base
    FIGURES.update({k: round(v, 1) for k, v in engine.timings.items()})
    FIGURES["build_cold_s"] = round(de.build_image(engine, context, base), 1)
    FIGURES["build_cached_s"] = round(de.build_image(engine, context, base), 1)
    FIGURES["image_mb"] = round(de.image_size_mb(engine), 1)
    FIGURES["base_mb"] = round(de.image_size_mb(engine, base), 1)
    # No compiler in the image; the services run as the rowpilot user.
    probe = engine.docker("run", "--rm", "--network", "none", de.IMAGE, "sh", "-c",
                          "id -u; command -v gcc cc c++ || true; rowpilot --help >/dev/null && echo ok").stdout.split()
    assert probe == [str(APP_UID), "ok"], probe
    return de.IMAGE


# -- compose -----------------------------------------------------------------------------


@dataclass
class Compose:
    engine: de.Engine
    project: str
    env: dict[str, str]
    profiles: tuple[str, ...]
    services: tuple[str, ...]
    log_dir: Path

    def __call__(self, *args: str, timeout: float = 300.0, check: bool = True) -> subprocess.CompletedProcess:
        argv = ["docker-compose", "-p", self.project]
        for f in COMPOSE_FILES:
            argv += ["-f", str(f)]
        for p in self.profiles:
            argv += ["--profile", p]
        proc = subprocess.run([*argv, *args], env=self.engine.env(**self.env), capture_output=True, text=True,
                              timeout=timeout, cwd=DEPLOY)
        if check and proc.returncode != 0:
            raise AssertionError(f"docker-compose {' '.join(args)} failed ({proc.returncode}):\n"
                                 f"{proc.stderr[-3000:]}\n{self.logs()}")
        return proc

    def container(self, service: str) -> str:
        return f"{self.project}_{service}_1"

    def inspect(self, service: str) -> dict[str, Any]:
        status, doc = self.engine.api("GET", f"/containers/{self.container(service)}/json")
        assert status == 200, (status, doc)
        return doc

    def health(self) -> dict[str, str]:
        out = {}
        for service in self.services:
            state = self.inspect(service)["State"]
            out[service] = state.get("Health", {}).get("Status", state["Status"]) if state["Running"] else state[
                "Status"]
        return out

    def wait_healthy(self, timeout: float = HEALTHY_TIMEOUT_S) -> float:
        t0 = time.monotonic()
        deadline = t0 + timeout
        health: dict[str, str] = {}
        while time.monotonic() < deadline:
            health = self.health()
            if all(h == "healthy" for h in health.values()):
                return time.monotonic() - t0
            assert not [s for s, h in health.items() if h in ("exited", "dead", "unhealthy")], (health, self.logs())
            time.sleep(0.5)
        raise AssertionError(f"not every service healthy after {timeout:.0f} s: {health}\n{self.logs()}")

    def logs(self, tail: int = 25) -> str:
        with contextlib.suppress(Exception):
            proc = subprocess.run(["docker-compose", "-p", self.project,
                                   *[a for f in COMPOSE_FILES for a in ("-f", str(f))],
                                   *[a for p in self.profiles for a in ("--profile", p)],
                                   "logs", "--no-color", f"--tail={tail}"],
                                  env=self.engine.env(**self.env), capture_output=True, text=True, timeout=60,
                                  cwd=DEPLOY)
            (self.log_dir / "compose.log").write_text(proc.stdout)
            return proc.stdout[-12000:]
        return ""

    def leftovers(self) -> dict[str, list[str]]:
        label = f"label=com.docker.compose.project={self.project}"
        out = {}
        for kind, cmd in (("containers", ("ps", "-aq", "--filter", label)),
                          ("networks", ("network", "ls", "-q", "--filter", label)),
                          ("volumes", ("volume", "ls", "-q", "--filter", label))):
            out[kind] = self.engine.docker(*cmd, timeout=60).stdout.split()
        if self.engine.private:  # nothing at all on a private engine
            out["all containers"] = self.engine.docker("ps", "-aq", timeout=60).stdout.split()
            out["all volumes"] = self.engine.docker("volume", "ls", "-q", timeout=60).stdout.split()
            nets = self.engine.docker("network", "ls", "--format", "{{.Name}}", timeout=60).stdout.split()
            out["other networks"] = [n for n in nets if n not in ("host", "none", "bridge")]
        return {k: v for k, v in out.items() if v}


@contextlib.contextmanager
def compose_run(engine: de.Engine, tmp: Path, profile: Profile) -> Iterator[tuple[Compose, Path, str]]:
    """``docker-compose up -d`` of ``profile``; always ``down -v`` after, and the
    check that nothing of the project is left."""
    # The user's script: a throwaway CA, the router's certificate for 127.0.0.1 and
    # the laptop's client file (ipc.key group 10001, the router's user).
    port = free_port()
    proc = subprocess.run(["bash", str(DEPLOY / "make-sim-certs.sh"), str(tmp / "certs"), str(port)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    missions = tmp / "missions"
    missions.mkdir(mode=0o755)
    missions.chmod(0o755)
    shutil.copy(DEPLOY / "missions" / profile.mission, missions / profile.mission)
    (missions / profile.mission).chmod(0o644)
    env = {"ROWPILOT_VEHICLE": profile.vehicle_file, "ROWPILOT_MISSION": profile.mission,
           "ROWPILOT_MISSION_DIR": str(missions), "ROWPILOT_CERTS_DIR": str(tmp / "certs"),
           "ROWPILOT_LAPTOP_PORT": str(port), "ROWPILOT_SPEED_KMH": f"{profile.speed_kmh:g}"}
    laptop = tmp / "certs" / "laptop-client.json5"
    endpoint = f"tls/127.0.0.1:{port}"
    assert json5.loads(laptop.read_text())["connect"]["endpoints"] == [endpoint]
    compose = Compose(engine, f"rowpilottest{os.getpid()}{profile.vehicle_id}", env, profile.profiles,
                      profile.services, tmp)
    try:
        yield compose, laptop, endpoint
    except BaseException as err:
        # The services' own words, before down -v removes them.
        tail = compose.logs(tail=400)
        err.add_note("supervisor and navigator, last lines:\n" + "\n".join(
            [line for line in tail.splitlines() if line.startswith(("supervisor", "navigator"))][-40:]))
        raise
    finally:
        compose.logs(tail=2000)
        keep = os.environ.get("ROWPILOT_DOCKER_LOGS")
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
            shutil.copy(tmp / "compose.log", Path(keep) / f"{compose.project}.log")
        compose("down", "-v", "--remove-orphans", "--timeout", "20", check=False)
        left = compose.leftovers()
        assert not left, f"left after docker-compose down -v: {left}"


# -- the laptop on the host ------------------------------------------------------------------


@dataclass
class Laptop:
    """A Zenoh client over the published tls port with the laptop's login: the
    supervisor's mode and events, nav/state, and the operator, a thread that asks
    supervisor/engage for auto whenever ``want_auto`` is set and the mode is not
    auto (as the demo's operator does: a trip on a starved CPU is the supervisor
    doing its job, and the sooner auto is back the less the vehicle strays in
    manual; each one is counted)."""

    doc: dict[str, Any]
    vehicle: str
    want_auto: bool = False
    done_at: float | None = None
    nav: m.NavState | None = None
    mode: m.SupervisorMode | None = None
    accepted: list[float] = field(default_factory=list)  # time.time() of each accepted request
    last_reply: str = "no reply"

    def __post_init__(self) -> None:
        self.keys = KeySpace(self.vehicle)
        self._lock = threading.Lock()
        self._switches: list[tuple[float, float, dict[str, Any]]] = []  # (stamp, received, detail)
        self._stop = threading.Event()
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(self.doc)))
        self._subs = [
            self.session.declare_subscriber(self.keys.key(Signal.SUPERVISOR_EVENTS), self._on_event),
            self.session.declare_subscriber(self.keys.key(Signal.SUPERVISOR_MODE), self._on_mode),
            self.session.declare_subscriber(self.keys.key(Signal.NAV_STATE), self._on_nav),
        ]
        self._operator = threading.Thread(target=self._operate, name="operator", daemon=True)
        self._operator.start()

    def _on_event(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Exception):
            event = m.decode(sample.payload.to_bytes(), m.SupervisorEvent)
            if event.kind == "mode":
                with self._lock:
                    self._switches.append((event.stamp, time.time(), dict(event.detail)))

    def _on_mode(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Exception):
            self.mode = m.decode(sample.payload.to_bytes(), m.SupervisorMode)

    def _on_nav(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Exception):
            nav = m.decode(sample.payload.to_bytes(), m.NavState)
            self.nav = nav
            if nav.done and self.done_at is None:
                self.done_at = time.time()

    def is_auto(self) -> bool:
        return self.mode is not None and self.mode.mode is m.Mode.AUTO

    def _ask(self) -> bool:
        payload = m.encode(m.EngageRequest(mode=m.Mode.AUTO, requester="test_compose_docker"))
        for reply in self.session.get(self.keys.key(Signal.SUPERVISOR_ENGAGE), payload=payload, timeout=1.0):
            if reply.ok is None:
                continue
            with contextlib.suppress(Exception):
                answer = m.decode(reply.ok.payload.to_bytes(), m.EngageReply)
                self.last_reply = answer.reason
                if answer.accepted:
                    self.accepted.append(time.time())
                    return True
        return False

    def _operate(self) -> None:
        while not self._stop.is_set():
            if self.want_auto and self.done_at is None and not self.is_auto():
                if self._ask():
                    self._stop.wait(0.5)  # the 10 Hz mode samples catch up
                else:
                    self._stop.wait(0.3)
                continue
            self._stop.wait(0.05)

    def engage(self, timeout_s: float = ENGAGE_TIMEOUT_S) -> float:
        """Let the operator engage; the time.time() of the accepted request."""
        since = len(self.accepted)
        self.want_auto = True
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if len(self.accepted) > since:
                return self.accepted[since]
            time.sleep(0.05)
        raise AssertionError(f"auto not engaged within {timeout_s:.0f} s (last reply: {self.last_reply})")

    def switches_out_of_auto(self, since: float) -> list[tuple[float, float, str]]:
        """(stamp, received, reason) of every switch out of auto stamped after ``since``."""
        with self._lock:
            return [(st, rx, str(d.get("reason"))) for st, rx, d in self._switches
                    if d.get("from") == "auto" and st >= since]

    def manual_after(self, t0: float, timeout_s: float = 10.0) -> tuple[float, float, str]:
        """The supervisor's first switch out of auto stamped after ``t0`` (its event
        is never downsampled): (event stamp, receipt here, reason)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = self.switches_out_of_auto(t0 - 0.05)
            if found:
                return found[0]
            time.sleep(0.01)
        raise AssertionError(f"no switch out of auto within {timeout_s:.0f} s of the kill")

    def close(self) -> None:
        self._stop.set()
        self._operator.join(timeout=5)
        self.session.close()


def monitor_once(laptop_file: Path, endpoint: str, vehicle: str) -> dict[str, Any]:
    """The laptop-side tool, as a user runs it."""
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "monitor", "--once", "--json", "--zenoh-config",
                           str(laptop_file), "--connect", endpoint, "--vehicle", vehicle, "--timeout", "5"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def follow(laptop: Laptop, laptop_file: Path, endpoint: str, vehicle: str, seconds: float, *,
           until_done: bool) -> dict[str, Any]:
    """Follow the mission with ``rowpilot monitor --once --json`` for ``seconds``,
    or until it is complete."""
    deadline = time.monotonic() + seconds
    snap: dict[str, Any] = {}
    while time.monotonic() < deadline:
        snap = monitor_once(laptop_file, endpoint, vehicle)
        if (snap.get("nav") or {}).get("done") or laptop.done_at is not None:
            return snap
        # A snapshot every few seconds: each is a Python process (0.3-0.5 s of
        # CPU), and the vehicle's services need the CPU more.
        end = min(deadline, time.monotonic() + 3.0)
        while laptop.done_at is None and time.monotonic() < end:
            time.sleep(0.1)
    if until_done:
        raise AssertionError(f"mission not complete after {seconds:.0f} s (last engage reply: "
                             f"{laptop.last_reply}): {json.dumps(snap)[:3000]}")
    return snap


# -- the runs ------------------------------------------------------------------------------


def _kill_and_measure(laptop: Laptop, compose: Compose, how: str) -> dict[str, Any]:
    """Kill the navigator container ``how`` ("docker kill" or "crash"); the
    latency to manual from just before the kill (an upper bound)."""
    before = compose.inspect("navigator")
    assert before["State"]["Running"], before["State"]
    laptop.want_auto = False  # the operator waits while the test kills
    deadline = time.monotonic() + 30.0
    while not laptop.is_auto():  # kill in auto, after any trip of the load
        assert time.monotonic() < deadline, f"not in auto before the kill ({laptop.last_reply})"
        laptop.want_auto = True
        time.sleep(0.05)
    laptop.want_auto = False
    t_kill = time.time()
    if how == "docker kill":
        status, body = compose.engine.api("POST", f"/containers/{before['Id']}/kill")
        assert status == 204, (status, body)
    else:  # the process dies as in a crash: SIGKILL from outside, not an operator's stop
        os.kill(before["State"]["Pid"], signal.SIGKILL)
    stamp, received, reason = laptop.manual_after(t_kill)
    hit = {"how": how, "t_kill": t_kill, "reason": reason, "restarts_before": before["RestartCount"]}
    if how == "docker kill":
        # From the request, the engine's own path (dockerd, containerd, the shim)
        # counts too, which a starved CPU stretches; from the engine's "kill"
        # event, the moment it signalled the process, only rowpilot's does.
        time.sleep(0.5)
        events = compose.engine.events(before["Id"], t_kill - 1.0, time.time())
        signalled = [e["timeNano"] / 1e9 for e in events if e.get("Action") == "kill"]
        assert signalled, events
        hit["request_to_manual_s"] = round(stamp - t_kill, 3)
        t_kill = signalled[0]
    hit["manual_after_s"] = round(stamp - t_kill, 3)
    hit["seen_on_laptop_after_s"] = round(received - t_kill, 3)
    return hit


def _wait_running_again(compose: Compose, restarts_before: int, timeout_s: float = 60.0) -> float:
    t0 = time.monotonic()
    doc: dict[str, Any] = {}
    while time.monotonic() - t0 < timeout_s:
        doc = compose.inspect("navigator")
        if doc["State"]["Running"] and doc["RestartCount"] > restarts_before:
            return time.monotonic() - t0
        time.sleep(0.02)
    raise AssertionError(f"the navigator container was not restarted: {doc.get('State')}")


def run_mission(engine: de.Engine, tmp: Path, profile: Profile, *, kills: bool) -> dict[str, Any]:
    figures: dict[str, Any] = {"vehicle": profile.vehicle_file}
    with compose_run(engine, tmp, profile) as (compose, laptop_file, endpoint):
        t_up = time.time()
        compose("up", "-d", "--no-build", *profile.services, timeout=HEALTHY_TIMEOUT_S + 120)
        figures["up_returned_s"] = round(time.time() - t_up, 1)
        compose.wait_healthy()
        figures["healthy_s"] = round(time.time() - t_up, 1)
        laptop = Laptop(json5.loads(laptop_file.read_text()), profile.vehicle_id)
        try:
            engaged = laptop.engage()
            figures["up_to_engaged_s"] = round(engaged - t_up, 1)
            first = monitor_once(laptop_file, endpoint, profile.vehicle_id)
            assert all(first["services"].get(s) for s in profile.services if s != "router"), first["services"]
            kill_times = []
            if kills:
                interruptions = []
                for how in ("docker kill", "crash"):
                    follow(laptop, laptop_file, endpoint, profile.vehicle_id, 8.0, until_done=False)
                    hit = _kill_and_measure(laptop, compose, how)
                    kill_times.append(hit.pop("t_kill"))
                    t_back = time.monotonic()
                    if how == "docker kill":
                        # An operator's kill: Docker does not apply the restart policy
                        # (docker-kill(1)); the container stays down until started.
                        time.sleep(1.0)
                        state = compose.inspect("navigator")
                        assert not state["State"]["Running"], state["State"]
                        assert state["RestartCount"] == hit["restarts_before"], state["RestartCount"]
                        # What `docker-compose start navigator` does, through the API
                        # (milliseconds, where the compose command takes a second or
                        # more: the vehicle drives on in manual meanwhile).
                        status, body = engine.api("POST", f"/containers/{state['Id']}/start")
                        assert status == 204, (status, body)
                        hit["back_by"] = "docker start"
                    else:
                        hit["restarted_by_policy_after_s"] = round(
                            _wait_running_again(compose, hit["restarts_before"]), 2)
                        hit["back_by"] = "restart policy"
                    laptop.engage()
                    hit["re_engaged_after_s"] = round(time.monotonic() - t_back, 1)
                    interruptions.append(hit)
                figures["kills"] = interruptions
            else:
                laptop.want_auto = True
            follow(laptop, laptop_file, endpoint, profile.vehicle_id, profile.mission_timeout_s, until_done=True)
            snap = monitor_once(laptop_file, endpoint, profile.vehicle_id)
            assert snap["nav"]["done"] is True, snap
            assert laptop.done_at is not None
            figures["mission_s"] = round(laptop.done_at - engaged, 1)
            trips = [(st, r) for st, _rx, r in laptop.switches_out_of_auto(engaged)
                     if st < laptop.done_at and not any(0 <= st - k < 2.0 for k in kill_times)
                     and "MISSION" not in r.upper()]
            figures["unplanned_trips"] = len(trips)
            figures["unplanned_trip_causes"] = sorted({r.split(":")[1].strip() if ":" in r else r for _s, r in trips})
            figures["engagements"] = len(laptop.accepted)
            figures["decode_errors"] = snap["decode_errors"]
            # The shared volumes as the services left them: the grant key made once
            # by whichever holder started first, 0600 in a 0700 folder, uid 10001,
            # the same file in the supervisor's and a bridge's container; the
            # supervisor's event log on the state volume.
            holders = [s for s in profile.services if s in ("supervisor", "steering", "bridge-serial", "bridge-can")]
            seen = set()
            for holder in holders:
                out = engine.docker("exec", compose.container(holder), "sh", "-c",
                                    "stat -c '%a %u' /var/lib/rowpilot/keys /var/lib/rowpilot/keys/grant.key && "
                                    "cat /var/lib/rowpilot/keys/grant.key | sha256sum", timeout=60).stdout.split()
                assert out[:4] == ["700", str(APP_UID), "600", str(APP_UID)], (holder, out)
                seen.add(out[4])
            assert len(seen) == 1, "the key holders do not share one key"
            log = engine.docker("exec", compose.container("supervisor"), "sh", "-c",
                                "stat -c '%u' /var/lib/rowpilot/events.jsonl && wc -l < /var/lib/rowpilot/events.jsonl",
                                timeout=60).stdout.split()
            assert log[0] == str(APP_UID) and int(log[1]) > 0, log
            figures["event_log_lines"] = int(log[1])
            # Every container still healthy at the end (the restarted one too).
            assert set(compose.health().values()) == {"healthy"}, compose.health()
        finally:
            laptop.close()
    return figures


def _report(name: str, figures: dict[str, Any]) -> None:
    FIGURES[name] = figures
    print(f"\n{name}: {json.dumps(figures)}")
    print(f"images: {json.dumps({k: v for k, v in FIGURES.items() if not isinstance(v, dict)})}")
    out = os.environ.get("ROWPILOT_DOCKER_FIGURES")
    if out:
        Path(out).write_text(json.dumps(FIGURES, indent=2) + "\n")


def test_tracked_sprayer_in_containers(engine, image, tmp_path):
    figures = run_mission(engine, tmp_path, TRACKED, kills=True)
    _report("tracked", figures)
    for hit in figures["kills"]:
        assert hit["manual_after_s"] < MANUAL_WITHIN_S, hit


def test_wheeled_tractor_in_containers(engine, image, tmp_path):
    _report("wheeled", run_mission(engine, tmp_path, WHEELED, kills=False))
