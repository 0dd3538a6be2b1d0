"""deploy/: the compose file, the systemd units, the Zenoh configs and the health
check, checked against the real CLI and run as real local processes.

No Docker engine runs here. ``docker-compose config`` validates and normalises
deploy/docker-compose.yml; then every service's command and healthcheck run as
local processes, with the container paths mapped into a temporary directory and
the router's address mapped to a fresh loopback port, which proves the commands,
options, file paths and the device sharing right. Commands whose module has not
landed yet are checked by the parser only (their common options).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import os
import queue
import re
import shlex
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import json5
import pytest
import zenoh

from conftest import REPO, free_port, zenoh_config
from rowpilot.protocol.keys import KeySpace, Signal, keyexpr_intersects
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services import health
from rowpilot.cli import build_parser
from rowpilot.demo.scenario import DemoScenario
from rowpilot.services.navigator.mission import save_mission
from rowpilot.services.runtime.config import ZenohSettings, load_vehicle_config

DEPLOY = REPO / "deploy"
COMPOSE_FILE = DEPLOY / "docker-compose.yml"
SYSTEMD = DEPLOY / "systemd"
ZENOH_DIR = DEPLOY / "zenoh"
VEHICLES = DEPLOY / "vehicles"
COMPOSE_SERVICES = {"router", "sim", "gnss", "compass", "navigator", "steering", "bridge-serial", "bridge-can",
                    "supervisor"}
DEVICE_READERS = {"gnss", "compass", "bridge-serial", "bridge-can"}

ROUTER_PORT_IN_CONTAINERS = 7447
ENDPOINT_RE = re.compile(r"\b(tcp|tls)/([A-Za-z0-9_.\-]+):(\d+)")
WAIT_S = 30.0


# -- docker-compose --------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose_exe() -> str:
    exe = shutil.which("docker-compose")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is not installed: CI must `apt-get install docker-compose` (.ci/run)")
        pytest.skip("docker-compose is not installed here (CI installs it)")
    return exe


def _compose_env(**overrides: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ROWPILOT_", "COMPOSE_"))}
    env.update(overrides)
    return env


def _yaml_to_dict(text: str, exe: str) -> dict[str, Any]:
    """PyYAML if the venv has it; else the YAML library docker-compose itself runs
    on (Debian's docker-compose is a Python program over python3-yaml)."""
    try:
        import yaml  # noqa: PLC0415 - optional
    except ImportError:
        yaml = None
    if yaml is not None:
        return yaml.safe_load(text)
    with open(exe, "rb") as f:
        first = f.readline()
    if first.startswith(b"#!") and b"python" in first:
        interpreter = first[2:].decode().strip().split()[0]
        out = subprocess.run([interpreter, "-c", "import json, sys, yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)"],
                             input=text, capture_output=True, text=True, check=True, timeout=60)
        return json.loads(out.stdout)
    raise AssertionError("no YAML parser: install PyYAML in the venv")


def compose_config(exe: str, **env: str) -> dict[str, Any]:
    """The normalised compose file (anchors merged, variables interpolated)."""
    proc = subprocess.run([exe, "-f", str(COMPOSE_FILE), "config"], env=_compose_env(**env),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    if not proc.stdout.lstrip().startswith("{"):
        return _yaml_to_dict(proc.stdout, exe)
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def compose(compose_exe) -> dict[str, Any]:
    return compose_config(compose_exe)


@pytest.fixture(scope="module")
def compose_tractor(compose_exe) -> dict[str, Any]:
    return compose_config(compose_exe, ROWPILOT_VEHICLE="tractor")


def command_argv(value: str | list[str]) -> list[str]:
    # Compose splits a string command like a POSIX shell word list (no shell runs).
    return shlex.split(value) if isinstance(value, str) else list(value)


def healthcheck_argv(test: str | list[str]) -> list[str]:
    if isinstance(test, str):
        argv = shlex.split(test)  # CMD-SHELL: keep it to plain words
        assert not set("|&;<>$`") & set(test), test
        return argv
    if test[0] == "CMD":
        return list(test[1:])
    assert test[0] == "CMD-SHELL", test
    return shlex.split(test[1])


def test_compose_file_is_valid(compose_exe):
    proc = subprocess.run([compose_exe, "-f", str(COMPOSE_FILE), "config", "-q"], env=_compose_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_compose_layout(compose, compose_tractor):
    services = compose["services"]
    assert set(services) == COMPOSE_SERVICES
    for name, svc in services.items():
        argv = command_argv(svc["command"])
        assert argv[:2] == ["rowpilot", name], argv
        assert "healthcheck" in svc, name
        assert set(svc["networks"]) == {"rowpilot"}
        if name != "router":
            assert argv[argv.index("--connect") + 1] == f"tcp/router:{ROUTER_PORT_IN_CONTAINERS}", name
            assert svc["depends_on"]["router"]["condition"] == "service_healthy"
        # The router runs the IPC's file; every other container logs in as its own
        # user, with its own client file (as on the IPC), multicast scouting off.
        zenoh_file = argv[argv.index("--zenoh-config") + 1]
        if name == "router":
            assert zenoh_file == "/etc/rowpilot/zenoh/router-ipc.json5"
            doc = json5.loads((ZENOH_DIR / "router-ipc.json5").read_text())
        else:
            assert zenoh_file == f"/opt/rowpilot/deploy/zenoh/clients/{name}.json5"
            doc = json5.loads((REPO / zenoh_file.removeprefix("/opt/rowpilot/")).read_text())
            assert doc["transport"]["auth"]["usrpwd"]["user"] == name
        assert doc["scouting"]["multicast"]["enabled"] is False
    # The sim's devices reach the readers: one device directory, one devpts instance.
    sim_volumes = set(services["sim"]["volumes"])
    for reader in DEVICE_READERS:
        assert services[reader]["depends_on"]["sim"]["condition"] == "service_healthy"
        mounts = {v.split(":")[0]: v.split(":")[1] for v in services[reader]["volumes"]}
        mounts.pop("keys", None)  # the bridges also hold the grant key (below)
        assert mounts == {"devices": "/run/rowpilot/devices", "ptys": "/dev/pts"}, reader
    assert {"devices:/run/rowpilot/devices:rw", "ptys:/dev/pts:rw"} <= sim_volumes
    # The grant key is shared by exactly the supervisor, steering and the bridges.
    holders = {name for name, svc in services.items()
               if any(v.split(":")[0] == "keys" for v in svc.get("volumes", []))}
    assert holders == {"supervisor", "steering", "bridge-serial", "bridge-can"}, holders
    assert compose["volumes"]["ptys"]["driver_opts"]["type"] == "devpts"
    # The navigator's mission comes from the host, through its missions volume.
    nav = services["navigator"]
    mission = command_argv(nav["command"])[command_argv(nav["command"]).index("--mission") + 1]
    assert any(mission.startswith(v.split(":")[1] + "/") for v in nav["volumes"]), mission
    # The tractor: same file, its own vehicle config, the CAN bridge profile.
    tractor = compose_tractor["services"]
    assert "/opt/rowpilot/deploy/vehicles/tractor.toml" in command_argv(tractor["bridge-can"]["command"])
    assert tractor["bridge-can"]["profiles"] == ["wheeled"]


def test_image_provides_every_path_compose_uses(compose, compose_tractor):
    dockerfile = (DEPLOY / "Dockerfile").read_text()
    for config in (compose, compose_tractor):
        for svc in config["services"].values():
            mounted = tuple(v.split(":")[1] for v in svc.get("volumes", []))
            for arg in command_argv(svc["command"]) + healthcheck_argv(svc["healthcheck"]["test"]):
                if mounted and arg.startswith(mounted):
                    continue  # provided by a volume, not the image
                if arg.startswith("/opt/rowpilot/"):
                    assert (REPO / arg.removeprefix("/opt/rowpilot/")).is_file(), arg
                elif arg.startswith("/etc/rowpilot/zenoh/"):
                    name = arg.removeprefix("/etc/rowpilot/zenoh/")
                    assert f"deploy/zenoh/{name}" in dockerfile, f"the Dockerfile does not install {name}"
    for copied in re.findall(r"^COPY (?!--from=)(\S+) ", dockerfile, flags=re.M):
        assert (REPO / copied).exists(), copied


def test_every_deploy_file_the_dockerfile_names_exists():
    dockerfile = (DEPLOY / "Dockerfile").read_text()
    named = set(re.findall(r"\bdeploy/[\w./-]+", dockerfile))
    assert named and not [n for n in sorted(named) if not (REPO / n).exists()]


def parse_rowpilot(argv: list[str]) -> Any:
    """Parse a ``rowpilot ...`` argv with the real CLI parser."""
    parser = build_parser()
    try:
        return parser.parse_args(argv[1:])
    except SystemExit as err:
        raise AssertionError(f"rowpilot does not accept {shlex.join(argv)}") from err


def test_every_compose_command_and_healthcheck_parses(compose):
    for name, svc in compose["services"].items():
        args = parse_rowpilot(command_argv(svc["command"]))
        check = healthcheck_argv(svc["healthcheck"]["test"])
        assert check[:3] == ["python", "-m", "rowpilot.services.health"], check
        hargs = health.build_parser().parse_args(check[3:])
        assert hargs.service == name
        # The check logs in as the service it checks (the router's as the
        # read-only "router" user), for the same vehicle.
        assert hargs.config == args.config
        assert hargs.zenoh_config == f"/opt/rowpilot/deploy/zenoh/clients/{name}.json5"
        if name != "router":
            assert hargs.zenoh_config == args.zenoh_config
        assert hargs.require_diag


# -- the compose services as local processes --------------------------------------------


@dataclass
class Localizer:
    """Maps container paths and addresses to this machine: files into ``root``,
    the router to 127.0.0.1:``port``. Text files named on a command line (vehicle
    TOML, Zenoh JSON5) are copied with the same mapping applied to their text."""

    root: Path
    port: int
    spare_port: int
    copies: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for d in ("devices", "state", "files", "missions"):
            (self.root / d).mkdir(parents=True, exist_ok=True)

    @property
    def prefixes(self) -> dict[str, str]:
        return {
            "/opt/rowpilot/": f"{REPO}/",
            "/etc/rowpilot/zenoh/": f"{ZENOH_DIR}/",
            "/etc/rowpilot/missions": str(self.root / "missions"),
            "/run/rowpilot/devices": str(self.root / "devices"),
            "/var/lib/rowpilot": str(self.root / "state"),
        }

    def _endpoint(self, match: re.Match) -> str:
        proto, host, port = match.groups()
        if int(port) == ROUTER_PORT_IN_CONTAINERS:
            assert host in {"router", "0.0.0.0", "127.0.0.1", "localhost"}, match.group(0)
            return f"{proto}/127.0.0.1:{self.port}"
        return f"{proto}/127.0.0.1:{self.spare_port}"  # e.g. the field link: never dialled

    def text(self, value: str) -> str:
        for old, new in self.prefixes.items():
            value = value.replace(old, new)
        return ENDPOINT_RE.sub(self._endpoint, value)

    def arg(self, value: str) -> str:
        mapped = self.text(value)
        if mapped != value and mapped.endswith((".toml", ".json5")):
            if mapped not in self.copies:
                source = Path(mapped)
                copy = self.root / "files" / source.name
                copy.write_text(self.text(source.read_text(encoding="utf-8")), encoding="utf-8")
                self.copies[mapped] = str(copy)
            return self.copies[mapped]
        return mapped

    def argv(self, argv: list[str]) -> list[str]:
        out = [self.arg(a) for a in argv]
        for a in out:
            for _proto, host, _port in ENDPOINT_RE.findall(a):
                assert host == "127.0.0.1", a
        return out


def _wait_healthy(argv: list[str], env: dict[str, str], service: subprocess.Popen) -> None:
    """Run the healthcheck until it passes, as compose does; give up early if the
    service's own process has died."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        assert service.poll() is None, f"the service exited with {service.returncode}"
        proc = subprocess.run(argv, env=env, cwd=REPO, capture_output=True, text=True, timeout=WAIT_S)
        if proc.returncode == 0:
            return
        assert proc.returncode == health.EXIT_UNHEALTHY, proc.stderr
    raise AssertionError(f"never healthy: {shlex.join(argv)}")


def expect_data_from_devices(loc: Localizer) -> None:
    """gnss/fix, compass/attitude and steer/status of the tracked sprayer arrive:
    sim -> pty -> stable symlink -> reader -> Zenoh, end to end."""
    keys = KeySpace(load_vehicle_config(VEHICLES / "orchard-sprayer.toml").id)
    wanted = {keys.key(s) for s in (Signal.GNSS_FIX, Signal.COMPASS_ATTITUDE, Signal.STEER_STATUS)}
    doc = json5.loads(Path(loc.arg("/opt/rowpilot/deploy/zenoh/clients/router.json5")).read_text())
    seen: queue.Queue = queue.Queue()
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))
    try:
        session.declare_subscriber(keys.everything(), lambda s: seen.put(str(s.key_expr)))
        got: set[str] = set()
        deadline = time.monotonic() + WAIT_S
        while not wanted <= got:
            assert time.monotonic() < deadline, f"no data on {wanted - got}"
            got.add(seen.get(timeout=WAIT_S))
    finally:
        session.close()


def test_compose_services_run_as_local_processes(compose, compose_tractor, processes, tmp_path):
    """Every service of the default set (tracked sprayer) and of the wheeled
    profile (the CAN bridge, with the tractor's config) against one router. All
    start at once: clients retry until the router answers and readers reopen
    their devices until the sim has made them, as they would in compose."""
    loc = Localizer(tmp_path, free_port(), free_port())
    replay = {n: s for n, s in compose["services"].items() if not s.get("profiles")}
    replay.update({n: s for n, s in compose_tractor["services"].items() if s.get("profiles")})
    # The operator's mission, as the missions volume would hold it (the demo's).
    save_mission(DemoScenario.default(VehicleKind.TRACKED).mission(), tmp_path / "missions" / "mission.json")
    running: dict[str, tuple[subprocess.Popen, list[str], dict[str, str]]] = {}
    for name, svc in replay.items():
        env = dict(os.environ, **{k: str(v) for k, v in (svc.get("environment") or {}).items()})
        argv = loc.argv(command_argv(svc["command"]))
        with open(tmp_path / f"{name}.log", "w") as log:
            proc = processes.start([sys.executable, "-m", "rowpilot", *argv[1:]], env=env, cwd=REPO,
                                   stdout=subprocess.DEVNULL, stderr=log)
        check = loc.argv(healthcheck_argv(svc["healthcheck"]["test"]))
        running[name] = (proc, [sys.executable, *check[1:]], env)

    def log_of(name: str) -> str:
        return (tmp_path / f"{name}.log").read_text()

    with concurrent.futures.ThreadPoolExecutor(max_workers=len(running)) as pool:
        futures = {n: pool.submit(_wait_healthy, argv, env, proc) for n, (proc, argv, env) in running.items()}
        for name, fut in futures.items():
            try:
                fut.result()
            except AssertionError as err:
                raise AssertionError(f"{name}: {err}\n{log_of(name)}") from err
    # The readers found the sim's devices where their commands look: data flows.
    expect_data_from_devices(loc)
    # SIGTERM: every service undeclares its token, closes Zenoh and exits 0.
    for proc, _argv, _env in running.values():
        proc.send_signal(signal.SIGTERM)
    for name, (proc, _argv, _env) in running.items():
        assert proc.wait(timeout=WAIT_S) == 0, (name, log_of(name))


# -- the health check against an in-process router --------------------------------------


def _query(endpoint: str, service: str, *, require_diag: bool = False, timeout_s: float = 2.0) -> health.HealthQuery:
    return health.HealthQuery("hc1", service, ZenohSettings(connect=(endpoint,)), timeout_s, require_diag)


async def test_health_verdicts(router_endpoint):
    keys = KeySpace("hc1")
    session = zenoh.open(zenoh_config("client", connect=[router_endpoint]))
    try:
        token = session.liveliness().declare_token(keys.health("alive"))
        assert await health.check(_query(router_endpoint, "alive")) is health.Verdict.HEALTHY
        assert await health.check(_query(router_endpoint, "dead", timeout_s=0.3)) is health.Verdict.NO_TOKEN
        # A token but no diagnostics: the loop of that service is not turning.
        assert (await health.check(_query(router_endpoint, "alive", require_diag=True, timeout_s=0.3))
                is health.Verdict.NO_DIAGNOSTICS)
        publisher = session.declare_publisher(keys.diagnostics("alive"))

        async def report() -> None:
            while True:
                publisher.put(b"{}")
                await asyncio.sleep(0.05)

        reporter = asyncio.create_task(report())
        try:
            assert await health.check(_query(router_endpoint, "alive", require_diag=True)) is health.Verdict.HEALTHY
        finally:
            reporter.cancel()
        token.undeclare()
    finally:
        session.close()
    dead_router = f"tcp/127.0.0.1:{free_port()}"
    assert await health.check(_query(dead_router, "alive", timeout_s=0.3)) is health.Verdict.UNREACHABLE


def test_health_usage_errors(tmp_path):
    with pytest.raises(SystemExit) as info:
        health.main(["--service", "gnss"])  # neither --vehicle nor --config
    assert info.value.code == health.EXIT_USAGE
    assert health.main(["--vehicle", "bad/id", "--service", "gnss"]) == health.EXIT_USAGE
    assert health.main(["--config", str(tmp_path / "missing.toml"), "--service", "gnss"]) == health.EXIT_USAGE


# -- systemd ------------------------------------------------------------------------------


def unit_file(path: Path) -> dict[str, dict[str, list[str]]]:
    """A systemd unit as {section: {key: [values]}} (continuation lines joined)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] = {}
    logical = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not logical and (not line or line.startswith(("#", ";"))):
            continue
        if line.endswith("\\"):
            logical += line[:-1] + " "
            continue
        line, logical = logical + line, ""
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
        else:
            key, _, value = line.partition("=")
            current.setdefault(key.strip(), []).append(value.strip())
    return sections


def test_systemd_units_verify():
    units = sorted(p for p in SYSTEMD.iterdir() if p.suffix in (".service", ".target", ".timer"))
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, units)],
                          capture_output=True, text=True, timeout=120, cwd=SYSTEMD)
    # The venv is not installed here; anything else systemd says is a defect.
    complaints = [line for line in (proc.stdout + proc.stderr).splitlines()
                  if line.strip() and not re.search(r"Command /opt/rowpilot/\.venv/bin/\w+ is not executable", line)]
    assert complaints == []


