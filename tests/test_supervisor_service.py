"""The supervisor shell on the in-process bus: engage via the queryable, trips
published at once, the grant refreshed at 50 Hz, the log written first.

The event log's disk fills up (a 64 KiB tmpfs; an injected ENOSPC writer where
mount is not permitted) and frees again: the engagement that cannot be recorded
is answered refused, EVENT_LOG_FAILED is raised, engage is refused while full,
and once a filler file is deleted the condition clears by itself and the next
engage is accepted, with rotation going on and nothing torn on disk. The real
process: a path that cannot hold the log exits 2 with one line, and a 1 GB log
costs no memory at start.
"""

import asyncio
import errno
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import Mode, VehicleKind
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import default_vehicle_config, replace_section
from rowpilot.services.runtime.service import serve
from rowpilot.services.supervisor import eventlog as eventlog_mod
from rowpilot.services.supervisor import main as sup_main
from rowpilot.services.supervisor.eventlog import read_tail

KEYS = KeySpace("sv1")
SERVICES = ("gnss", "navigator", "steering", "bridge-can")


async def _feeder(bus: FakeBus, torque: dict, stop: asyncio.Event):
    pubs = {s: bus.publisher(KEYS.key(s)) for s in (Signal.GNSS_FIX, Signal.GNSS_HEADING, Signal.NAV_STATE,
                                                    Signal.NAV_STEER_REQUEST, Signal.STEER_STATUS)}
    counter = 0
    while not stop.is_set():
        now = time.time()
        pubs[Signal.GNSS_FIX].send(m.GnssFix(stamp=now, lat_deg=40, lon_deg=116, alt_m=0, quality=4, sats=12,
                                             speed_mps=1.0, east_m=0.0, north_m=0.0))
        pubs[Signal.GNSS_HEADING].send(m.GnssHeading(stamp=now, heading_deg=10.0, quality=4))
        pubs[Signal.NAV_STATE].send(m.NavState(stamp=now, xte_m=0.01, heading_error_deg=0.1, segment=0,
                                               progress=0.1, done=False, ready=True, segment_kind="row", row=0))
        pubs[Signal.NAV_STEER_REQUEST].send(m.SteerRequest(stamp=now, angle_deg=0.0, rate_radps=0.3))
        counter = (counter + 1) % 16
        pubs[Signal.STEER_STATUS].send(m.SteerStatus(stamp=now, mode=torque.get("ecu_mode", Mode.MANUAL),
                                                     wheel_angle_deg=0.0, torque_mv=torque["mv"],
                                                     motor_current_a=1.0, board_temp_c=30, supply_v=12.5,
                                                     clutch_closed=False, counter=counter))
        await asyncio.sleep(0.02)


async def _ask(bus, mode):
    async with asyncio.timeout(5):
        while True:  # until the supervisor's queryable exists
            replies = await bus.query(KEYS.key(Signal.SUPERVISOR_ENGAGE),
                                      m.encode(m.EngageRequest(mode=mode, requester="test")))
            if replies:
                return m.decode(replies[0], m.EngageReply)
            await asyncio.sleep(0.01)


