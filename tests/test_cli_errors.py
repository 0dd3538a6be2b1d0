"""Every usage or configuration error of ``rowpilot`` is one line on stderr and
exit 2; exit 1 is a crash only, with its traceback in the log.

Each case runs ``python -m rowpilot ...`` in a fresh directory and must fail at
once (before any Zenoh session waits for a router): no traceback, no Rust source
location from a Zenoh message, and a line that names what is wrong.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import json5
import pytest

from conftest import REPO, free_port
from rowpilot.services.runtime.zenoh_session import endpoint_problem, zenoh_error_text

pytestmark = pytest.mark.integration

VEHICLES = REPO / "deploy" / "vehicles"
ZENOH_DIR = REPO / "deploy" / "zenoh"
TRACKED = str(VEHICLES / "orchard-sprayer.toml")
WHEELED = str(VEHICLES / "tractor.toml")
CASE_TIMEOUT_S = 20.0  # a case takes well under 5 s; this only bounds a hang


@dataclass(frozen=True)
class Env:
    """What a case may refer to: its directory and a port something listens on."""

    tmp: Path
    taken_port: int
    free_endpoint: str

    def write(self, name: str, doc: dict | str) -> str:
        path = self.tmp / name
        path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
        return str(path)


def _shipped(name: str) -> dict:
    return json5.loads((ZENOH_DIR / name).read_text(encoding="utf-8"))


def _router_ipc(env: Env, *, users: str, key: str, cert: str, tls: bool) -> str:
    """deploy/zenoh/router-ipc.json5 on loopback ports, with the given file paths."""
    doc = _shipped("router-ipc.json5")
    doc["listen"]["endpoints"] = [f"tcp/127.0.0.1:{free_port()}"] + ([f"tls/127.0.0.1:{free_port()}"] if tls else [])
    doc["transport"]["link"]["tls"].update(listen_private_key=key, listen_certificate=cert)
    doc["transport"]["auth"]["usrpwd"]["dictionary_file"] = users
    return env.write("router.json5", doc)


def _laptop(env: Env, ca: str) -> str:
    doc = _shipped("laptop-client.json5")
    doc["connect"]["endpoints"] = [f"tls/127.0.0.1:{free_port()}"]
    doc["transport"]["link"]["tls"]["root_ca_certificate"] = ca
    return env.write("laptop.json5", doc)


Argv = Callable[[Env], list[str]]
USERS = str(ZENOH_DIR / "users.txt")

# (id, argv, what the one line must mention)
CASES: list[tuple[str, Argv, str]] = [
    # endpoints that do not parse: named by their option, never a wait for a router
    ("gnss-connect-garbage", lambda e: ["gnss", "--connect", "garbage"], "--connect 'garbage'"),
    ("gnss-listen-garbage", lambda e: ["gnss", "--listen", "garbage"], "--listen 'garbage'"),
    ("router-listen-garbage", lambda e: ["router", "--listen", "garbage"], "--listen 'garbage'"),
    ("router-connect-no-port", lambda e: ["router", "--connect", "tcp/127.0.0.1"], "HOST:PORT"),
    ("steering-connect-port-0", lambda e: ["steering", "--connect", "tcp/127.0.0.1:0"], "1..65535"),
    ("supervisor-unknown-protocol", lambda e: ["supervisor", "--connect", "tpc/127.0.0.1:7447"], "unknown protocol"),
    ("monitor-connect-garbage", lambda e: ["monitor", "--once", "--connect", "garbage"], "--connect 'garbage'"),
    ("record-connect-garbage", lambda e: ["record", "--out", "x.mcap", "--connect", "garbage"], "--connect"),
    ("up-connect-garbage", lambda e: ["up", "--config", WHEELED, "--connect", "garbage"], "--connect 'garbage'"),
    ("toml-connect-garbage", lambda e: ["compass", "--config", e.write("v.toml", '[vehicle]\nid = "v1"\n'
                                        'kind = "tracked"\n[zenoh]\nconnect = ["garbage"]\n')], "zenoh.connect"),
    # --zenoh-config: missing, not JSON5, valid JSON5 but not a Zenoh config
    ("zenoh-config-missing", lambda e: ["gnss", "--zenoh-config", "nope.json5"], "cannot read"),
    ("zenoh-config-not-json5", lambda e: ["gnss", "--zenoh-config", e.write("z.json5", "{ mode: ")], "JSON5"),
    ("zenoh-config-array", lambda e: ["router", "--zenoh-config", e.write("z.json5", "[1, 2]")], "JSON5 object"),
    ("zenoh-config-unknown-key", lambda e: ["gnss", "--zenoh-config", e.write("z.json5", {"no_such_key": 1})],
     "no_such_key"),
    ("zenoh-config-bad-value", lambda e: ["gnss", "--zenoh-config",
                                          e.write("z.json5", {"transport": {"link": {"tx": {"lease": "soon"}}}})],
     "transport.link.tx.lease"),
    ("zenoh-config-bad-endpoint", lambda e: ["navigator", "--mission", "m.json", "--zenoh-config",
                                             e.write("z.json5", {"connect": {"endpoints": ["127.0.0.1:7447"]}})],
     "connect.endpoints"),
    # files a Zenoh config names (deploy/zenoh/*.json5 with their paths rewritten)
    ("router-users-file-missing", lambda e: ["router", "--zenoh-config", _router_ipc(
        e, users=str(e.tmp / "users.txt"), key="k", cert="c", tls=False)], "dictionary_file"),
    ("router-tls-key-missing", lambda e: ["router", "--zenoh-config", _router_ipc(
        e, users=USERS, key=str(e.tmp / "ipc.key"), cert=str(e.tmp / "ipc.pem"), tls=True)], "listen_private_key"),
    ("router-tls-key-not-a-key", lambda e: ["router", "--zenoh-config", _router_ipc(
        e, users=USERS, key=USERS, cert=USERS, tls=True)], "private key"),
    ("laptop-ca-missing", lambda e: ["monitor", "--once", "--zenoh-config", _laptop(e, str(e.tmp / "ca.pem"))],
     "root_ca_certificate"),
    ("service-ca-missing", lambda e: ["gnss", "--zenoh-config", _laptop(e, str(e.tmp / "ca.pem"))],
     "root_ca_certificate"),
    # the port is someone else's
    ("router-port-taken", lambda e: ["router", "--listen", f"tcp/127.0.0.1:{e.taken_port}"], "already in use"),
    ("demo-port-taken", lambda e: ["demo", "--plain", "--out", "out", "--listen", f"tcp/127.0.0.1:{e.taken_port}"],
     "--listen"),
    # vehicle ids
    ("gnss-vehicle-empty", lambda e: ["gnss", "--vehicle", ""], "--vehicle"),
    ("router-vehicle-slash", lambda e: ["router", "--vehicle", "a/b"], "forbidden"),
    ("config-vehicle-wildcard", lambda e: ["steering", "--config", WHEELED, "--vehicle", "v*"], "forbidden"),
    ("up-vehicle-empty", lambda e: ["up", "--config", WHEELED, "--vehicle", ""], "--vehicle"),
    ("demo-vehicle-empty", lambda e: ["demo", "--vehicle", "", "--listen", e.free_endpoint], "--vehicle"),
    ("demo-vehicle-slash", lambda e: ["demo", "--vehicle", "a/b", "--listen", e.free_endpoint], "--vehicle"),
    # a config of the wrong kind, or an option contradicting it
    ("bridge-can-tracked", lambda e: ["bridge-can", "--config", TRACKED], "vehicle.kind"),
    ("bridge-serial-wheeled", lambda e: ["bridge-serial", "--config", WHEELED], "vehicle.kind"),
    ("calibrate-tracked", lambda e: ["calibrate", "--config", TRACKED, "was", "x.mcap"], "vehicle.kind"),
    ("steering-kind-contradiction", lambda e: ["steering", "--config", WHEELED, "--vehicle-kind", "tracked"],
     "--vehicle-kind"),
    ("navigator-kind-contradiction", lambda e: ["navigator", "--config", TRACKED, "--vehicle-kind", "wheeled"],
     "--vehicle-kind"),
    ("supervisor-kind-contradiction", lambda e: ["supervisor", "--config", WHEELED, "--vehicle-kind", "tracked"],
     "--vehicle-kind"),
    # the demo's own options
    ("demo-rows-negative", lambda e: ["demo", "--rows", "-3"], "--rows"),
    ("demo-rows-zero", lambda e: ["demo", "--rows", "0"], "--rows"),
    ("demo-rows-too-many", lambda e: ["demo", "--rows", "51"], "--rows"),
    ("demo-rows-not-a-number", lambda e: ["demo", "--rows", "two"], "--rows"),
    ("demo-row-length-negative", lambda e: ["demo", "--row-length-m", "-5"], "--row-length-m"),
    ("demo-row-length-too-long", lambda e: ["demo", "--row-length-m", "1000.5"], "--row-length-m"),
    ("demo-speed-nan", lambda e: ["demo", "--speed-kmh", "nan"], "--speed-kmh"),
    ("demo-speed-zero", lambda e: ["demo", "--speed-kmh", "0"], "--speed-kmh"),
    ("demo-speed-too-fast", lambda e: ["demo", "--speed-kmh", "16"], "--speed-kmh"),
    ("demo-timeout-zero", lambda e: ["demo", "--timeout-s", "0"], "--timeout-s"),
    ("demo-timeout-inf", lambda e: ["demo", "--timeout-s", "inf"], "--timeout-s"),
    ("demo-kill-unknown-service", lambda e: ["demo", "--listen", e.free_endpoint, "--kill", "nosuch@3"], "nosuch"),
    ("demo-kill-other-kinds-bridge", lambda e: ["demo", "--listen", e.free_endpoint, "--kill", "bridge-can@3"],
     "bridge-can"),
    ("demo-kill-negative-time", lambda e: ["demo", "--listen", e.free_endpoint, "--kill", "supervisor@-1"],
     "supervisor@-1"),
    ("demo-kill-after-timeout", lambda e: ["demo", "--listen", e.free_endpoint, "--timeout-s", "10",
                                           "--kill", "steering@10"], "--timeout-s"),
    ("demo-kill-no-time", lambda e: ["demo", "--listen", e.free_endpoint, "--kill", "steering"], "SERVICE@SECONDS"),
    ("demo-out-uncreatable", lambda e: ["demo", "--listen", e.free_endpoint, "--out", "/proc/x"], "--out"),
    ("demo-out-is-a-file", lambda e: ["demo", "--listen", e.free_endpoint, "--out", e.write("f", "")], "--out"),
    ("demo-out-has-a-recording", lambda e: ["demo", "--listen", e.free_endpoint, "--out",
                                            str(Path(e.write("demo.mcap", "")).parent)], "demo.mcap"),
    ("demo-listen-garbage", lambda e: ["demo", "--listen", "garbage"], "--listen"),
    ("demo-unused-connect", lambda e: ["demo", "--listen", e.free_endpoint, "--connect", e.free_endpoint],
     "--connect"),
    ("demo-unused-config", lambda e: ["demo", "--listen", e.free_endpoint, "--config", TRACKED], "--config"),
    # argparse's own errors are one line too
    ("unknown-command", lambda e: ["no-such-command"], "invalid choice"),
    ("unknown-option", lambda e: ["gnss", "--no-such-option"], "--no-such-option"),
    ("bad-choice", lambda e: ["router", "--zenoh-mode", "server"], "--zenoh-mode"),
    ("no-command", lambda e: [], "COMMAND"),
]


def _run(argv: list[str], cwd: Path, timeout_s: float = CASE_TIMEOUT_S) -> subprocess.CompletedProcess:
    """``rowpilot ARGV`` in its own process group, killed whole if it hangs."""
    env = {k: v for k, v in os.environ.items() if k != "ROWPILOT_PARENT_PID"}
    proc = subprocess.Popen([sys.executable, "-m", "rowpilot", *argv], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"rowpilot {' '.join(argv)} still running after {timeout_s} s; stderr:\n{err[-2000:]}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.fixture
def env(tmp_path):
    holder = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    try:
        yield Env(tmp_path, holder.getsockname()[1], f"tcp/127.0.0.1:{free_port()}")
    finally:
        holder.close()


@pytest.mark.parametrize(("argv", "mentions"), [pytest.param(a, m, id=i) for i, a, m in CASES])
def test_cli_error_is_one_line_and_exit_2(env, argv, mentions):
    args = argv(env)
    proc = _run(args, env.tmp)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    shown = f"rowpilot {' '.join(args)}\nexit {proc.returncode}\nstderr:\n{proc.stderr}\nstdout:\n{proc.stdout}"
    assert proc.returncode == 2, shown
    assert len(lines) == 1, shown
    assert "Traceback" not in proc.stderr + proc.stdout, shown
    assert ".rs:" not in proc.stderr + proc.stdout and "/.cargo/" not in proc.stderr, shown
    assert mentions in lines[0], shown
    assert not (env.tmp / "rowpilot-demo").exists(), "a demo case got as far as making its report directory"


def test_cases_have_unique_ids():
    ids = [i for i, _, _ in CASES]
    assert len(ids) == len(set(ids))


# -- a crash is exit 1 with its traceback in the log -----------------------------------------

_FAKE_COMMANDS = '''
from rowpilot.services.runtime.errors import ConfigError

def add_arguments(parser):
    parser.add_argument("--what", default="crash")

def run(args):
    if args.what == "crash":
        raise RuntimeError("an unexpected bug")
    if args.what == "config":
        raise ConfigError("demo.toml: vehicle.kind = 'boat' is not a vehicle kind")
    if args.what == "interrupt":
        raise KeyboardInterrupt
    return 0
'''

_MAIN = ("import sys\n"
         "from rowpilot.cli import Command, main\n"
         "sys.exit(main(sys.argv[1:], table=(Command('fake', 'fake_command', 'a test-only command'),)))\n")


def _fake(tmp_path: Path, *argv: str) -> subprocess.CompletedProcess:
    (tmp_path / "fake_command.py").write_text(_FAKE_COMMANDS, encoding="utf-8")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    env.pop("ROWPILOT_PARENT_PID", None)
    return subprocess.run([sys.executable, "-c", _MAIN, "fake", *argv], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=CASE_TIMEOUT_S)


def test_a_crash_exits_1_with_the_traceback_in_the_log(tmp_path):
    proc = _fake(tmp_path, "--what", "crash")
    assert proc.returncode == 1, proc.stderr
    first = proc.stderr.splitlines()[0]
    # the log's line format (services/runtime/service.py setup_logging), then the traceback
    assert " CRITICAL rowpilot: fake: crashed: RuntimeError: an unexpected bug" in first, proc.stderr
    assert "Traceback (most recent call last)" in proc.stderr
    assert 'raise RuntimeError("an unexpected bug")' in proc.stderr


def test_a_config_error_escaping_a_command_is_one_line_and_exit_2(tmp_path):
    proc = _fake(tmp_path, "--what", "config")
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "fake: demo.toml: vehicle.kind" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_an_interrupt_exits_130_quietly(tmp_path):
    proc = _fake(tmp_path, "--what", "interrupt")
    assert proc.returncode == 130, proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_fine_command_exits_0(tmp_path):
    proc = _fake(tmp_path, "--what", "nothing")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


# -- the pieces, without processes -------------------------------------------------------------

@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tls/localhost:7448", "udp/[::1]:7447",
                                      "tcp/127.0.0.1:7447?prio=1-7#iface=lo", "unixsock-stream//tmp/z.sock"])
def test_good_endpoints(endpoint):
    assert endpoint_problem(endpoint) is None


@pytest.mark.parametrize("endpoint", ["", "garbage", "tcp/", "/127.0.0.1:1", "tcp/127.0.0.1", "tcp/:7447",
                                      "tcp/127.0.0.1:x", "tcp/127.0.0.1:70000", "tcp/127.0.0.1:0", "http/h:1"])
def test_bad_endpoints(endpoint):
    assert endpoint_problem(endpoint)


def test_listening_on_port_0_is_allowed():
    assert endpoint_problem("tcp/127.0.0.1:0", listen=True) is None


def test_zenoh_messages_lose_their_rust_locations():
    raw = ("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already "
           "in use (os error 98) at /root/.cargo/git/checkouts/zenoh-9c5/cc8/io/zenoh-link-commons/src/tcp.rs:61.]"
           " at /root/.cargo/git/checkouts/zenoh-9c5/cc8/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:338.")
    assert zenoh_error_text(raw) == "tcp/127.0.0.1:7447: address already in use (another router on that port?)"
    raw = ("UsrPwd extension - From config. Invalid user-password dictionary file: No such file or directory "
           "(os error 2). at /root/.cargo/git/checkouts/zenoh/cc8/io/zenoh-transport/src/unicast/x/usrpwd.rs:76.")
    text = zenoh_error_text(raw)
    assert ".rs" not in text and "os error" not in text and text.endswith("No such file or directory")
    assert zenoh_error_text("unknown field `x`, expected one of `id`, `mode`") == "unknown field `x`"
