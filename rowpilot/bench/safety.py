"""``rowpilot bench safety``: how fast every safety path ends auto, on the whole
wheeled vehicle as real processes.

Set-up (:class:`VehicleRig`): a Zenoh router in this process on a free loopback
port; the wheeled simulator with a tap on its CAN bus (sim/bus_tap.py:
the ECU emulator behind slcan on a pty, the GNSS and compass ptys, and a record
of every 0x005 frame, 0x006 status, torque crossing and ECU mode change on
``rowpilot/<v>/test/bus``, all stamped with ``time.monotonic()``); and ``gnss``,
``compass``, ``navigator`` (one 2 km row), ``steering``, ``bridge-can`` and
``supervisor`` as separate processes, clients of the router. Every trip starts
from an operator's engage request on ``supervisor/engage`` with auto frames on
the bus, and is timed to the first manual frame (Data[0] != 2) read off the bus.

Figures (``n``, ``median``, ``p99``, ``max`` in ms, services/runtime/stats.py):

- ``torque_to_manual_ms``: the ECU's measured column torque crossing ±800 mV
  (the control tick that sampled it) -> the bridge's manual 0x005 on the bus.
  The ECU reports the torque in its 50 Hz 0x006, so this includes up to one
  status period (``torque_to_status_frame_ms`` shows that part).
- ``bridge_receipt_to_manual_ms``: the first 0x006 showing the override written
  to the pty -> the manual 0x005 read back (bounds the bridge's own receipt ->
  send from above: both pty hops are included).
- ``status_silence_to_manual_ms``: the ECU's last 0x006 before it goes silent
  -> the manual frame (supervisor: steer/status older than 200 ms).
- ``kill_to_manual_ms``: SIGKILL of each required service and of the supervisor
  -> the manual frame; for ``bridge-can`` (nothing left to send frames) -> the
  ECU leaving auto on its own 200 ms timeout.
- ``decision_ms``: every trip's ``supervisor/mode`` (manual) received here minus
  its ``stamp``, which is the receipt time of the input that tripped it (or the
  timer tick that found the silence) in the supervisor: the decision, the event
  log's fsync and one Zenoh hop to this process.
- ``auto_frames_after_trip``: mode-2 frames on the bus after a trip's first
  manual frame and before the next engage request, over every trip (must be 0).
- ``harness_lagged_trips``: trips during which the harness itself ran more than
  5 ms late (a loaded machine): their figures include the instrument's delay.
- ``records_lost``: tap records neither received nor fetched again from the
  harness's history (must be 0, or the count above would not be proven);
  ``records_refetched``: those Zenoh dropped under load and fetched again.
- ``goals_met``: each figure against its goal: torque p99 < 20 ms end
  to end and < 5 ms from the bridge's receipt; status silence p99 <= 210 ms;
  every kill p99 < 250 ms; no auto frame after a trip.

The harness is a test-support script of the source tree (it runs the simulator's
own pieces, so it lives with the tests); this benchmark needs a checkout.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import Mode, VehicleKind
from rowpilot.services.runtime.stats import summary
from rowpilot.demo.scenario import DemoScenario, vehicle_toml
from rowpilot.services.navigator.mission import save_mission
from rowpilot.services.runtime.clock import to_wall
from rowpilot.services.runtime.bus import Overflow, Publisher, ZenohBus
from rowpilot.services.runtime.config import SupervisorConfig, ZenohMode, ZenohSettings
from rowpilot.services.runtime.zenoh_session import open_session

HARNESS_MODULE: Final = "rowpilot.sim.bus_tap"
BUS_SUFFIX: Final = "test/bus"  # sim/bus_tap.py
CONTROL_SUFFIX: Final = "test/control"
HISTORY_SUFFIX: Final = "test/bus_history"

RTK_FIXED: Final = int(m.GgaFixQuality.RTK_FIXED)
AUTO_BYTE: Final = 2  # 0x005 Data[0]: 2 = auto, anything else is manual to the ECU
SERVICES: Final = ("gnss", "compass", "navigator", "steering", "bridge-can", "supervisor")
KILLABLE: Final = ("gnss", "navigator", "steering", "bridge-can", "supervisor")
DRIVER_TORQUE_NM: Final = 15.0  # 80 mV/N·m (sim/wheeled.py): 1200 mV, a driver grabbing the wheel
STATUS_PERIOD_S: Final = 0.02  # 0x006 at 50 Hz (spec)
AUTO_FRAMES_TO_CONFIRM: Final = 5  # engaged = this many consecutive mode-2 frames on the bus
# The safety goals (docs/design.md "Timing goal"; the 200 ms rules plus 10 ms).
GOAL_TORQUE_MS: Final = 20.0
GOAL_BRIDGE_MS: Final = 5.0
GOAL_SILENCE_MS: Final = 210.0
GOAL_KILL_MS: Final = 250.0
HARNESS_LAG_MS: Final = 5.0  # the harness ran this late during a trip: listed (its timing is the instrument's)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--torque-trips", type=int, default=30, help="driver torque overrides to time")
    parser.add_argument("--silence-trips", type=int, default=20, help="ECU status silences to time")
    parser.add_argument("--kills", type=int, default=5, help="SIGKILLs of each service")
    parser.add_argument("--keep", type=Path, default=None, help="keep configs and service logs in this directory")


async def run(args: argparse.Namespace) -> dict:
    with contextlib.ExitStack() as stack:
        work = args.keep or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rowpilot-safety-")))
        work.mkdir(parents=True, exist_ok=True)
        rig = VehicleRig(RigSettings(), work)
        try:
            await rig.start()
            return await _measure(rig, args)
        finally:
            await rig.close()


async def _measure(rig: VehicleRig, args: argparse.Namespace) -> dict:
    torque, receipt, to_status, silence = [], [], [], []
    kills: dict[str, list[float]] = {name: [] for name in KILLABLE}
    trips: list[Trip] = []
    for _ in range(args.torque_trips):
        trip = await rig.torque_trip()
        torque.append(trip.latency_ms)
        receipt.append(trip.extra["receipt_to_manual_ms"])
        to_status.append(trip.extra["crossing_to_status_ms"])
        trips.append(trip)
        await rig.finish(trip)
    for _ in range(args.silence_trips):
        trip = await rig.silence_trip()
        silence.append(trip.latency_ms)
        trips.append(trip)
        await rig.finish(trip)
    for name in KILLABLE:
        for _ in range(args.kills):
            trip = await rig.kill_trip((name,))
            kills[name].append(trip.latency_ms)
            trips.append(trip)
            await rig.finish(trip)
            await rig.restart((name,))
    await rig.tap.settled()
    rig.count_auto_after_trip()
    return {
        "torque_to_manual_ms": summary(torque),
        "torque_to_status_frame_ms": summary(to_status),
        "bridge_receipt_to_manual_ms": summary(receipt),
        "status_silence_to_manual_ms": summary(silence),
        "kill_to_manual_ms": {name: summary(values) for name, values in kills.items()},
        "decision_ms": summary(rig.modes.decision_ms()),
        "auto_frames_after_trip": rig.auto_frames_after_trip,
        "incidents": rig.incidents,
        "records_lost": rig.tap.lost,
        "records_refetched": rig.tap.refetched,
        "harness_lagged_trips": [{"cause": t.cause, "latency_ms": round(t.latency_ms, 3),
                                  "harness_lag_ms": round(t.harness_lag_ms, 3)}
                                 for t in trips if t.harness_lag_ms > HARNESS_LAG_MS],
        "goals_met": _goals(torque, receipt, silence, kills, rig.auto_frames_after_trip),
        "cpus": os.cpu_count(),
        "load_1min": round(os.getloadavg()[0], 2),
    }


def _goals(torque: list[float], receipt: list[float], silence: list[float], kills: dict[str, list[float]],
           auto_after: int) -> dict[str, bool]:
    """The safety benchmark goals, each true when met (p99 of what was measured)."""
    def p99(values: list[float]) -> float:
        return summary(values)["p99"] if values else math.nan

    return {
        "torque_to_manual_p99_under_20_ms": p99(torque) < GOAL_TORQUE_MS,
        "bridge_receipt_to_manual_p99_under_5_ms": p99(receipt) < GOAL_BRIDGE_MS,
        "status_silence_to_manual_p99_within_210_ms": p99(silence) <= GOAL_SILENCE_MS,
        "kill_to_manual_p99_under_250_ms": all(p99(v) < GOAL_KILL_MS for v in kills.values() if v),
        "zero_auto_frames_after_trip": auto_after == 0,
    }


# -- the rig ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RigSettings:
    """The vehicle the rig runs: the demo's wheeled tractor on one long row."""

    vehicle: str = "safety1"
    speed_kmh: float = 5.0
    row_length_m: float = 2000.0
    start_north_m: float = 5.0
    seed: int = 1
    log_level: str = "INFO"

    def scenario(self) -> DemoScenario:
        # One straight row, started on its line: every engage begins with |xte| ~ 0.
        return DemoScenario(VehicleKind.WHEELED, 1, self.row_length_m, 10.0, self.speed_kmh,
                            start_offset_m=0.0, start_behind_m=-self.start_north_m)


