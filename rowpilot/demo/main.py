"""``rowpilot demo``: the simulated mission on the embedded default.

Starts a Zenoh router (``tcp/127.0.0.1:7447`` unless ``--listen``), the
simulator and every service as separate processes (clients of that router,
multicast scouting off), engages auto through ``supervisor/engage`` as an
operator would, shows live progress, and when the mission is complete writes
the report (``report.md``, ``report.json``, PNGs) into ``--out``, stops
everything and exits 0. A service that dies is restarted by the launcher; the
supervisor drops to manual meanwhile, and the demo re-engages once the
preconditions hold again, reporting the interruption. Ctrl-C stops everything
(no process is left behind: children die with their launcher).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.errors import InvalidKeyError
from rowpilot.protocol.keys import KeySpace, Signal, parse_key, validate_vehicle_id
from rowpilot.protocol.messages import Mode, VehicleKind
from rowpilot.demo.scenario import DemoScenario, vehicle_toml
from rowpilot.services.launcher.core import RestartPolicy
from rowpilot.services.launcher.procs import ChildSpec, Supervisor
from rowpilot.services.navigator.mission import save_mission
from rowpilot.services.runtime.bus import Overflow, ZenohBus
from rowpilot.services.runtime.config import DEFAULT_ROUTER_ENDPOINT, ZenohSettings
from rowpilot.services.runtime.errors import ServiceError
from rowpilot.services.runtime.service import setup_logging

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130
EXIT_USAGE = 2

MAX_ROWS = 50
MAX_ROW_LENGTH_M = 1000.0
MAX_SPEED_KMH = 15.0  # the simulator's and the supervisor's limit
MAX_TIMEOUT_S = 86400.0
DEFAULT_WEB = "127.0.0.1:8080"


def _bounded(kind: type, low: float, high: float, *, open_low: bool = False, unit: str = ""):
    """An argparse ``type``: a finite number in [low, high] (or (low, high])."""
    if kind is int:
        allowed = f"{low}..{high}"
    else:
        allowed = f"{'(' if open_low else '['}{low:g}, {high:g}]" + (f" {unit}" if unit else "")

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number in {allowed}") from None
        if not (math.isfinite(value) and (value > low if open_low else value >= low) and value <= high):
            raise argparse.ArgumentTypeError(f"{text} is not in {allowed}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("rowpilot-demo"),
                        help="report directory (created; must not hold a demo.mcap yet)")
    parser.add_argument("--rows", type=_bounded(int, 1, MAX_ROWS), default=None,
                        help=f"rows in the mission, 1..{MAX_ROWS} (default 2)")
    parser.add_argument("--row-length-m", type=_bounded(float, 0.0, MAX_ROW_LENGTH_M, open_low=True, unit="m"),
                        default=None, help=f"row length, (0, {MAX_ROW_LENGTH_M:g}] m")
    parser.add_argument("--speed-kmh", type=_bounded(float, 0.0, MAX_SPEED_KMH, open_low=True, unit="km/h"),
                        default=None, help=f"travel speed, (0, {MAX_SPEED_KMH:g}] km/h")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--timeout-s", type=_bounded(float, 0.0, MAX_TIMEOUT_S, open_low=True, unit="s"),
                        default=None, help=f"give up after this long, (0, {MAX_TIMEOUT_S:g}] s (default 240 s; "
                                           "with --field twice the mission's driving time + 120 s)")
    parser.add_argument("--kill", metavar="SERVICE@SECONDS", action="append", default=[],
                        help="fault injection: SIGKILL a service this long after engaging (repeatable)")
    parser.add_argument("--gnss-fault", metavar="ROW:QUALITY:SECONDS", default=None,
                        help="fault injection: when row ROW (0 = the first) starts, the receiver reports GGA "
                             "quality QUALITY (e.g. 1 single, 5 float) for SECONDS, then RTK fixed again")
    parser.add_argument("--no-corrections", action="store_true",
                        help="no NTRIP: the simulated receiver holds RTK fixed without RTCM (the demo's default is "
                             "the caster emulator -> rowpilot ntrip -> rowpilot gnss -> the receiver; --kill caster@T "
                             f"takes the caster down for {CASTER_DOWN_S:g} s)")
    parser.add_argument("--plain", action="store_true", help="log lines instead of the live dashboard")
    parser.add_argument("--field", nargs="?", const="", default=None, metavar="FILE",
                        help="plan and drive a field boundary (GeoJSON, KML, ISOXML, shapefile: rowpilot plan); "
                             "without FILE the shipped 24 x 20 m demo field (needs the plan extra)")
    parser.add_argument("--web", nargs="?", const=DEFAULT_WEB, default=None, metavar="HOST:PORT",
                        help=f"serve the cab display (rowpilot web) during the demo at HOST:PORT (default {DEFAULT_WEB});"
                             " prints its URL and a login token")


class _Abort(Exception):
    """The demo cannot go on; the reason has been printed."""


CASTER_DOWN_S = 2.5
"""``--kill caster@T``: how long the caster emulator stays down. With the demo's
2 s corrections age the receiver falls to float at 2 s and the drive to manual
(the navigator stops on float, the supervisor trips); rowpilot ntrip's backoff
(1 s, then 2 s) reconnects at about 3 s, the receiver converges to fixed
DEMO_CONVERGENCE_S later and the demo engages again while the vehicle is still
within the safe distance (a longer outage lets it drift off the row in manual,
and the client's 10 s floor after repeated failures makes it longer still)."""
DEMO_CORRECTIONS_MAX_AGE_S = 2.0
DEMO_CONVERGENCE_S = 2.0


@dataclass(frozen=True)
class GnssFault:
    """``--gnss-fault``: the receiver loses RTK fixed on a row, for a while."""

    row: int
    quality: int
    duration_s: float

    @classmethod
    def parse(cls, text: str) -> "GnssFault":
        try:
            row, quality, duration = text.split(":")
            fault = cls(int(row), int(quality), float(duration))
        except ValueError as err:
            raise ValueError(f"--gnss-fault {text!r}: expected ROW:QUALITY:SECONDS, e.g. 1:1:2") from err
        if fault.row < 0 or not 0 <= fault.quality <= 8 or not 0.0 < fault.duration_s <= 600.0:
            raise ValueError(f"--gnss-fault {text!r}: ROW >= 0, QUALITY in 0..8, SECONDS in (0, 600]")
        return fault


@dataclass
class LiveState:
    mode: str = "manual"
    reason: str = ""
    nav: m.NavState | None = None
    fix: m.GnssFix | None = None
    cmd: m.SteerCommand | None = None
    status: m.SteerStatus | None = None
    truth: m.SimTruth | None = None
    alarms: dict[str, m.SupervisorAlarm] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    complete: bool = False
    events: list[str] = field(default_factory=list)
    rows_started: set[int] = field(default_factory=set)
    engagements: int = 0
    interruptions: list[str] = field(default_factory=list)


_KINDS = tuple(k.value for k in VehicleKind)  # tracked, wheeled, isobus (the steer-ready tractor)


def _kind(args: argparse.Namespace) -> tuple[str, VehicleKind]:
    vehicle = args.vehicle or "tracked"
    if vehicle in _KINDS:
        return f"demo-{vehicle}", VehicleKind(vehicle)
    return vehicle, VehicleKind.TRACKED


# Common options the demo has no use for: it writes its own vehicle config and
# runs its own router on loopback (--listen says where).
_UNUSED = (("config", "--config", "the demo writes its own vehicle config"),
           ("connect", "--connect", "the demo runs its own router: --listen says where"),
           ("zenoh_config", "--zenoh-config", "the demo's Zenoh is plain loopback tcp"),
           ("zenoh_mode", "--zenoh-mode", "the demo's services are clients of its router"))


def _usage_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the command line (checked before anything starts), or None."""
    from rowpilot.services.runtime.zenoh_session import endpoint_problem

    for attr, option, why in _UNUSED:
        if getattr(args, attr, None) is not None:
            return f"{option} is not used: {why}"
    if args.vehicle is not None and args.vehicle not in _KINDS:
        try:
            validate_vehicle_id(args.vehicle)
        except InvalidKeyError as err:
            return f"--vehicle {args.vehicle!r}: tracked, wheeled or a vehicle id ({err})"
    if args.listen:
        if len(args.listen) > 1:
            return "--listen: the demo's router listens on one endpoint"
        problem = endpoint_problem(args.listen[0])  # a port the services can be told: not 0
        if problem:
            return f"--listen {args.listen[0]!r}: {problem}"
    problem = _port_problem((args.listen or [DEFAULT_ROUTER_ENDPOINT])[0])
    if problem is None and getattr(args, "web", None) is not None:
        problem = _web_problem(args.web)
    return problem


def _web_problem(http: str) -> str | None:
    """``--web HOST:PORT``: well formed, and the port free (0: any)."""
    host, sep, port = http.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        return f"--web {http!r}: expected HOST:PORT, e.g. {DEFAULT_WEB}"
    if int(port) == 0:
        return None
    problem = _port_problem(f"tcp/{host}:{port}")
    if problem is None:
        return None
    return f"--web {http!r}: " + problem.split(": ", 1)[1].replace("another demo or router", "another web server")


def _port_problem(endpoint: str) -> str | None:
    """A tcp endpoint whose port is taken (another demo or router): the demo's
    router could not start, and its services would join whoever holds the port."""
    import socket

    protocol, _, address = endpoint.split("?", 1)[0].partition("/")
    host, _, port = address.rpartition(":")
    if protocol != "tcp":
        return None
    try:
        infos = socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_STREAM)
        with socket.socket(infos[0][0], socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a listener in the way, not TIME_WAIT
            s.bind(infos[0][4])
    except OSError as err:
        return f"--listen {endpoint!r}: cannot listen there: {err.strerror or err} (another demo or router?)"
    return None


def _parse_kills(items: list[str], kind: VehicleKind, timeout_s: float) -> list[tuple[str, float]]:
    """``--kill SERVICE@SECONDS``: a service this demo runs, a time in [0, timeout)."""
    services = [*_services(kind), "ntrip", "caster"]
    kills = []
    for item in items:
        name, at, when = item.partition("@")
        try:
            seconds = float(when)
        except ValueError:
            seconds = math.nan
        if not at or not name or not when:
            raise ValueError(f"--kill {item!r}: expected SERVICE@SECONDS, e.g. steering@10")
        if name not in services:
            raise ValueError(f"--kill {item!r}: the {kind.value} demo runs {', '.join(services)}")
        if not (math.isfinite(seconds) and 0.0 <= seconds < timeout_s):
            raise ValueError(f"--kill {item!r}: SECONDS after engaging, >= 0 and below --timeout-s {timeout_s:g}")
        kills.append((name, seconds))
    return kills


def _out_problem(out: Path) -> str | None:
    """``--out`` can be created and written, and holds no earlier recording (the
    recorder refuses to overwrite one: the demo would wait for it in vain)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=out).close()
    except OSError as err:
        return f"--out {str(out)!r}: cannot create or write the directory: {err.strerror or err}"
    if (out / "demo.mcap").exists():
        return f"--out {str(out)!r} holds demo.mcap from an earlier run: remove it, or choose another --out"
    return None