def _vehicle_services() -> set[str]:
    return {s for p in VEHICLES.glob("*.toml") for s in load_vehicle_config(p).launch.services}


def test_systemd_services_restart_and_parse():
    for path in SYSTEMD.glob("rowpilot*.service"):
        svc = unit_file(path)["Service"]
        if svc.get("Type") == ["oneshot"]:
            continue
        assert svc["Restart"] == ["on-failure"] and svc["RestartSec"], path.name
        # A watchdog only where the process notifies: rowpilot does not call sd_notify.
        assert "WatchdogSec" not in svc, path.name
    template = unit_file(SYSTEMD / "rowpilot@.service")["Service"]["ExecStart"][0]
    for service in _vehicle_services():
        argv = shlex.split(template.replace("%i", service))
        assert argv[0] == "/opt/rowpilot/.venv/bin/rowpilot"
        args = parse_rowpilot(["rowpilot", *argv[1:]])
        assert args.config == "/etc/rowpilot/vehicle.toml"
        # Each unit logs in as its own service, with its own client file.
        assert args.zenoh_config == f"/etc/rowpilot/zenoh/clients/{service}.json5"
        assert (ZENOH_DIR / "clients" / f"{service}.json5").is_file(), service
    router = shlex.split(unit_file(SYSTEMD / "rowpilot-router.service")["Service"]["ExecStart"][0])
    rargs = parse_rowpilot(["rowpilot", *router[1:]])
    # --listen replaces the file's endpoints: the unit must name the same ones.
    router_doc = json5.loads((ZENOH_DIR / "router-ipc.json5").read_text())
    assert rargs.listen == router_doc["listen"]["endpoints"]
    check = unit_file(SYSTEMD / "rowpilot-health@.service")["Service"]["ExecStart"][0]
    hargv = shlex.split(check.replace("%i", "gnss"))
    assert hargv[1:3] == ["-m", "rowpilot.services.health"]
    hargs = health.build_parser().parse_args(hargv[3:])
    assert (hargs.service, hargs.require_diag) == ("gnss", True)
    assert hargs.zenoh_config == "/etc/rowpilot/zenoh/clients/gnss.json5"
    # The skip condition asks the router with the read-only "router" login.
    condition = unit_file(SYSTEMD / "rowpilot-health@.service")["Service"]["ExecCondition"][0]
    assert "--zenoh-config /etc/rowpilot/zenoh/clients/router.json5" in condition
    assert "service-client" not in condition