@dataclass(frozen=True)
class Trip:
    """One timed trip: ``fault_t`` (the cause) to ``manual_t`` (the first manual frame)."""

    cause: str
    fault_t: float
    manual_t: float
    engaged_t: float
    extra: dict[str, Any] = field(default_factory=dict)
    reason: str = ""  # the supervisor's, when it gave one

    @property
    def latency_ms(self) -> float:
        return (self.manual_t - self.fault_t) * 1000.0

    @property
    def harness_lag_ms(self) -> float:
        """The worst lateness of the harness itself between the fault and the manual
        frame (its timing is the instrument's: beyond a few ms, the figure is not the system's)."""
        return self.extra.get("harness_lag_ms", 0.0)


class Changes:
    """Wakes whoever waits for a condition when something it reads has changed."""

    def __init__(self) -> None:
        self._event = asyncio.Event()

    def notify(self) -> None:
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def until(self, probe: Callable[[], Any], timeout_s: float, what: Callable[[], str]) -> Any:
        """The first non-None result of ``probe()``, re-tried on every change."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            event = self._event
            found = probe()
            if found is not None:
                return found
            remaining = deadline - loop.time()
            if remaining <= 0.0:
                raise TimeoutError(what())
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(event.wait(), remaining)


class BusTap:
    """The harness's records (``test/bus``) in ``seq`` order, with waiting.

    ``records[i]`` is the record numbered ``i``. A record Zenoh dropped on the way
    is a hole (None) until it has been fetched again from the harness's history
    queryable; :meth:`first` never looks past a hole, so "the first manual frame"
    is the first one there was, not the first one that arrived.
    """

    def __init__(self, bus: ZenohBus, prefix: str) -> None:
        self.records: list[dict[str, Any] | None] = []
        self.refetched = 0  # records that had to be fetched again
        self.lost = 0  # records that could not be fetched (must stay 0)
        self.changes = Changes()
        self._bus = bus
        self._history_key = f"{prefix}/{HISTORY_SUFFIX}"
        self._fetches: set[asyncio.Task] = set()
        self._inbox = bus.subscribe(f"{prefix}/{BUS_SUFFIX}", maxsize=1_000_000, overflow=Overflow.DROP_NEWEST)

    async def pump(self) -> None:
        async for sample in self._inbox:
            record = json.loads(sample.payload)
            seq = record["seq"]
            if seq >= len(self.records):
                missing = len(self.records)
                self.records.extend([None] * (seq + 1 - len(self.records)))
                if seq > missing:
                    self._fetch(missing, seq)
            self.records[seq] = record
            self.changes.notify()

    def _fetch(self, first: int, end: int) -> None:
        task = asyncio.create_task(self._refill(first, end))
        self._fetches.add(task)
        task.add_done_callback(self._fetches.discard)

    async def _refill(self, first: int, end: int) -> None:
        payload = json.dumps({"from": first, "to": end}).encode()
        for _attempt in range(5):
            for raw in await self._bus.query(self._history_key, payload, timeout_s=2.0):
                for line in raw.splitlines():
                    record = json.loads(line)
                    if self.records[record["seq"]] is None:
                        self.records[record["seq"]] = record
                        self.refetched += 1
            if all(self.records[i] is not None for i in range(first, end)):
                self.changes.notify()
                return
        self.lost += sum(1 for i in range(first, end) if self.records[i] is None)
        for i in range(first, end):  # give up: unblock the readers (and count it)
            if self.records[i] is None:
                self.records[i] = {"seq": i, "kind": "lost", "t": math.nan}
        self.changes.notify()

    def complete(self) -> list[dict[str, Any]]:
        """The records up to the first hole."""
        out = []
        for record in self.records:
            if record is None:
                break
            out.append(record)
        return out

    async def first(self, match: Callable[[dict[str, Any]], bool], timeout_s: float, start: int = 0) -> dict[str, Any]:
        """The first record from number ``start`` on that matches (waiting for it)."""
        scanned = start

        def probe() -> dict[str, Any] | None:
            nonlocal scanned
            while scanned < len(self.records):
                record = self.records[scanned]
                if record is None:
                    return None  # a hole being fetched: what it holds may come first
                scanned += 1
                if match(record):
                    return record
            return None

        return await self.changes.until(probe, timeout_s, lambda: "no matching record on the bus tap")

    async def settled(self, timeout_s: float = 5.0) -> None:
        """Wait until no hole is left (every dropped record fetched again)."""
        await self.changes.until(lambda: True if None not in self.records else None, timeout_s,
                                 lambda: f"bus tap records still missing: {self.records.count(None)}")

    def frames(self, after_t: float, before_t: float = math.inf) -> list[dict[str, Any]]:
        return [r for r in self.records if r is not None and r["kind"] == "frame" and after_t < r["t"] < before_t]

    def of(self, kind: str, after_t: float = -math.inf) -> list[dict[str, Any]]:
        """The records of one kind from ``after_t`` on, in order."""
        return [r for r in self.records if r is not None and r["kind"] == kind and r["t"] >= after_t]

    def last(self, kind: str, before_t: float,
             where: Callable[[dict[str, Any]], bool] = lambda r: True) -> dict[str, Any] | None:
        return next((r for r in reversed(self.records)
                     if r is not None and r["kind"] == kind and r["t"] < before_t and where(r)), None)

    async def consecutive_auto(self, after_t: float, n: int, timeout_s: float) -> float:
        """Wait for ``n`` consecutive auto frames after ``after_t``; the first one's time."""
        run: list[float] = []

        def match(r: dict[str, Any]) -> bool:
            if r["kind"] != "frame" or r["t"] <= after_t:
                return False
            if r["mode"] != AUTO_BYTE:
                run.clear()
                return False
            run.append(r["t"])
            return len(run) >= n

        await self.first(match, timeout_s)
        return run[0]