def run(args: argparse.Namespace) -> int:
    setup_logging("WARNING" if not args.plain else args.log_level)
    problem = _usage_problem(args)
    if problem:
        print(f"rowpilot demo: {problem}", file=sys.stderr)
        return EXIT_USAGE
    vehicle, kind = _kind(args)
    try:
        scenario = DemoScenario.default(kind, args.rows, args.row_length_m, args.speed_kmh, _field_file(args))
    except ImportError as err:
        print(f"rowpilot demo: --field needs the plan extra (pip install 'rowpilot[plan]'): {err}", file=sys.stderr)
        return EXIT_USAGE
    except ServiceError as err:  # a boundary that cannot be read or planned: names the file and the feature
        print(f"rowpilot demo: --field: {err}", file=sys.stderr)
        return EXIT_USAGE
    if args.timeout_s is None:
        args.timeout_s = 240.0 if scenario.field is None else min(
            MAX_TIMEOUT_S, 2.0 * scenario.path_length_m() / (scenario.speed_kmh / 3.6) + 120.0)
    try:
        kills = _parse_kills(args.kill, kind, args.timeout_s)
    except ValueError as err:
        print(f"rowpilot demo: {err}", file=sys.stderr)
        return EXIT_USAGE
    try:
        args.gnss_fault = GnssFault.parse(args.gnss_fault) if args.gnss_fault else None
    except ValueError as err:
        print(f"rowpilot demo: {err}", file=sys.stderr)
        return EXIT_USAGE
    problem = _out_problem(args.out)
    if problem:
        print(f"rowpilot demo: {problem}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return asyncio.run(_demo(args, vehicle, scenario, kills))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def _field_file(args: argparse.Namespace) -> str | None:
    """``--field``: the file given, or the shipped demo field; None without --field."""
    field = getattr(args, "field", None)
    if field is None or field:
        return field
    from importlib import resources

    return str(resources.files("rowpilot.services.planner") / "fields" / "demo-field.geojson")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _services(kind: VehicleKind) -> list[str]:
    bridge = {VehicleKind.TRACKED: "bridge-serial", VehicleKind.ISOBUS: "bridge-isobus"}.get(kind, "bridge-can")
    return ["gnss", "compass", "navigator", "steering", bridge, "supervisor"]


async def _read_devices(proc: asyncio.subprocess.Process, n: int, timeout_s: float) -> dict[str, str]:
    devices: dict[str, str] = {}
    assert proc.stdout is not None
    async with asyncio.timeout(timeout_s):
        while len(devices) < n:
            line = await proc.stdout.readline()
            if not line:
                raise RuntimeError("the simulator exited before naming its devices")
            doc = json.loads(line)
            devices[doc["device"]] = doc["path"]
    return devices


async def _demo(args: argparse.Namespace, vehicle: str, scenario: DemoScenario,
                kills: list[tuple[str, float]]) -> int:
    out: Path = args.out.resolve()
    work = out / "run"
    (work / "logs").mkdir(parents=True, exist_ok=True)
    endpoint = (args.listen or [DEFAULT_ROUTER_ENDPOINT])[0]
    connect = endpoint.replace("0.0.0.0", "127.0.0.1")
    keys = KeySpace(vehicle)
    mission = scenario.mission()
    mission_file = work / "mission.json"
    save_mission(mission, mission_file)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    logs = work / "logs"
    common = ["--vehicle", vehicle, "--connect", connect, "--log-level", "INFO"]
    sup = Supervisor([], RestartPolicy(initial_s=0.5, max_s=2.0))
    state = LiveState()

    def child(name: str, argv: list[str], *, stdout=asyncio.subprocess.DEVNULL, restart=True) -> ChildSpec:
        return ChildSpec(name=name, argv=tuple(argv), restart=restart, stdout=stdout, log_file=logs / f"{name}.log")

    def on_exit(c, rc, delay):
        if delay is not None:
            msg = f"{c.spec.name} exited ({rc}); restarted in {delay:.1f} s"
            state.interruptions.append(msg)
            state.events.append(msg)

    sup._on_exit = on_exit  # noqa: SLF001 - the demo reports restarts
    tasks: list[asyncio.Task] = []
    bus: ZenohBus | None = None
    code = EXIT_FAILED
    try:
        async with asyncio.TaskGroup() as tg:
            async def start(spec: ChildSpec):
                c = sup.add(spec)
                tasks.append(tg.create_task(sup.keep(c)))
                await c.running.wait()
                return c

            await start(child("router", ["router", "--vehicle", vehicle, "--listen", endpoint, "--log-level", "INFO"]))
            start_e, start_n, start_h = scenario.start()
            sim_argv = ["sim", *common, "--vehicle-kind", scenario.kind.value, "--seed", str(args.seed),
                        "--speed-kmh", f"{scenario.speed_kmh}", "--start", f"{start_e},{start_n},{start_h}"]
            caster_port = 0 if getattr(args, "no_corrections", False) else _free_port()
            if caster_port:
                sim_argv += ["--ntrip-caster", str(caster_port),
                             "--corrections-max-age", f"{DEMO_CORRECTIONS_MAX_AGE_S:g}",
                             "--corrections-convergence", f"{DEMO_CONVERGENCE_S:g}"]
            sim_cfg = work / "sim.toml"
            # The simulator's own config: the same vehicle, with placeholders for the
            # devices it is about to create.
            placeholders = {d: f"(created by the simulator: {d})" for d in ("gnss", "compass", "steering", "ecu",
                                                                                 "isobus")}
            sim_cfg.write_text(vehicle_toml(scenario, vehicle, connect, placeholders, str(work / "events.jsonl"),
                                            str(mission_file)))
            sim_child = await start(child("sim", [*sim_argv, "--config", str(sim_cfg)],
                                          stdout=asyncio.subprocess.PIPE, restart=False))
            try:
                devices = await _read_devices(sim_child.proc, 3, 60.0)
            except (RuntimeError, TimeoutError) as err:
                tail = (logs / "sim.log").read_text(errors="replace").strip().splitlines()[-5:]
                print(f"rowpilot demo: {err}; its log ends:\n  " + "\n  ".join(tail), file=sys.stderr)
                raise _Abort from err
            cfg_file = work / "vehicle.toml"
            cfg_file.write_text(vehicle_toml(scenario, vehicle, connect, devices, str(work / "events.jsonl"),
                                             str(mission_file)))
            # The recorder first, so that demo.mcap holds everything from the
            # navigator's mission_loaded on.
            bus = await ZenohBus.connect(ZenohSettings(connect=(connect,)))
            tokens = bus.subscribe_liveliness(keys.health("recorder"))
            await start(child("record", ["record", *common, "--out", str(out / "demo.mcap"), keys.everything()]))
            await _wait_alive(tokens, 30.0)
            for name in _services(scenario.kind):
                await start(child(name, [name, "--config", str(cfg_file), "--log-level", "INFO"]))
            if caster_port:
                await start(child("ntrip", ["ntrip", "--config", str(cfg_file), "--caster", f"127.0.0.1:{caster_port}",
                                            "--mountpoint", "SIM", "--gga-interval", "5", "--log-level", "INFO"]))
            if args.web is not None:
                await _start_web(args.web, cfg_file, work, start, child)
            code = await _operate(args, bus, keys, scenario, state, sup, kills, stop, out, work)
            await sup.stop_all()
            for t in tasks:
                t.cancel()
    except* asyncio.CancelledError:
        pass
    except* _Abort:
        code = EXIT_FAILED
    finally:
        if bus is not None:
            bus.close()
        await sup.stop_all()
    return code


async def _start_web(http: str, cfg_file: Path, work: Path, start, child) -> None:
    """``--web``: rowpilot web on the demo's vehicle, with a fresh login token
    (its config readable by this user only); prints the URL and the token."""
    import os
    import secrets

    token = secrets.token_urlsafe(12)
    web_cfg = work / "web.toml"
    fd = os.open(web_cfg, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(cfg_file.read_text() + f'\n[web]\nhttp = "{http}"\ntoken = "{token}"\n')
    web = await start(child("web", ["web", "--config", str(web_cfg), "--log-level", "INFO"],
                            stdout=asyncio.subprocess.PIPE, restart=False))
    assert web.proc is not None and web.proc.stdout is not None
    try:
        async with asyncio.timeout(30.0):
            line = (await web.proc.stdout.readline()).decode(errors="replace")
    except TimeoutError:
        line = ""
    url = line.split()[2] if line.startswith("rowpilot web: ") else ""
    if not url:
        tail = (work / "logs" / "web.log").read_text(errors="replace").strip().splitlines()[-5:]
        print("rowpilot demo: the web server did not start; its log ends:\n  " + "\n  ".join(tail), file=sys.stderr)
        raise _Abort
    print(f"web: {url}  (log in with the token {token})", flush=True)


async def _wait_alive(tokens, timeout_s: float) -> None:
    """Until a liveliness token of ``tokens`` is present."""
    async def alive() -> None:
        async for change in tokens:
            if change.alive:
                return
    try:
        await asyncio.wait_for(alive(), timeout_s)
    except TimeoutError:
        print(f"rowpilot demo: the recorder did not come up within {timeout_s:.0f} s", file=sys.stderr)
        raise _Abort from None


# -- operating the vehicle ------------------------------------------------------------------


def _ingest(state: LiveState, key: str, payload: bytes) -> None:
    try:
        signal_ = parse_key(key).known
    except Exception:  # noqa: BLE001 - not a rowpilot key: nothing to show
        return
    try:
        if signal_ is Signal.SUPERVISOR_MODE:
            msg = m.decode(payload, m.SupervisorMode, key)
            if msg.mode.value != state.mode:
                state.events.append(f"mode {state.mode} -> {msg.mode.value}: {msg.reason}")
            state.mode, state.reason = msg.mode.value, msg.reason
        elif signal_ is Signal.SUPERVISOR_ALARM:
            alarm = m.decode(payload, m.SupervisorAlarm, key)
            state.alarms[alarm.code] = alarm
            if alarm.active:
                state.events.append(f"alarm {alarm.code}: {alarm.message}")
        elif signal_ is Signal.NAV_STATE:
            state.nav = m.decode(payload, m.NavState, key)
            state.complete = state.complete or state.nav.done
        elif signal_ is Signal.NAV_EVENTS:
            ev = m.decode(payload, m.NavEvent, key)
            state.events.append(f"{ev.kind.value}" + (f" row {ev.row}" if ev.row is not None else ""))
            if ev.kind is m.NavEventKind.ROW_STARTED and ev.row is not None:
                state.rows_started.add(ev.row)
            if ev.kind is m.NavEventKind.MISSION_COMPLETE:
                state.complete = True
        elif signal_ is Signal.GNSS_FIX:
            state.fix = m.decode(payload, m.GnssFix, key)
        elif signal_ is Signal.STEER_COMMAND:
            state.cmd = m.decode(payload, m.SteerCommand, key)
        elif signal_ is Signal.STEER_STATUS:
            state.status = m.decode(payload, m.SteerStatus, key)
        elif signal_ is Signal.SIM_TRUTH:
            state.truth = m.decode(payload, m.SimTruth, key)
    except MessageDecodeError as err:
        log.debug("demo: %s", err)


def _render(state: LiveState, scenario: DemoScenario, elapsed_s: float):
    from rich.table import Table

    t = Table(title=f"rowpilot demo: {scenario.kind.value}, {scenario.summary}, "
                    f"{scenario.speed_kmh:.1f} km/h   t = {elapsed_s:5.1f} s", show_header=False, expand=False)
    t.add_column(style="bold")
    t.add_column()
    nav = state.nav
    t.add_row("mode", f"[{'green' if state.mode == 'auto' else 'yellow'}]{state.mode}[/] {state.reason}")
    if nav is not None:
        where = f"{nav.segment_kind or '-'} {nav.row if nav.row is not None else ''} (segment {nav.segment})"
        t.add_row("where", f"{where}   progress {nav.progress * 100:5.1f} %")
        t.add_row("xte", f"{nav.xte_m * 100:+6.1f} cm   heading error {nav.heading_error_deg:+5.1f} deg"
                         + ("" if nav.ready else f"   not ready: {nav.reason}"))
    if state.fix is not None:
        speed = state.fix.speed_mps or 0.0
        t.add_row("gnss", f"quality {state.fix.quality}  sats {state.fix.sats}  speed {speed * 3.6:4.1f} km/h")
    if state.cmd is not None:
        if state.cmd.kind is VehicleKind.TRACKED:
            steer = (f"valve {state.cmd.valve_direction.value if state.cmd.valve_direction else '-'} "
                     f"{state.cmd.valve_flow_pct or 0:4.0f} %  target heading {state.cmd.target_heading_deg or 0:6.1f}")
        elif state.cmd.kind is VehicleKind.ISOBUS:
            estimated = state.status.curvature_1pm if state.status and state.status.curvature_1pm is not None else 0
            steer = (f"curvature {(state.cmd.curvature_1pm or 0) * 1000:+6.1f} 1/km commanded, "
                     f"{estimated * 1000:+6.1f} 1/km estimated (+ left)")
        else:
            measured = state.status.wheel_angle_deg if state.status and state.status.wheel_angle_deg is not None else 0
            steer = f"wheel target {state.cmd.target_angle_deg:+5.1f} deg, measured {measured:+5.1f} deg"
        t.add_row("steering", steer)
    active = [a for a in state.alarms.values() if a.active or a.latched]
    t.add_row("alarms", ", ".join(f"{a.code}{'' if a.active else ' (latched)'}" for a in active) or "none")
    t.add_row("services", " ".join(sorted(state.alive)))
    t.add_row("events", " | ".join(state.events[-3:]))
    return t


async def _engage(bus: ZenohBus, keys: KeySpace, mode: Mode) -> m.EngageReply | None:
    payload = m.encode(m.EngageRequest(mode=mode, requester="rowpilot demo"))
    replies = await bus.query(keys.key(Signal.SUPERVISOR_ENGAGE), payload, timeout_s=1.0)
    for raw in replies:
        try:
            return m.decode(raw, m.EngageReply)
        except MessageDecodeError:
            continue
    return None


async def _operate(args, bus: ZenohBus, keys: KeySpace, scenario: DemoScenario, state: LiveState,
                   sup: Supervisor, kills: list[tuple[str, float]], stop: asyncio.Event, out: Path,
                   work: Path) -> int:
    samples = bus.subscribe(keys.everything(), maxsize=4096, overflow=Overflow.DROP_OLDEST)
    tokens = bus.subscribe_liveliness(keys.health_all())
    started = time.monotonic()
    wanted = set(_services(scenario.kind)) | (set() if getattr(args, "no_corrections", False) else {"ntrip"})
    engaged_at: float | None = None
    caster_up_at: float | None = None
    next_engage = 0.0
    last_reply = ""
    fault: GnssFault | None = args.gnss_fault
    fault_until: float | None = None
    control = bus.publisher(keys.key(Signal.SIM_CONTROL))
    live = None
    if not args.plain and sys.stdout.isatty():
        from rich.live import Live

        live = Live(_render(state, scenario, 0.0), refresh_per_second=5, transient=False)
        live.start()
    next_print = 0.0
    printed_events = 0
    try:
        while not stop.is_set():
            now = time.monotonic()
            elapsed = now - started
            if elapsed > args.timeout_s:
                print(f"rowpilot demo: mission not complete after {args.timeout_s:.0f} s "
                      f"(mode {state.mode}: {state.reason}; last engage reply: {last_reply})", file=sys.stderr)
                break
            while (s := samples.get_nowait()) is not None:
                _ingest(state, s.key, s.payload)
            while (ch := tokens.get_nowait()) is not None:
                (state.alive.add if ch.alive else state.alive.discard)(ch.key.rsplit("/", 1)[1])
            if state.complete:
                break
            if state.mode != "auto" and now >= next_engage and wanted <= state.alive:
                reply = await _engage(bus, keys, Mode.AUTO)
                next_engage = time.monotonic() + 1.0
                if reply is not None:
                    last_reply = reply.reason
                    if reply.accepted:
                        state.engagements += 1
                        state.events.append("engaged by the demo operator")
                        if engaged_at is None:
                            engaged_at = time.monotonic()
            if fault is not None and fault_until is None and fault.row in state.rows_started:
                control.send(m.SimControl(stamp=time.time(), gnss_quality=fault.quality))
                fault_until = now + fault.duration_s
                state.events.append(f"fault injection: GNSS quality {fault.quality} for {fault.duration_s:g} s")
                state.interruptions.append(f"GNSS quality {fault.quality} on row {fault.row} at {elapsed:.1f} s")
            if fault is not None and fault_until is not None and now >= fault_until:
                control.send(m.SimControl(stamp=time.time(), gnss_quality=int(m.GgaFixQuality.RTK_FIXED)))
                state.events.append("fault injection: GNSS back to RTK fixed")
                fault = None
            if caster_up_at is not None and now >= caster_up_at:
                control.send(m.SimControl(stamp=time.time(), caster="up"))
                state.events.append("fault injection: caster back up")
                caster_up_at = None
            for name, when in list(kills):
                if engaged_at is not None and time.monotonic() - engaged_at >= when and name == "caster":
                    kills.remove((name, when))
                    control.send(m.SimControl(stamp=time.time(), caster="down"))
                    caster_up_at = time.monotonic() + CASTER_DOWN_S
                    state.events.append(f"fault injection: NTRIP caster down for {CASTER_DOWN_S:g} s")
                    state.interruptions.append(f"caster down at {time.monotonic() - started:.1f} s")
                    continue
                if engaged_at is not None and time.monotonic() - engaged_at >= when:
                    kills.remove((name, when))
                    target = sup.child(name)
                    state.events.append(f"fault injection: SIGKILL {name}")
                    state.interruptions.append(f"killed {name} at {time.monotonic() - started:.1f} s")
                    target.signal(signal.SIGKILL)
            if live is not None:
                live.update(_render(state, scenario, elapsed))
            else:
                for event in state.events[printed_events:]:
                    print(f"t={elapsed:6.1f}s event: {event}", flush=True)
                printed_events = len(state.events)
            if live is None and now >= next_print:
                nav = state.nav
                print(f"t={elapsed:6.1f}s mode={state.mode:6s} "
                      + (f"seg={nav.segment} {nav.segment_kind:8s} row={nav.row} xte={nav.xte_m * 100:+6.1f}cm "
                         f"progress={nav.progress * 100:5.1f}%" if nav else "waiting for the navigator")
                      + (f" alarms={','.join(c for c, a in state.alarms.items() if a.active)}"
                         if any(a.active for a in state.alarms.values()) else ""), flush=True)
                next_print = now + 2.0
            try:
                await asyncio.wait_for(stop.wait(), 0.1)
            except asyncio.TimeoutError:
                pass
        if stop.is_set():
            return EXIT_INTERRUPTED
    finally:
        if live is not None:
            live.stop()
    # Complete or timed out: the report is written either way (it says which).
    await _engage(bus, keys, Mode.MANUAL)
    # The report comes from the recording, so `rowpilot report demo.mcap` agrees with it.
    await sup.child("record").stop()
    from rowpilot.services.recorder.report import report_recording

    summary = report_recording(out / "demo.mcap", out, vehicle=keys.vehicle)
    doc = json.loads(summary.json.read_text())
    doc["demo"] = {"vehicle": keys.vehicle, "kind": scenario.kind.value, "rows": scenario.rows,
                   "row_length_m": scenario.row_length_m, "speed_kmh": scenario.speed_kmh,
                   "duration_s": round(time.monotonic() - started, 1), "engagements": state.engagements,
                   "interruptions": state.interruptions}
    doc["mission_complete"] = bool(summary.mission_complete)
    summary.json.write_text(json.dumps(doc, indent=2) + "\n")
    print()
    print(f"mission {'complete' if summary.mission_complete else 'NOT complete'} in "
          f"{time.monotonic() - started:.1f} s; engagements {state.engagements}")
    for line in state.interruptions:
        print(f"  interruption: {line}")
    print(summary.table.markdown())
    print(f"report: {summary.markdown}")
    return EXIT_OK if summary.mission_complete else EXIT_FAILED