# -- Zenoh files ---------------------------------------------------------------------------


IPC_USERS = {"router", "gnss", "compass", "navigator", "steering", "bridge-can", "bridge-serial", "supervisor",
             "recorder", "sim"}
# Who alone may put each key (docs/security.md; tests/test_access_control.py
# enforces the same table on real routers).
OWNED_KEYS = {
    "rowpilot/v/supervisor/mode": {"supervisor"},
    "rowpilot/v/supervisor/alarm": {"supervisor"},
    "rowpilot/v/supervisor/events": {"supervisor"},
    "rowpilot/v/supervisor/line_shift": {"supervisor"},
    "rowpilot/v/steer/command": {"steering"},
    "rowpilot/v/steer/status": {"bridge-can", "bridge-serial"},
    "rowpilot/v/nav/steer_request": {"navigator"},
    "rowpilot/v/nav/state": {"navigator"},
    "rowpilot/v/gnss/fix": {"gnss"},
    "rowpilot/v/compass/attitude": {"compass"},
}


def _acl() -> dict[str, Any]:
    return json5.loads((ZENOH_DIR / "router-ipc.json5").read_text())["access_control"]


def _policy_rules(acl: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """{subject id: the rules of its policies}."""
    rules = {r["id"]: r for r in acl["rules"]}
    out: dict[str, list[dict[str, Any]]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            out.setdefault(subject, []).extend(rules[r] for r in policy["rules"])
    return out


def _allowed_keys(rules: list[dict[str, Any]], message: str, flow: str = "ingress") -> list[str]:
    return [k for r in rules if r["permission"] == "allow" and message in r["messages"]
            and flow in r.get("flows", ["ingress", "egress"]) for k in r["key_exprs"]]


def test_zenoh_files_are_consistent():
    docs = {p.relative_to(ZENOH_DIR).as_posix(): json5.loads(p.read_text()) for p in ZENOH_DIR.rglob("*.json5")}
    assert set(docs) == {"router-ipc.json5", "laptop-client.json5"} | {f"clients/{u}.json5" for u in IPC_USERS}
    for name, doc in docs.items():
        assert doc["scouting"]["multicast"]["enabled"] is False, name
        zenoh.Config.from_json5(json.dumps(doc))  # Zenoh accepts it
    lines = [line for line in (ZENOH_DIR / "users.txt").read_text().splitlines() if line]
    users = dict(line.split(":", 1) for line in lines)
    assert len(users) == len(lines)  # one line per user
    assert set(users) == IPC_USERS | {"monitor"}
    # Every user has its own password; each client file holds its user's.
    assert len(set(users.values())) == len(users)
    for name, doc in docs.items():
        if name == "router-ipc.json5":
            continue
        cred = doc["transport"]["auth"]["usrpwd"]
        if name.startswith("clients/"):
            assert cred["user"] == Path(name).stem, name
        assert users[cred["user"]] == cred["password"], name
    # The service clients differ in their login only.
    def without_login(doc: dict[str, Any]) -> str:
        doc = json.loads(json.dumps(doc))
        del doc["transport"]["auth"]["usrpwd"]
        return json.dumps(doc, sort_keys=True)
    assert len({without_login(d) for n, d in docs.items() if n.startswith("clients/")}) == 1
    # The shipped passwords say they are examples.
    assert all("CHANGE-ME" in pw for pw in users.values())
    acl = docs["router-ipc.json5"]["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    named = [u for s in acl["subjects"] for u in s.get("usernames", [])]
    assert sorted(named) == sorted(users)


def test_acl_gives_each_user_one_subject_on_its_own_link():
    """Zenoh allows a message if ANY subject the link matches allows it, and a deny
    beats an allow only within one subject's policies: so one subject per user,
    bound to its link, in exactly one policy."""
    acl = _acl()
    for subject in acl["subjects"]:
        assert set(subject) == {"id", "usernames", "link_protocols"}, subject
        assert len(subject["usernames"]) == 1, subject
        user = subject["usernames"][0]
        assert subject["link_protocols"] == (["tls"] if user == "monitor" else ["tcp"]), subject
    in_policies = [s for p in acl["policies"] for s in p["subjects"]]
    assert sorted(in_policies) == sorted(s["id"] for s in acl["subjects"])
    # Every field-link (tls) role carries the never-rules in its own policy.
    tls_subjects = {s["id"] for s in acl["subjects"] if "tls" in s["link_protocols"]}
    for policy in acl["policies"]:
        if tls_subjects & set(policy["subjects"]):
            assert {"remote-never-commands", "remote-never-impersonates"} <= set(policy["rules"]), policy["id"]


def test_acl_owned_keys_tokens_and_queryables():
    """The table of router-ipc.json5's header, read from its rules: no policy but
    the owner's allows a put that could reach an owned key; each service declares
    its own health token only; only the supervisor serves (supervisor/engage) and
    only the laptop asks. (The "router" login, which cannot be fenced on a real
    router because it may put nothing, is checked here: read rules only.)"""
    acl = _acl()
    by_subject = _policy_rules(acl)
    user_of = {s["id"]: s["usernames"][0] for s in acl["subjects"]}
    for key, owners in OWNED_KEYS.items():
        putters = {user_of[s] for s, rules in by_subject.items()
                   if any(keyexpr_intersects(k, key) for k in _allowed_keys(rules, "put"))}
        assert putters == owners, key
    for subject, rules in by_subject.items():
        user = user_of[subject]
        tokens = _allowed_keys(rules, "liveliness_token")
        queryables = _allowed_keys(rules, "declare_queryable")
        queries = _allowed_keys(rules, "query")
        if user in ("monitor", "router"):
            assert tokens == [] and queryables == [], user
        else:
            assert tokens == [f"rowpilot/*/health/{user}"], user
            assert f"rowpilot/*/diag/{user}" in _allowed_keys(rules, "put"), user
        asked = ["rowpilot/*/supervisor/engage", "rowpilot/*/supervisor/nudge"]
        assert queryables == (asked if user == "supervisor" else []), user
        assert queries == (asked if user == "monitor" else []), user
        for other in IPC_USERS - {user}:
            assert not any(keyexpr_intersects(k, f"rowpilot/v/diag/{other}") for k in _allowed_keys(rules, "put"))
    assert [r["id"] for r in by_subject["router"]] == ["ipc-read", "ipc-receive"]


# -- the field-link firewall (deploy/zenoh/field-link.nft) -------------------------------------

FIREWALL = ZENOH_DIR / "field-link.nft"


def _in_netns(script: str) -> subprocess.CompletedProcess:
    """``script`` (sh) in a network namespace of its own, loopback only: nothing of
    this machine's firewall or network is touched."""
    return subprocess.run(["unshare", "--net", "sh", "-c", f"ip link set lo up && {script}"],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def netns() -> None:
    if not all(shutil.which(t) for t in ("unshare", "nft", "ip")):
        pytest.skip("needs unshare, nft and ip (util-linux, nftables, iproute2)")
    if _in_netns("nft list ruleset").returncode != 0:
        pytest.skip("cannot make a network namespace with nftables here (needs root)")


def test_field_link_firewall_matches_the_router_ports():
    text = FIREWALL.read_text()
    router_doc = json5.loads((ZENOH_DIR / "router-ipc.json5").read_text())
    tcp, tls = (int(e.rsplit(":", 1)[1]) for e in router_doc["listen"]["endpoints"])
    assert f"tcp dport {tcp} iif != \"lo\" counter drop" in text
    assert text.count(f"tcp dport {tls} ") == 4


def test_field_link_firewall_parses(netns):
    proc = _in_netns(f"nft -c -f {shlex.quote(str(FIREWALL))}")
    assert proc.returncode == 0, proc.stderr


def test_field_link_firewall_limits_login_attempts(netns, tmp_path):
    """The shipped rules, with the field network replaced by loopback, in a
    throwaway namespace: of 20 new connections to the tls port in a row, the first
    6 get through and the rest are dropped; another port is not limited."""
    rules = FIREWALL.read_text().replace("ip saddr != 192.168.10.0/24", "ip saddr != 127.0.0.0/8")
    (tmp_path / "rules.nft").write_text(rules)
    probe = tmp_path / "probe.py"
    probe.write_text(textwrap.dedent("""
        import socket, sys
        for port in (7448, 7449):
            srv = socket.socket(); srv.bind(("127.0.0.1", port)); srv.listen(64)
            ok = 0
            for _ in range(20):
                c = socket.socket(); c.settimeout(0.3)
                try:
                    c.connect(("127.0.0.1", port)); ok += 1
                except OSError:
                    pass
                c.close()
            print(port, ok)
    """))
    proc = _in_netns(f"nft -f {shlex.quote(str(tmp_path / 'rules.nft'))} && {shlex.quote(sys.executable)} {shlex.quote(str(probe))}")
    assert proc.returncode == 0, proc.stderr
    through = dict(map(int, line.split()) for line in proc.stdout.split("\n") if line)
    assert 6 <= through[7448] <= 7, through
    assert through[7449] == 20, through