class ModeWatch:
    """``supervisor/mode`` as received here: the changes, with receipt times."""

    def __init__(self, bus: ZenohBus, keys: KeySpace) -> None:
        self.latest: m.SupervisorMode | None = None
        self.changes: list[tuple[float, m.SupervisorMode]] = []
        self._changed = Changes()
        self._inbox = bus.subscribe(keys.key(Signal.SUPERVISOR_MODE), maxsize=4096, overflow=Overflow.DROP_OLDEST)

    async def pump(self) -> None:
        async for sample in self._inbox:
            try:
                msg = m.decode(sample.payload, m.SupervisorMode, sample.key)
            except MessageDecodeError:
                continue  # the malformed-payload test publishes garbage here too
            previous = self.latest
            self.latest = msg
            if previous is None or previous.seq != msg.seq or previous.mode is not msg.mode:
                self.changes.append((sample.received, msg))  # monotonic: the tap's clock
                self._changed.notify()

    async def manual_after(self, t: float, timeout_s: float) -> tuple[float, m.SupervisorMode]:
        """The first change to manual received at or after ``t``."""
        def probe() -> tuple[float, m.SupervisorMode] | None:
            return next(((r, msg) for r, msg in self.changes if r >= t and msg.mode is Mode.MANUAL), None)

        return await self._changed.until(probe, timeout_s, lambda: "the supervisor did not leave auto")

    def decision_ms(self) -> list[float]:
        """Receipt here minus stamp, for every trip (see the module docstring)."""
        # The stamp is the supervisor's wall clock: both wall clocks are this machine's.
        return [(to_wall(received) - msg.stamp) * 1000.0 for received, msg in self.changes
                if msg.mode is Mode.MANUAL and msg.reason.startswith("trip:")]