async def test_engage_trip_and_log(tmp_path):
    cfg = default_vehicle_config("sv1", VehicleKind.WHEELED)
    bus = FakeBus()
    stop = asyncio.Event()
    feed_stop = asyncio.Event()
    log_file = tmp_path / "events.jsonl"
    tokens = [bus.liveliness_token(KEYS.health(s)) for s in SERVICES]

    async def entry(ctx):
        await sup_main.main(ctx, log_file)

    task = asyncio.create_task(serve("supervisor", cfg, entry, bus=bus, stop=stop))
    modes = bus.subscribe(KEYS.key(Signal.SUPERVISOR_MODE), maxsize=10000)
    alarms = bus.subscribe(KEYS.key(Signal.SUPERVISOR_ALARM), maxsize=100)
    torque = {"mv": 50.0}
    feeder = asyncio.create_task(_feeder(bus, torque, feed_stop))
    try:
        # refused while inputs are missing, then accepted once everything is fresh
        async with asyncio.timeout(10):
            while True:
                reply = await _ask(bus, Mode.AUTO)
                if reply.accepted:
                    break
                await asyncio.sleep(0.1)
        torque["ecu_mode"] = Mode.AUTO
        async with asyncio.timeout(5):
            while True:
                msg = m.decode((await modes.get()).payload, m.SupervisorMode)
                if msg.mode is Mode.AUTO:
                    break
        assert msg.grant_until is not None and 0 < msg.grant_until - msg.stamp <= 0.2 + 1e-6
        # the grant is refreshed at ~50 Hz
        stamps = [m.decode((await modes.get()).payload, m.SupervisorMode).stamp for _ in range(20)]
        assert 0.25 < stamps[-1] - stamps[0] < 0.6
        # driver torque beyond 800 mV: manual, with a latched alarm
        torque["mv"] = 950.0
        async with asyncio.timeout(5):
            while m.decode((await modes.get()).payload, m.SupervisorMode).mode is Mode.AUTO:
                pass
        seen = []
        while (s := alarms.get_nowait()) is not None:
            seen.append(m.decode(s.payload, m.SupervisorAlarm))
        assert any(a.code == "TORQUE_OVERRIDE" and a.active and a.latched for a in seen), seen
        # a new request is needed, and refused while the cause persists
        assert not (await _ask(bus, Mode.AUTO)).accepted
    finally:
        feed_stop.set()
        await feeder
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0
    lines = [json.loads(line) for line in log_file.read_text().splitlines()]
    kinds = [line["kind"] for line in lines]
    assert kinds[0] == "start" and kinds[-1] == "shutdown"
    assert "mode" in " ".join(kinds) and any("alarm" in k for k in kinds)


# -- a full disk and its recovery ----------------------------------------------------------------


