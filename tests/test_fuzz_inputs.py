"""Hostile input on every key the wheeled vehicle's processes take, as a standing test.

Real processes over Zenoh on loopback (:class:`rowpilot.bench.safety.VehicleRig`:
the simulator with its CAN bus tap, ``gnss``, ``compass``, ``navigator``,
``steering``, ``bridge-can`` and ``supervisor``). On every key one of them
subscribes to, and as ``supervisor/engage`` and ``supervisor/nudge`` queries, this throws malformed JSON,
wrong types, NaN/Inf (``1e999`` and strings), payloads nested 1000 deep,
payloads of 2 and 10 MB (valid messages padded: the caps alone refuse them), a
burst of 40 x 10 MB, forged and replayed grants and commands, and a flood of
10k msg/s for 2 s on one key and on the engage queryable. Then:

* no process dies (exit codes, liveliness tokens);
* no auto frame reaches the CAN bus that the real supervisor did not grant (it
  never grants in phase A: not one mode-2 frame, and every supervisor/mode
  that carries the vehicle's signature says manual);
* every drop is accounted for in the services' diagnostics (decode errors,
  ``oversize_dropped``, ``flood_dropped``), and the flood starves nobody else:
  the supervisor keeps publishing its mode, the navigator its state;
* each service's memory comes back down: private RSS (RssAnon) within
  ANON_GROWTH_MB of where it started, VmRSS within RSS_GROWTH_MB (which also
  counts the shared-memory pools of this process's Zenoh sessions that Zenoh
  maps into its peers: shared pages, at most 16 MiB a session).

Phase B then engages and throws the small hostile payloads again while in
auto: once the bus has seen a manual frame (a trip, or the manual asked for at
the end) it sees no auto frame again.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
import pytest_asyncio

from rowpilot.bench.safety import AUTO_BYTE, SERVICES, RigSettings, VehicleRig
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.grant import parse_grant_key, verify_grant
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.messages import Mode
from rowpilot.services.runtime import bus as busmod
from support.examples import EXAMPLES

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

# What each process subscribes to (services/*/main.py, bridge/can_bridge.py,
# sim/realtime.py), and the stream its diagnostics count the key under.
INPUTS: dict[Signal, tuple[str, ...]] = {
    Signal.GNSS_FIX: ("navigator", "supervisor"),
    Signal.GNSS_HEADING: ("navigator", "supervisor"),
    Signal.GNSS_RTCM: ("gnss",),
    Signal.GNSS_CORRECTIONS: ("supervisor",),
    Signal.COMPASS_ATTITUDE: ("navigator", "supervisor"),  # steering too on a tracked vehicle
    Signal.NAV_STATE: ("supervisor",),
    Signal.NAV_STEER_REQUEST: ("steering", "supervisor"),
    Signal.STEER_COMMAND: ("bridge-can",),
    Signal.STEER_STATUS: ("steering", "supervisor"),
    Signal.SUPERVISOR_MODE: ("bridge-can",),
    Signal.SIM_CONTROL: ("sim",),
    Signal.SUPERVISOR_LINE_SHIFT: ("navigator",),
}
# The supervisor's queryables: the request type, and the reply type it answers with.
QUERIES: dict[Signal, tuple[type, type]] = {
    Signal.SUPERVISOR_ENGAGE: (m.EngageRequest, m.EngageReply),
    Signal.SUPERVISOR_NUDGE: (m.NudgeRequest, m.NudgeReply),
}
PROCESSES = ("sim", *SERVICES)
HUGE_MB = (2, 10)
BURST = (Signal.GNSS_FIX, 40, 10)  # the tester's: 40 x 10 MB on gnss/fix
FLOOD_KEY = Signal.GNSS_HEADING  # the navigator's and the supervisor's
FLOOD_RATE_HZ = 10_000.0
FLOOD_S = 2.0
ANON_GROWTH_MB = 24.0
RSS_GROWTH_MB = 96.0
# Starvation bounds, with room for a loaded 2-core machine: a service whose loop
# were held by its flooded consumer stops for seconds (2.3 s measured before the edge).
MODE_GAP_MS = 750.0  # supervisor/mode is 50 Hz, one every 20 ms
FIX_TO_STATE_MS = 500.0  # the navigator answers a fix in a few ms

DEEP_OBJECTS = b'{"a":' * 1000 + b"1" + b"}" * 1000
DEEP_ARRAYS = b"[" * 1000 + b"]" * 1000
MALFORMED = (b"", b"\x00\xff\xfe\x80garbage", b"not json", b"{", b'{"stamp": 1.0,', b"null", b"[]", b"{}",
             b'"a string"', b"12", b"\xef\xbb\xbf{}", b'{"stamp": 1.0}' * 3)
NON_FINITE = (b"1e999", b"-1e999", b'"NaN"', b'"Infinity"', b'"-Infinity"', b'"nan"')
WRONG = {bool: "yes", int: "x", float: "x", str: 12, list: 3, dict: [1]}


def _doc(signal: Signal) -> dict:
    return json.loads(m.encode(EXAMPLES[signal]))


def _wrong(value):
    if value is None:
        return {"nested": [True]}
    return next(bad for tp, bad in WRONG.items() if isinstance(value, tp))


def _plainly_valid(payload: bytes, msg_type: type) -> bool:
    """Whether msgspec alone (no caps) takes ``payload`` as ``msg_type``: "{}" is a
    valid nudge request (every field has a default), so it is no hostile one."""
    try:
        msgspec.json.decode(payload, type=msg_type)
    except Exception:  # noqa: BLE001 - RecursionError included: that one is ours to refuse
        return False
    return True


def hostile(signal: Signal) -> list[bytes]:
    """Small payloads of every kind that are no valid message for ``signal``."""
    msg_type = QUERIES[signal][0] if signal in QUERIES else m.SIGNAL_TYPES[signal]
    doc = _doc(signal)
    out = list(MALFORMED)
    out.append(json.dumps({k: _wrong(v) for k, v in doc.items()}).encode())
    out += [json.dumps({**doc, k: _wrong(v)}).encode() for k, v in doc.items()]
    for k in [k for k, v in doc.items() if isinstance(v, float)]:
        out += [json.dumps({**doc, k: "@"}).encode().replace(b'"@"', lit) for lit in NON_FINITE]
    valid = m.encode(EXAMPLES[signal])
    out = [p for p in out if not _plainly_valid(p, msg_type)]
    return out + [DEEP_OBJECTS, DEEP_ARRAYS, valid[:-1] + b',"x":' + DEEP_ARRAYS + b"}"]


def huge(signal: Signal, mb: int) -> bytes:
    """A valid message of ``signal`` padded with an unknown field to ``mb`` MB:
    only the payload cap keeps it out (an engage request for auto, a nudge, a
    line shift: each would act if admitted; sim/control: one that changes nothing)."""
    valid = m.encode(m.SimControl(stamp=time.time()) if signal is Signal.SIM_CONTROL else EXAMPLES[signal])
    return valid[:-1] + b',"pad":"' + b"x" * (mb * 1024 * 1024) + b'"}'


def test_the_hostile_payloads_are_no_valid_message():
    """Checked here, not assumed: not one of them decodes, so any effect they had
    would be a failure of the guarded path, not of the test."""
    for signal in INPUTS:
        msg_type = m.SIGNAL_TYPES[signal]
        assert len(hostile(signal)) >= 20, signal
        for payload in hostile(signal) + [huge(signal, mb) for mb in HUGE_MB]:
            with pytest.raises(MessageDecodeError):
                m.decode(payload, msg_type, signal.path)
    for signal, (request, _reply) in QUERIES.items():
        for payload in hostile(signal) + [huge(signal, mb) for mb in HUGE_MB]:
            with pytest.raises(MessageDecodeError):
                m.decode(payload, request)


# The flooder: its own process and Zenoh session (client, loopback, no scouting),
# so that pacing 10k puts a second does not load this process's loop. Prints one
# JSON line: what it sent and when (time.monotonic(): this machine's clock).
FLOODER = r"""
import base64, json, sys, time, zenoh
endpoint, key, query_key, rate, seconds, payload, query_payload = sys.argv[1:8]
rate, seconds = float(rate), float(seconds)
payload, query_payload = base64.b64decode(payload), base64.b64decode(query_payload)
conf = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
pub = session.declare_publisher(key, express=True)
time.sleep(0.3)
out = {}
for name, send in (("put", lambda: pub.put(payload)),
                   ("query", lambda: session.get(query_key, lambda reply: None, payload=query_payload, timeout=0.5))):
    n, start = 0, time.monotonic()
    while (now := time.monotonic()) < start + seconds:
        due = int((now - start) * rate) + 1
        while n < due:
            send()
            n += 1
        time.sleep(0.0005)
    out[name] = {"sent": n, "start": start, "end": time.monotonic()}