class Liveliness:
    """Which ``health/<service>`` tokens are present."""

    def __init__(self, bus: ZenohBus, keys: KeySpace) -> None:
        self.alive: set[str] = set()
        self._changed = Changes()
        self._inbox = bus.subscribe_liveliness(keys.health_all(), maxsize=4096)

    async def pump(self) -> None:
        async for change in self._inbox:
            name = change.key.rsplit("/", 1)[-1]
            (self.alive.add if change.alive else self.alive.discard)(name)
            self._changed.notify()

    async def wait(self, names: tuple[str, ...], alive: bool, timeout_s: float) -> None:
        def probe() -> bool | None:
            return True if all((name in self.alive) is alive for name in names) else None

        def what() -> str:
            return f"liveliness of {names} not {'present' if alive else 'gone'} (present: {sorted(self.alive)})"

        await self._changed.until(probe, timeout_s, what)


class _Proc:
    """One child process in its own process group, its stderr in a log file."""

    def __init__(self, name: str, argv: list[str], log_file: Path) -> None:
        self.name = name
        self.argv = argv
        self.log_file = log_file
        self.popen: subprocess.Popen | None = None

    def start(self, stdout: int | None = subprocess.DEVNULL) -> subprocess.Popen:
        # ROWPILOT_PARENT_PID: the child asks for SIGTERM when this process dies
        # (rowpilot/cli.py), so a killed benchmark or test leaves nothing behind.
        env = dict(os.environ, PYTHONUNBUFFERED="1", ROWPILOT_PARENT_PID=str(os.getpid()))
        with open(self.log_file, "ab") as err:
            self.popen = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=stdout, stderr=err, env=env,
                                          start_new_session=True, cwd=self.log_file.parent)
        return self.popen

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def kill(self) -> None:
        if self.popen is not None and self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)

    def reap(self, timeout_s: float = 10.0) -> None:
        if self.popen is None:
            return
        self.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=timeout_s)
        if self.popen.stdout is not None:
            self.popen.stdout.close()

    def log_tail(self, lines: int = 8) -> str:
        try:
            return "\n".join(self.log_file.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


# The simulator's own config names no devices (it creates them); the config
# checks refuse an empty CAN channel, so these stand in.
_PLACEHOLDER_DEVICES: Final = {"gnss": "/dev/null", "compass": "/dev/null", "ecu": "created-by-the-simulator"}


HARNESS_NICE: Final = -10


def _prefer(pid: int) -> None:
    """Run the harness ahead of the services when allowed (root): it plays the ECU,
    which has a CPU of its own on the vehicle, and it is the instrument, whose
    lateness would count as the system's. Without the privilege it runs as is."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, pid, HARNESS_NICE)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class VehicleRig:
    """The whole wheeled vehicle as processes, operated and timed from here."""

    def __init__(self, settings: RigSettings, work: Path) -> None:
        self.settings = settings
        self.work = work
        self.keys = KeySpace(settings.vehicle)
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.procs: dict[str, _Proc] = {}
        self.devices: dict[str, str] = {}
        self.config_file = work / "vehicle.toml"
        self.event_log = work / "events.jsonl"
        self._router: Any = None
        self._tasks: list[asyncio.Task] = []
        self._publishers: dict[str, Publisher] = {}
        self._tripped_at: float | None = None
        self._tripped_cause = ""
        self._random = random.Random(settings.seed)
        self.incidents: list[dict[str, Any]] = []  # trips followed by an auto frame
        self.auto_frames_after_trip = 0
        self.nav_state: m.NavState | None = None
        self.diagnostics: dict[str, tuple[float, m.Diagnostics]] = {}
        self._diag_changes = Changes()
        self.torque_threshold_mv = SupervisorConfig().torque_threshold_mv
        self.bus: ZenohBus
        self.tap: BusTap
        self.modes: ModeWatch
        self.health: Liveliness

    # -- start and stop -------------------------------------------------------------------

    async def start(self) -> None:
        s = self.settings
        scenario = s.scenario()
        self._router = open_session(ZenohSettings(mode=ZenohMode.ROUTER, connect=(), listen=(self.endpoint,)))
        self.bus = await ZenohBus.connect(ZenohSettings(connect=(self.endpoint,)))
        self.tap = BusTap(self.bus, self.keys.prefix)
        self.modes = ModeWatch(self.bus, self.keys)
        self.health = Liveliness(self.bus, self.keys)
        self._tasks = [asyncio.create_task(x.pump()) for x in (self.tap, self.modes, self.health)]
        self._tasks += [asyncio.create_task(self._watch_nav()), asyncio.create_task(self._watch_diagnostics())]
        mission_file = self.work / "mission.json"
        save_mission(scenario.mission(), mission_file)
        sim_cfg = self.work / "sim.toml"
        sim_cfg.write_text(vehicle_toml(scenario, s.vehicle, self.endpoint,
                                        _PLACEHOLDER_DEVICES, str(self.event_log),
                                        str(mission_file)))
        harness = self._proc("sim", [sys.executable, "-m", HARNESS_MODULE, "--config", str(sim_cfg), "--connect", self.endpoint,
                                     "--seed", str(s.seed), "--speed-kmh", str(s.speed_kmh),
                                     "--start", f"0,{s.start_north_m},0", "--log-level", s.log_level])
        popen = harness.start(stdout=subprocess.PIPE)
        _prefer(popen.pid)
        self.devices = await asyncio.wait_for(asyncio.to_thread(_read_devices, popen, 3), 60.0)
        self.config_file.write_text(vehicle_toml(scenario, s.vehicle, self.endpoint, self.devices,
                                                 str(self.event_log), str(mission_file)))
        for name in SERVICES:
            self._proc(name, [sys.executable, "-m", "rowpilot", name, "--config", str(self.config_file),
                              "--log-level", s.log_level]).start()
        await self.health.wait(("sim", *SERVICES), True, 60.0)

    async def _watch_nav(self) -> None:
        async for sample in self.bus.subscribe(self.keys.key(Signal.NAV_STATE), maxsize=64):
            with contextlib.suppress(MessageDecodeError):
                self.nav_state = m.decode(sample.payload, m.NavState, sample.key)

    async def _watch_diagnostics(self) -> None:
        async for sample in self.bus.subscribe(self.keys.diagnostics_all(), maxsize=256):
            with contextlib.suppress(MessageDecodeError):
                diag = m.decode(sample.payload, m.Diagnostics, sample.key)
                self.diagnostics[diag.service] = (sample.received, diag)
                self._diag_changes.notify()

    async def diagnostics_after(self, service: str, t: float, timeout_s: float = 5.0) -> m.Diagnostics:
        """The first ``diag/<service>`` received after ``t`` (they come once a second)."""
        def probe() -> m.Diagnostics | None:
            received, diag = self.diagnostics.get(service, (0.0, None))
            return diag if received > t else None

        return await self._diag_changes.until(probe, timeout_s, lambda: f"no diag/{service} since {t:.3f}")

    def _proc(self, name: str, argv: list[str]) -> _Proc:
        proc = _Proc(name, argv, self.work / f"{name}.log")
        self.procs[name] = proc
        return proc

    async def close(self) -> None:
        for proc in self.procs.values():
            proc.kill()
        for proc in self.procs.values():
            await asyncio.to_thread(proc.reap)
        for task in self._tasks:
            task.cancel()
        if hasattr(self, "bus"):
            self.bus.close()
        if self._router is not None:
            self._router.close()

    def dead(self) -> list[str]:
        """Processes that have exited (none should, unless killed on purpose)."""
        return [name for name, proc in self.procs.items() if not proc.alive]

    # -- operating ------------------------------------------------------------------------

    async def ask(self, mode: Mode, requester: str = "rowpilot bench safety") -> m.EngageReply | None:
        payload = m.encode(m.EngageRequest(mode=mode, requester=requester))
        for raw in await self.bus.query(self.keys.key(Signal.SUPERVISOR_ENGAGE), payload, timeout_s=1.0):
            with contextlib.suppress(MessageDecodeError):
                return m.decode(raw, m.EngageReply)
        return None

    def publisher(self, key: str) -> Publisher:
        """A declared publisher per key, kept (a one-off put would declare one each time)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.bus.publisher(key)
        return pub

    def sim_control(self, control: m.SimControl) -> None:
        """Fault injection through the simulator's own ``sim/control``."""
        self.publisher(self.keys.key(Signal.SIM_CONTROL)).send(control)

    def test_control(self, doc: dict[str, float | bool]) -> None:
        """The harness's ``test/control`` (sim/bus_tap.py)."""
        self.publisher(f"{self.keys.prefix}/{CONTROL_SUFFIX}").put(json.dumps(doc).encode())

    def clear_faults(self) -> None:
        self.sim_control(m.SimControl(stamp=time.monotonic(), driver_torque_nm=0.0, gnss_quality=RTK_FIXED,
                                      gnss_silent=False, compass_silent=False, steering_silent=False,
                                      speed_mps=self.settings.speed_kmh / 3.6))
        self.test_control({"gnss_heading_silent": False})

    async def engage(self, timeout_s: float = 30.0) -> float:
        """As an operator: faults cleared, the vehicle back on its line with straight
        wheels, engage requested until accepted, then auto frames confirmed on the
        bus. Returns the time of the accepted request. Before asking, the mode-2
        frames since the last trip's first manual frame are counted
        (:attr:`auto_frames_after_trip`): "after a trip" ends here."""
        await self.tap.settled()
        self.count_auto_after_trip()
        if self.modes.latest is not None and self.modes.latest.mode is Mode.AUTO:
            await self.ask(Mode.MANUAL)
        self.clear_faults()
        self.test_control({"place_east_m": 0.0, "place_heading_deg": 0.0, "straighten": True})
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        reason = "no reply"
        while loop.time() < deadline:
            asked = time.monotonic()
            reply = await self.ask(Mode.AUTO)
            if reply is not None and reply.accepted:
                await self.tap.consecutive_auto(asked, AUTO_FRAMES_TO_CONFIRM, 3.0)
                return asked
            reason = reply.reason if reply is not None else "no reply"
            await asyncio.sleep(0.1)
        raise TimeoutError(f"engage refused for {timeout_s:.0f} s: {reason}; dead: {self.dead()}")

    def count_auto_after_trip(self) -> int:
        """Mode-2 frames since the last trip's first manual frame (added to the total)."""
        if self._tripped_at is None:
            return 0
        n = self.auto_frames_since(self._tripped_at)
        if n:
            frames = self.tap.frames(self._tripped_at - 0.1)
            self.incidents.append({"cause": self._tripped_cause, "manual_t": self._tripped_at,
                                   "frames": [(round(r["t"] - self._tripped_at, 4), r["mode"]) for r in frames][:40]})
        self.auto_frames_after_trip += n
        self._tripped_at = None
        return n

    def auto_frames_since(self, t: float) -> int:
        return sum(1 for r in self.tap.frames(t) if r["mode"] == AUTO_BYTE)

    async def first_manual(self, after_t: float, timeout_s: float = 5.0) -> dict[str, Any]:
        return await self.tap.first(lambda r: r["kind"] == "frame" and r["t"] >= after_t and r["mode"] != AUTO_BYTE,
                                    timeout_s)

    async def finish(self, trip: Trip, hold_s: float = 0.3) -> int:
        """Hold in manual, then the mode-2 frames after the trip's first manual frame
        so far (counted again, to the next engage, by :meth:`engage`)."""
        await asyncio.sleep(hold_s)
        await self.tap.settled()
        return self.auto_frames_since(trip.manual_t)

    async def _tripped(self, cause: str, fault_t: float, manual: dict[str, Any], engaged: float,
                       extra: dict[str, Any] | None = None, supervised: bool = True) -> Trip:
        """The trip record, with the supervisor's reason when it is alive to give one."""
        self._tripped_at = manual["t"]
        self._tripped_cause = cause
        reason = ""
        if supervised:
            _received, msg = await self.modes.manual_after(engaged, 5.0)
            reason = msg.reason
        lags = [r["lag_ms"] for r in self.tap.of("lag", fault_t - 0.05) if r["t"] <= manual["t"] + 0.05]
        return Trip(cause, fault_t, manual["t"], engaged, {**(extra or {}), "harness_lag_ms": max(lags, default=0.0)},
                    reason)

    async def hold_auto(self, duration_s: float) -> int:
        """Stay engaged ``duration_s``; the manual frames seen meanwhile (0 expected)."""
        since = time.monotonic()
        await asyncio.sleep(duration_s)
        return sum(1 for r in self.tap.frames(since) if r["mode"] != AUTO_BYTE)

    # -- the trips ------------------------------------------------------------------------

    async def torque_trip(self) -> Trip:
        """The driver grabs the wheel (sim/control driver_torque_nm), timed from the
        ECU's torque sample beyond the threshold."""
        engaged = await self.engage()
        # engage() returns on a received frame, so at a fixed phase of the 50 Hz
        # loops: a random delay over one period makes the crossing fall anywhere
        # between two 0x006 frames, as a driver's grab does.
        await asyncio.sleep(self._random.uniform(0.0, STATUS_PERIOD_S))
        start = len(self.tap.records)
        injected = time.monotonic()
        self.sim_control(m.SimControl(stamp=time.monotonic(), driver_torque_nm=DRIVER_TORQUE_NM))
        try:
            crossing = await self.tap.first(lambda r: r["kind"] == "torque" and r["over"] and r["t"] >= injected,
                                            3.0, start)

            def shows_override(r: dict[str, Any]) -> bool:
                return (r["kind"] == "status" and r["t"] >= crossing["t"]
                        and (abs(r["torque_mv"]) > self.torque_threshold_mv or "driver_override" in r["faults"]))

            status = await self.tap.first(shows_override, 3.0, start)
            # Nothing before the crossing can be this trip's frame.
            manual = await self.first_manual(crossing["t"])
        finally:
            self.sim_control(m.SimControl(stamp=time.monotonic(), driver_torque_nm=0.0))
        return await self._tripped("torque", crossing["t"], manual, engaged, {
            "receipt_to_manual_ms": (manual["t"] - status["t"]) * 1000.0,
            "crossing_to_status_ms": (status["t"] - crossing["t"]) * 1000.0,
        })

    async def silence_trip(self) -> Trip:
        """The ECU stops answering (sim/control steering_silent), timed from its last 0x006."""
        engaged = await self.engage()
        injected = time.monotonic()
        self.sim_control(m.SimControl(stamp=time.monotonic(), steering_silent=True))
        try:
            manual = await self.first_manual(injected)
        finally:
            self.sim_control(m.SimControl(stamp=time.monotonic(), steering_silent=False))
        last = self.tap.last("status", manual["t"])
        assert last is not None
        return await self._tripped("status_silence", last["t"], manual, engaged)

    async def gnss_silence_trip(self) -> Trip:
        """The receiver stops talking, timed from its last epoch."""
        engaged = await self.engage()
        injected = time.monotonic()
        self.sim_control(m.SimControl(stamp=time.monotonic(), gnss_silent=True))
        try:
            manual = await self.first_manual(injected)
        finally:
            self.sim_control(m.SimControl(stamp=time.monotonic(), gnss_silent=False))
        last = self.tap.last("gnss", manual["t"], lambda r: r["written"])
        assert last is not None
        return await self._tripped("gnss_silence", last["t"], manual, engaged)

    async def gnss_quality_trip(self, quality: int, timeout_s: float = 5.0) -> Trip:
        """The fix quality drops to ``quality``, timed from the first epoch written with it."""
        engaged = await self.engage()
        start = len(self.tap.records)
        injected = time.monotonic()
        self.sim_control(m.SimControl(stamp=time.monotonic(), gnss_quality=quality))
        try:
            first = await self.tap.first(lambda r: r["kind"] == "gnss" and r["t"] >= injected
                                         and r["quality"] == quality, 3.0, start)
            manual = await self.first_manual(injected, timeout_s)
        finally:
            self.sim_control(m.SimControl(stamp=time.monotonic(), gnss_quality=RTK_FIXED))
        return await self._tripped(f"gnss_quality_{quality}", first["t"], manual, engaged)

    async def compass_trip(self, hold_s: float = 0.5) -> Trip:
        """Compass silence while it is the only heading source (the dual-antenna
        heading lost first). ``extra`` holds the manual frames seen while only one of
        the two heading sources was silent (0 expected: either source will do)."""
        engaged = await self.engage()
        self.sim_control(m.SimControl(stamp=time.monotonic(), compass_silent=True))
        compass_only = await self.hold_auto(hold_s)  # gnss/heading still there
        self.sim_control(m.SimControl(stamp=time.monotonic(), compass_silent=False))
        self.test_control({"gnss_heading_silent": True})
        heading_only = await self.hold_auto(hold_s)  # compass/attitude still there
        injected = time.monotonic()
        self.sim_control(m.SimControl(stamp=time.monotonic(), compass_silent=True))
        try:
            manual = await self.first_manual(injected)
        finally:
            self.sim_control(m.SimControl(stamp=time.monotonic(), compass_silent=False))
            self.test_control({"gnss_heading_silent": False})
        last = self.tap.last("compass", manual["t"])
        assert last is not None
        return await self._tripped("compass_silence", last["t"], manual, engaged, {
            "manual_frames_compass_silent_with_gnss_heading": compass_only,
            "manual_frames_gnss_heading_lost_with_compass": heading_only,
        })

    async def xte_trip(self, shift_m: float, track_s: float = 0.5) -> Trip:
        """The vehicle moved ``shift_m`` to its left at once, timed from the move."""
        engaged = await self.engage()
        await asyncio.sleep(track_s)
        nav = self.nav_state
        start = len(self.tap.records)
        self.test_control({"shift_left_m": shift_m})
        moved = await self.tap.first(lambda r: r["kind"] == "control" and "shift_left_m" in r, 3.0, start)
        manual = await self.first_manual(moved["t"])
        return await self._tripped("xte", moved["t"], manual, engaged,
                                   {"xte_before_m": None if nav is None else nav.xte_m})

    async def kill_trip(self, names: tuple[str, ...]) -> Trip:
        """SIGKILL ``names`` at once; timed to the first manual frame, or with the
        bridge among them (no one left to send one) to the ECU leaving auto."""
        engaged = await self.engage()
        killed = time.monotonic()
        for name in names:
            self.procs[name].kill()
        if "bridge-can" in names:
            ended = await self.tap.first(lambda r: r["kind"] == "ecu" and r["t"] >= killed and r["mode"] != "auto",
                                         5.0)
            last = self.tap.last("frame", ended["t"])
            extra = {"last_frame_to_ecu_manual_ms": (ended["t"] - last["t"]) * 1000.0 if last else math.nan}
        else:
            ended = await self.first_manual(killed)
            extra = {}
        return await self._tripped("kill " + "+".join(names), killed, ended, engaged, extra,
                                   supervised="supervisor" not in names)

    async def restart(self, names: tuple[str, ...]) -> None:
        """Start killed services again (once their tokens are gone), until alive."""
        for name in names:
            proc = self.procs[name]
            await asyncio.to_thread(proc.reap)
            await self.health.wait((name,), False, 10.0)
            proc.start()
        await self.health.wait(names, True, 60.0)


def _read_devices(popen: subprocess.Popen, n: int) -> dict[str, str]:
    """The harness's device lines on stdout (as ``rowpilot sim`` prints them)."""
    assert popen.stdout is not None
    devices: dict[str, str] = {}
    while len(devices) < n:
        line = popen.stdout.readline()
        if not line:
            raise RuntimeError("the ECU harness exited before naming its devices")
        doc = json.loads(line)
        devices[doc["device"]] = doc["path"]
    return devices