class _TmpfsDisk:
    """A 64 KiB tmpfs: full once a filler file has taken every free page."""

    real = True

    def __init__(self, directory: Path) -> None:
        self.dir = directory
        self.filler = directory / "filler"

    def fill(self) -> None:
        fd = os.open(self.filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            while True:
                try:
                    os.write(fd, bytes(4096))
                except OSError as err:
                    assert err.errno == errno.ENOSPC
                    return
        finally:
            os.close(fd)

    def free(self) -> None:
        self.filler.unlink(missing_ok=True)


class _InjectedDisk:
    """Where mount is not permitted: the event log's writes go half through, then ENOSPC."""

    real = False

    def __init__(self, directory: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        self.dir = directory
        self.full = False
        real_write_all = eventlog_mod._write_all

        def write_all(fd: int, data: bytes) -> None:
            if self.full:
                os.write(fd, data[: len(data) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            real_write_all(fd, data)

        monkeypatch.setattr(eventlog_mod, "_write_all", write_all)

    def fill(self) -> None:
        self.full = True

    def free(self) -> None:
        self.full = False


@pytest.fixture
def small_disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    directory = tmp_path / "disk"
    directory.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(directory)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        warnings.warn(pytest.PytestWarning(
            f"cannot mount a tmpfs ({done.stderr.strip() or done.returncode}): the full disk is an "
            "injected writer raising ENOSPC instead"))
        yield _InjectedDisk(directory, monkeypatch)
        return
    disk = _TmpfsDisk(directory)
    try:
        yield disk
    finally:
        disk.free()
        subprocess.run(["umount", "-l", str(directory)], check=False)


def _drain(inbox, msg_type):
    got = []
    while (sample := inbox.get_nowait()) is not None:
        got.append(m.decode(sample.payload, msg_type))
    return got


async def test_a_full_disk_refuses_engage_then_recovers_by_itself(small_disk) -> None:
    cfg = default_vehicle_config("sv1", VehicleKind.WHEELED)
    max_bytes = 4096  # the smallest the config allows: rotations during the test
    cfg = replace_section(cfg, supervisor=replace_section(cfg.supervisor, event_log_max_bytes=max_bytes))
    bus = FakeBus()
    stop = asyncio.Event()
    feed_stop = asyncio.Event()
    log_file = small_disk.dir / "events.jsonl"
    tokens = [bus.liveliness_token(KEYS.health(s)) for s in SERVICES]

    async def entry(ctx):
        await sup_main.main(ctx, log_file)

    task = asyncio.create_task(serve("supervisor", cfg, entry, bus=bus, stop=stop))
    modes = bus.subscribe(KEYS.key(Signal.SUPERVISOR_MODE), maxsize=100000)
    alarms = bus.subscribe(KEYS.key(Signal.SUPERVISOR_ALARM), maxsize=1000)
    torque = {"mv": 50.0}
    feeder = asyncio.create_task(_feeder(bus, torque, feed_stop))
    try:
        async with asyncio.timeout(10):
            while not (await _ask(bus, Mode.AUTO)).accepted:
                await asyncio.sleep(0.1)
        torque["ecu_mode"] = Mode.AUTO

        # The disk fills. Requests keep coming ("already in auto": one event each)
        # until one cannot be recorded: that one is refused, and the supervisor is manual.
        small_disk.fill()
        async with asyncio.timeout(10):
            while (reply := await _ask(bus, Mode.AUTO)).accepted:
                assert reply.reason == "already in auto"
        torque["ecu_mode"] = Mode.MANUAL  # the bridge follows the supervisor to manual
        assert reply.mode is Mode.MANUAL
        assert reply.reason.startswith("refused: EVENT_LOG_FAILED: event log not writable: "), reply.reason
        assert str(log_file) in reply.reason and "No space left on device" in reply.reason
        published = _drain(modes, m.SupervisorMode)
        assert published[-1].mode is Mode.MANUAL and "EVENT_LOG_FAILED" in published[-1].reason
        raised = [a for a in _drain(alarms, m.SupervisorAlarm) if a.code == "EVENT_LOG_FAILED"]
        assert raised and raised[-1].active and raised[-1].latched

        # Still full: every engage is refused, naming the event log, for several probes.
        t_end = time.monotonic() + 2.5
        while time.monotonic() < t_end:
            reply = await _ask(bus, Mode.AUTO)
            assert not reply.accepted and reply.mode is Mode.MANUAL
            assert "EVENT_LOG_FAILED: event log not writable" in reply.reason, reply.reason
            await asyncio.sleep(0.25)
        assert not [a for a in _drain(alarms, m.SupervisorAlarm) if a.code == "EVENT_LOG_FAILED" and not a.active]

        # Space comes back: the probe sees it; the next engage is accepted.
        small_disk.free()
        t_free = time.monotonic()
        async with asyncio.timeout(5):
            while not (reply := await _ask(bus, Mode.AUTO)).accepted:
                assert "EVENT_LOG_FAILED" in reply.reason, reply.reason  # nothing else is wrong
                await asyncio.sleep(0.1)
        recovered_after_s = time.monotonic() - t_free
        assert reply.reason.startswith("engaged") and recovered_after_s < 3.0, recovered_after_s
        print(f"engage accepted {recovered_after_s:.2f} s after the filler was deleted "
              f"({'tmpfs' if small_disk.real else 'injected ENOSPC'})")
        cleared = [a for a in _drain(alarms, m.SupervisorAlarm) if a.code == "EVENT_LOG_FAILED"]
        assert cleared and not cleared[0].active
        torque["ecu_mode"] = Mode.AUTO
        for _ in range(30):  # decisions go on being recorded (and the log rotating)
            assert (await _ask(bus, Mode.AUTO)).reason == "already in auto"
    finally:
        feed_stop.set()
        await feeder
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0
        for token in tokens:
            token.undeclare()

    # On disk: every line whole and parsed, across the rotated files.
    files = [p for p in (log_file.with_name(f"events.jsonl.{k}") for k in range(5, 0, -1)) if p.exists()]
    files.append(log_file)
    assert len(files) >= 3, "no rotation happened"
    lines = [line for f in files for line in f.read_bytes().splitlines(keepends=True)]
    assert all(f.stat().st_size <= max_bytes for f in files)
    assert all(line.endswith(b"\n") for line in lines)
    events = [m.decode(line, m.SupervisorEvent) for line in lines]  # raises on a torn or corrupt line
    kinds = [e.kind for e in events]
    assert kinds[-1] == "shutdown"
    resumed = [e for e in events if e.kind == "event_log_resumed"]
    assert len(resumed) == 1 and resumed[0].detail["unlogged_events"] >= 1
    assert "No space left on device" in resumed[0].detail["error"] and resumed[0].detail["failed_for_s"] >= 2.5
    after = events[events.index(resumed[0]):]
    assert any(e.kind == "alarm" and e.detail["code"] == "EVENT_LOG_FAILED" and not e.detail["active"] for e in after)
    assert any(e.kind == "engage_request" and e.detail["accepted"] and e.detail["reason"].startswith("engaged")
               for e in after)
    report = read_tail(log_file, max_events=1000)
    assert not report.torn_last_line and report.corrupt_lines == 0


# -- the real process: refused paths, a 1 GB log -------------------------------------------------


def _supervisor_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "rowpilot", "supervisor", "--vehicle", "sv1", "--vehicle-kind", "wheeled",
            "--log-level", "WARNING", *args]


def test_a_path_that_cannot_hold_the_log_exits_2_with_one_line(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    fifo = tmp_path / "events.fifo"
    os.mkfifo(fifo)
    cases = [
        ("/dev/full", "/dev/full: the event log must be a regular file, not a character device"),
        (str(fifo), f"{fifo}: the event log must be a regular file, not a FIFO"),
        (str(tmp_path), f"{tmp_path}: the event log must be a regular file, not a directory"),
        (f"{blocker}/events.jsonl", f"{blocker}/events.jsonl: the event log's parent {blocker} is not a directory"),
        ("/proc/events.jsonl", "/proc/events.jsonl: the event log cannot be under /proc"),
        ("/sys/events.jsonl", "/sys/events.jsonl: the event log cannot be under /sys"),
    ]
    for path, why in cases:
        # An endpoint nobody listens on: the check comes before any connection.
        done = subprocess.run(_supervisor_argv("--event-log", path, "--connect", "tcp/127.0.0.1:9"),
                              capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert done.returncode == 2, (path, done.stderr[-2000:])
        errors = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(errors) == 1 and "Traceback" not in done.stderr, done.stderr
        assert f"--event-log: {why}" in errors[0] and "supervisor" in errors[0], errors[0]


def _proc_status_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} for {pid}")


def test_a_1_gb_log_costs_no_memory_at_start(tmp_path: Path, router_endpoint, processes) -> None:
    log_file = tmp_path / "events.jsonl"
    with open(log_file, "wb"):
        pass
    os.truncate(log_file, 1 << 30)  # sparse: 1 GB of zeros, no newline
    proc = processes.rowpilot("supervisor", "--vehicle", "sv1", "--vehicle-kind", "wheeled", "--log-level",
                              "WARNING", "--connect", router_endpoint, "--event-log", str(log_file),
                              cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while log_file.stat().st_size == 1 << 30:  # until the start event is on disk (the tail was read)
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the supervisor never logged its start"
        time.sleep(0.05)
    peak_kb = _proc_status_kb(proc.pid, "VmHWM")
    proc.terminate()
    assert proc.wait(timeout=20) == 0
    assert peak_kb < 200 * 1024, f"peak RSS {peak_kb} kB"
    # Beyond event_log_max_bytes: rotated at the first append, the zeros now in .1.
    assert log_file.with_name("events.jsonl.1").stat().st_size == 1 << 30
    tail = read_tail(log_file)
    assert [e.kind for e in tail.events] == ["start", "shutdown"] and not tail.torn_last_line
    assert tail.events[0].detail == {"last_run": "crash", "last_mode": None, "torn_last_line": True}
    assert tail.corrupt_lines == 1  # the rotated file's unterminated zeros
    print(f"supervisor peak RSS with a 1 GB event log: {peak_kb / 1024:.1f} MB")