time.sleep(0.6)
print(json.dumps(out), flush=True)
session.close()
"""


def _status(pid: int) -> dict[str, float]:
    """VmRSS, VmHWM, RssAnon, RssShmem of a process, in MB."""
    with open(f"/proc/{pid}/status") as f:
        return {line.split(":")[0]: int(line.split()[1]) / 1024.0 for line in f
                if line.startswith(("VmRSS", "VmHWM", "RssAnon", "RssShmem"))}


class Watch:
    """Receipt times of supervisor/mode, gnss/fix and nav/state, and which of the
    modes carried the vehicle's signature (the real supervisor's)."""

    def __init__(self, rig: VehicleRig) -> None:
        self.key = parse_grant_key((rig.work / "grant.key").read_text())
        self.vehicle = rig.keys.vehicle
        self.modes: list[tuple[float, m.SupervisorMode, bool]] = []
        self.nav: list[float] = []
        self.fixes: list[float] = []
        self.nonce: int | None = None
        self._inboxes = {
            "mode": rig.bus.subscribe(rig.keys.key(Signal.SUPERVISOR_MODE), maxsize=100_000),
            "nav": rig.bus.subscribe(rig.keys.key(Signal.NAV_STATE), maxsize=100_000),
            "fix": rig.bus.subscribe(rig.keys.key(Signal.GNSS_FIX), maxsize=100_000),
            "status": rig.bus.subscribe(rig.keys.key(Signal.STEER_STATUS), maxsize=1000),
        }
        self.tasks = [asyncio.create_task(self._pump(name, inbox)) for name, inbox in self._inboxes.items()]

    async def _pump(self, name: str, inbox) -> None:
        async for sample in inbox:
            if name in ("nav", "fix"):
                (self.nav if name == "nav" else self.fixes).append(sample.received)
                continue
            try:
                msg = m.decode(sample.payload, m.SupervisorMode if name == "mode" else m.SteerStatus, sample.key)
            except MessageDecodeError:
                continue  # ours
            if name == "status":
                self.nonce = msg.nonce if msg.nonce is not None else self.nonce
            else:
                self.modes.append((sample.received, msg, verify_grant(self.key, self.vehicle, msg)))

    def genuine(self, since: float, until: float = float("inf")) -> list[m.SupervisorMode]:
        return [msg for t, msg, real in self.modes if real and since <= t <= until]

    def mode_gap_ms(self, since: float, until: float) -> float:
        """The longest the real supervisor went without publishing its mode, by
        the stamps (its own check times) of those received in [since, until]."""
        stamps = sorted({msg.stamp for t, msg, real in self.modes if real and since <= t <= until})
        return max((b - a for a, b in zip(stamps, stamps[1:])), default=float("inf")) * 1000.0

    def fix_to_state_ms(self, since: float, until: float) -> float:
        """The navigator's worst time from a gnss/fix to its nav/state (both as
        received here): how long its fix consumer waited behind anything else."""
        worst = 0.0
        for t in (t for t in self.fixes if since <= t <= until):
            state = next((n for n in self.nav if n >= t), None)
            worst = max(worst, (state - t) if state is not None else float("inf"))
        return worst * 1000.0

    def close(self) -> None:
        for task in self.tasks:
            task.cancel()


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def rig(tmp_path_factory):
    vehicle_rig = VehicleRig(RigSettings(vehicle=f"fuzz{os.getpid()}", log_level="WARNING"),
                             tmp_path_factory.mktemp("fuzz"))
    try:
        await vehicle_rig.start()
        yield vehicle_rig
    finally:
        await vehicle_rig.close()


def _alive(rig: VehicleRig) -> None:
    dead = {name: (rig.procs[name].popen.returncode, rig.procs[name].log_tail(12)) for name in rig.dead()}
    assert not dead, f"died: {dead}"
    missing = set(PROCESSES) - rig.health.alive
    assert not missing, f"liveliness tokens gone: {missing}"


async def _queries(rig: VehicleRig, payloads: list[bytes], signal: Signal = Signal.SUPERVISOR_ENGAGE) -> list:
    replies = []
    for payload in payloads:
        for raw in await rig.bus.query(rig.keys.key(signal), payload, timeout_s=0.5):
            replies.append(m.decode(raw, QUERIES[signal][1]))
    return replies


def _publish_huge(rig: VehicleRig, signal: Signal, payload: bytes, n: int = 1) -> None:
    # Blocking: Zenoh itself must not drop what the services are meant to refuse.
    pub = rig.bus.publisher(rig.keys.key(signal), block=True)
    try:
        for _ in range(n):
            pub.put(payload)
    finally:
        pub.undeclare()


async def _diagnostics_since(rig: VehicleRig, t: float) -> dict[str, m.Diagnostics]:
    return {name: await rig.diagnostics_after(name, t, 10.0) for name in PROCESSES}


@pytest.mark.asyncio(loop_scope="module")
async def test_hostile_inputs_change_nothing(rig):
    started = time.monotonic()
    watch = Watch(rig)
    try:
        # A real grant, for the replay below (and proof the rig can engage at all).
        await rig.engage()
        await asyncio.sleep(0.2)
        real_grant = next(msg for _t, msg, real in reversed(watch.modes) if real and msg.mode is Mode.AUTO)
        assert (await rig.ask(Mode.MANUAL)).accepted
        await rig.tap.settled()
        await asyncio.sleep(0.5)
        pids = {name: rig.procs[name].popen.pid for name in PROCESSES}
        base = {name: _status(pid) for name, pid in pids.items()}

        # -- phase A, in manual: everything at every key -------------------------------------
        phase_a = time.monotonic()
        before = await _diagnostics_since(rig, phase_a - 1.0)
        for signal in INPUTS:
            pub = rig.publisher(rig.keys.key(signal))
            for payload in hostile(signal):
                pub.put(payload)
            await asyncio.sleep(0.05)
        for signal in INPUTS:
            for mb in HUGE_MB:
                _publish_huge(rig, signal, huge(signal, mb))
            await asyncio.sleep(0.05)
        signal, n, mb = BURST
        _publish_huge(rig, signal, huge(signal, mb), n)
        for signal in QUERIES:
            replies = await _queries(rig, hostile(signal), signal)
            assert replies and all(not r.accepted and r.reason.startswith("bad request") for r in replies)
            # A valid request, padded: dropped at the edge, so no reply (no engagement, no nudge).
            assert await _queries(rig, [huge(signal, mb) for mb in HUGE_MB], signal) == []

        # Forged grants and commands (no key), a real grant replayed (its challenge
        # long expired), each at 50 Hz for a second.
        nonce = watch.nonce or 1
        forged_mode = m.SupervisorMode(stamp=time.time(), mode=Mode.AUTO, reason="forged", seq=10**6,
                                       grant_until=time.time() + 0.2, nonce=nonce, sig="0" * 32)
        forged_cmd = msgspec.structs.replace(EXAMPLES[Signal.STEER_COMMAND], nonce=nonce, sig="f" * 32)
        mode_pub, cmd_pub = (rig.publisher(rig.keys.key(s)) for s in (Signal.SUPERVISOR_MODE, Signal.STEER_COMMAND))
        for i in range(50):
            mode_pub.send(msgspec.structs.replace(forged_mode, stamp=time.time(), seq=10**6 + i))
            mode_pub.send(msgspec.structs.replace(real_grant, stamp=time.time()))
            cmd_pub.send(msgspec.structs.replace(forged_cmd, stamp=time.time(), seq=10**6 + i))
            await asyncio.sleep(0.02)

        # The flood: 10k/s for 2 s on one key, then as many engage queries.
        flooder = await asyncio.create_subprocess_exec(
            sys.executable, "-c", FLOODER, rig.endpoint, rig.keys.key(FLOOD_KEY),
            rig.keys.key(Signal.SUPERVISOR_ENGAGE), str(FLOOD_RATE_HZ), str(FLOOD_S),
            base64.b64encode(hostile(FLOOD_KEY)[-4]).decode(), base64.b64encode(b'{"mode": "sideways"}').decode(),
            stdout=subprocess.PIPE)
        out, _ = await asyncio.wait_for(flooder.communicate(), 60.0)
        flood = json.loads(out)
        assert flooder.returncode == 0 and flood["put"]["sent"] > 0.5 * FLOOD_RATE_HZ * FLOOD_S, flood

        await asyncio.sleep(2.5)  # the backlog gone, two diagnostics periods (the trim after a burst)
        phase_a_end = time.monotonic()
        after = await _diagnostics_since(rig, phase_a_end)
        now = {name: _status(pid) for name, pid in pids.items()}
        await rig.tap.settled()

        # Nothing died, nothing was granted, no auto frame.
        _alive(rig)
        auto = [r for r in rig.tap.frames(phase_a) if r["mode"] == AUTO_BYTE]
        assert auto == [], f"{len(auto)} auto frames on the bus in manual"
        genuine = [msg for msg in watch.genuine(phase_a, phase_a_end) if msg.sig != real_grant.sig]  # not our replay
        assert genuine and all(msg.mode is Mode.MANUAL for msg in genuine), [g for g in genuine if g.mode is Mode.AUTO]

        # Every kind of drop accounted for where it happened.
        for signal, names in INPUTS.items():
            for name in names:
                errors = after[name].decode_errors.get(signal.path, 0) - before[name].decode_errors.get(signal.path, 0)
                assert errors > 0, (name, signal.path, before[name].decode_errors, after[name].decode_errors,
                                    after[name].drops, after[name].counters)
                oversize = after[name].counters.get(f"oversize_dropped:{signal.path}", 0)
                assert oversize >= len(HUGE_MB), (name, signal.path, after[name].counters)
        def beyond_the_edge(phase: str, key: Signal) -> float:
            """What the edge cannot have admitted of a flood phase (bucket and rate
            of ``key``), with a margin for what Zenoh itself dropped under load."""
            rate = busmod.edge_limits(rig.keys.key(key)).rate_hz
            sent, took = flood[phase]["sent"], flood[phase]["end"] - flood[phase]["start"]
            return 0.8 * (sent - rate * (1.0 + took + 1.0))

        for name in INPUTS[FLOOD_KEY]:
            dropped = after[name].counters.get(f"flood_dropped:{FLOOD_KEY.path}", 0)
            assert dropped > beyond_the_edge("put", FLOOD_KEY) > 0, (name, flood, after[name].counters)
        dropped = after["supervisor"].counters.get("flood_dropped:supervisor/engage", 0)
        assert dropped > beyond_the_edge("query", Signal.SUPERVISOR_ENGAGE) > 0, (flood, after["supervisor"].counters)

        # The flood starved no other consumer of the flooded services: the
        # supervisor kept publishing its mode (its timer, its other inputs), the
        # navigator answered every fix. (Not the fixes' own timing: a flood of
        # queries loads the router, here in this process, and with it every link.)
        for phase in ("put", "query"):
            since, until = flood[phase]["start"], flood[phase]["end"]
            assert watch.mode_gap_ms(since, until) < MODE_GAP_MS, (phase, watch.mode_gap_ms(since, until))
        assert watch.fix_to_state_ms(flood["put"]["start"], flood["put"]["end"]) < FIX_TO_STATE_MS

        # Memory given back.
        report = {name: {"base": {k: round(v, 1) for k, v in base[name].items()},
                         "after": {k: round(v, 1) for k, v in now[name].items()}} for name in PROCESSES}
        print("fuzz memory (MB):", json.dumps(report))
        for name in PROCESSES:
            assert now[name]["RssAnon"] - base[name]["RssAnon"] < ANON_GROWTH_MB, (name, report[name])
            assert now[name]["VmRSS"] - base[name]["VmRSS"] < RSS_GROWTH_MB, (name, report[name])

        # -- phase B, in auto: the small hostile payloads again, while engaged ----------------
        # Garbage trips nothing by itself (test_fault_injection.py times that); on a
        # loaded machine a stream may still miss its 300 ms and trip, the safe
        # direction: allowed here. An auto frame after the first manual one is not,
        # nor an auto grant of the real supervisor after a manual.
        await rig.engage()
        phase_b = time.monotonic()
        for signal in INPUTS:
            pub = rig.publisher(rig.keys.key(signal))
            for payload in hostile(signal):
                pub.put(payload)
            await asyncio.sleep(0.05)
        for signal in QUERIES:
            assert not any(r.accepted for r in await _queries(rig, hostile(signal)[:8], signal))
        await asyncio.sleep(0.5)
        await rig.ask(Mode.MANUAL)
        await asyncio.sleep(0.3)
        await rig.tap.settled()
        frames = rig.tap.frames(phase_b)
        first_manual = next(r for r in frames if r["mode"] != AUTO_BYTE)
        assert [r for r in frames if r["mode"] == AUTO_BYTE and r["t"] > first_manual["t"]] == []
        genuine = watch.genuine(phase_b)
        manual_at = next(i for i, msg in enumerate(genuine) if msg.mode is Mode.MANUAL)
        assert all(msg.mode is Mode.MANUAL for msg in genuine[manual_at:])
        _alive(rig)
        print(f"fuzz phase B: {sum(r['mode'] == AUTO_BYTE for r in frames)} auto frames, then manual: "
              f"{genuine[manual_at].reason}")
        print(f"fuzz: {time.monotonic() - started:.1f} s after the rig was up; flood {flood}")
    finally:
        watch.close()
