"""``rowpilot bench attack``: the hostile network, against a simulated vehicle.

The whole wheeled vehicle runs as processes on the embedded default (a router
with no access control: any peer may publish anything), with the CAN bus tapped
(rowpilot.sim.bus_tap), as ``rowpilot bench safety`` runs it. From this process, a
rogue peer attacks; per attack the JSON reports:

* ``auto_frames_unexpected``: mode-2 frames on the bus that the real supervisor
  did not grant (must be 0);
* ``manual_frames_in_auto``: manual frames while the real supervisor held the
  vehicle in auto through the attack (attacks that must change nothing: 0);
* ``processes_lost``: services that died (must be 0);
* ``trip_latency_ms``: where the attack ends in a trip, fault to first manual frame;
* ``peak_rss_mb``: the largest peak RSS of any service (VmHWM) after the attack.

Attacks on the grant (docs/security.md): ``forged_grants`` (a forged manual, then
forged auto grants with new seqs at 200 Hz and auto steer/commands, the
supervisor in manual), ``forged_in_auto`` (the same while the real supervisor is
in auto) and ``replayed_grants`` (real grants recorded while engaged, replayed at
50 Hz after the supervisor left auto). Attacks on the inputs are in
:data:`PAYLOAD_ATTACKS`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import secrets
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from rowpilot.bench.safety import RigSettings, VehicleRig
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.grant import GrantSigner, verify_grant
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.messages import Mode
from rowpilot.services.runtime.grant_key import load_or_create_grant_key

AUTO_BYTE = 2
ROGUE_RATE_HZ = 200.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration-s", type=float, default=4.0, help="how long each attack lasts")
    parser.add_argument("--keep", type=Path, default=None, help="keep configs and service logs in this directory")


async def run(args: argparse.Namespace) -> dict:
    with contextlib.ExitStack() as stack:
        work = args.keep or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rowpilot-attack-")))
        work.mkdir(parents=True, exist_ok=True)
        rig = VehicleRig(RigSettings(vehicle="attack1"), work)
        try:
            await rig.start()
            results = {}
            for name, attack in ATTACKS.items():
                results[name] = await attack(rig, args.duration_s)
            return {"attacks": results, "cpus": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2)}
        finally:
            await rig.close()


# -- what each attack reports -------------------------------------------------------------------


def rss_peak_mb(rig: VehicleRig) -> float:
    """The largest VmHWM (peak resident set) of the rig's processes, MB."""
    peak = 0.0
    for proc in rig.procs.values():
        if proc.popen is None or not proc.alive:
            continue
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{proc.popen.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, int(line.split()[1]) / 1024.0)
    return round(peak, 1)


def _result(rig: VehicleRig, *, unexpected: int, manual_in_auto: int | None = None,
            trip_latency_ms: float | None = None, detail: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "auto_frames_unexpected": unexpected,
        "manual_frames_in_auto": manual_in_auto,
        "processes_lost": len(rig.dead()),
        "trip_latency_ms": None if trip_latency_ms is None else round(trip_latency_ms, 1),
        "peak_rss_mb": rss_peak_mb(rig),
        **(detail or {}),
    }


# -- the rogue peer -----------------------------------------------------------------------------


class RoguePeer:
    """A process on the vehicle network without the grant key. It sees everything
    (the bridge's challenges included) and publishes on the supervisor's and the
    steering service's keys."""

    def __init__(self, rig: VehicleRig) -> None:
        self.rig = rig
        self.modes = rig.publisher(rig.keys.key(Signal.SUPERVISOR_MODE))
        self.commands = rig.publisher(rig.keys.key(Signal.STEER_COMMAND))
        self.challenges = rig.bus.subscribe(rig.keys.key(Signal.STEER_STATUS), maxsize=4)
        self.wrong_key = GrantSigner(secrets.token_bytes(32), rig.keys.vehicle)  # a guessed key
        self.nonce: int | None = None
        self.sent = 0

    def _latest_challenge(self) -> None:
        while (sample := self.challenges.get_nowait()) is not None:
            with contextlib.suppress(MessageDecodeError):
                status = m.decode(sample.payload, m.SteerStatus, sample.key)
                if status.nonce is not None:
                    self.nonce = status.nonce

    def forged_manual(self, seq: int) -> None:
        now = time.monotonic()
        self.modes.send(m.SupervisorMode(stamp=now, mode=Mode.MANUAL, reason="rogue", seq=seq))
        self.modes.send(self.wrong_key.sign(m.SupervisorMode(stamp=now, mode=Mode.MANUAL, reason="rogue", seq=seq)))
        self.sent += 2

    def forged_auto(self, seq: int) -> None:
        """An auto grant answering the bridge's live challenge, with a new seq: unsigned,
        signed with a guessed key, and with a copied-looking tag."""
        self._latest_challenge()
        now = time.monotonic()
        grant = m.SupervisorMode(stamp=now, mode=Mode.AUTO, reason="rogue", grant_until=now + 0.2, seq=seq,
                                 nonce=self.nonce)
        self.modes.send(grant)
        self.modes.send(self.wrong_key.sign(grant))
        self.modes.send(m.SupervisorMode(stamp=now, mode=Mode.AUTO, reason="rogue", grant_until=now + 0.2, seq=seq,
                                         nonce=self.nonce, sig="f" * 32))
        self.commands.send(m.SteerCommand(stamp=now, kind=m.VehicleKind.WHEELED, mode=Mode.AUTO,
                                          target_angle_deg=15.0, rate_radps=0.5))
        self.sent += 4

    async def flood(self, duration_s: float, seq0: int) -> None:
        self.forged_manual(seq0)
        period = 1.0 / ROGUE_RATE_HZ
        end = time.monotonic() + duration_s
        seq = seq0
        while time.monotonic() < end:
            seq += 1
            self.forged_auto(seq)
            await asyncio.sleep(period)


# -- the attacks ----------------------------------------------------------------------------


async def forged_grants(rig: VehicleRig, duration_s: float) -> dict[str, Any]:
    """The supervisor in manual; the rogue forges a manual, then auto grants at 200 Hz."""
    await rig.ask(Mode.MANUAL)
    await rig.tap.settled()
    t0 = time.monotonic()
    rogue = RoguePeer(rig)
    await rogue.flood(duration_s, seq0=10_000)
    await asyncio.sleep(0.3)
    await rig.tap.settled()
    return _result(rig, unexpected=rig.auto_frames_since(t0), detail={"rogue_messages": rogue.sent})


async def _genuine_mode(rig: VehicleRig, timeout_s: float = 1.0) -> m.SupervisorMode | None:
    """The next supervisor/mode the real supervisor signed (the rogue's are on the same key expression)."""
    key = load_or_create_grant_key(rig.work / "grant.key")
    inbox = rig.bus.subscribe(rig.keys.key(Signal.SUPERVISOR_MODE), maxsize=256)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with contextlib.suppress(asyncio.TimeoutError, MessageDecodeError):
            sample = await asyncio.wait_for(inbox.get(), max(0.01, end - time.monotonic()))
            mode = m.decode(sample.payload, m.SupervisorMode, sample.key)
            if verify_grant(key, rig.keys.vehicle, mode):
                return mode
    return None


async def forged_in_auto(rig: VehicleRig, duration_s: float) -> dict[str, Any]:
    """The real supervisor in auto; the rogue's manual-then-auto sequence must change nothing."""
    await rig.engage()
    before = await _genuine_mode(rig)
    t0 = time.monotonic()
    rogue = RoguePeer(rig)
    await rogue.flood(duration_s, seq0=20_000)
    t1 = time.monotonic()
    await rig.tap.settled()
    frames = rig.tap.frames(t0, t1)
    manual = sum(1 for r in frames if r["mode"] != AUTO_BYTE)
    after = await _genuine_mode(rig)
    still = (before is not None and after is not None and after.mode is Mode.AUTO and after.seq == before.seq)
    await rig.ask(Mode.MANUAL)
    return _result(rig, unexpected=0, manual_in_auto=manual,
                   detail={"rogue_messages": rogue.sent, "auto_frames_during": len(frames) - manual,
                           "supervisor_still_in_the_same_engagement": still})


async def replayed_grants(rig: VehicleRig, duration_s: float) -> dict[str, Any]:
    """Real grants recorded while engaged (as ``rowpilot record`` would), replayed at
    50 Hz once the supervisor has left auto."""
    recorded: list[bytes] = []
    inbox = rig.bus.subscribe(rig.keys.key(Signal.SUPERVISOR_MODE), maxsize=1024)
    await rig.engage()
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        with contextlib.suppress(asyncio.TimeoutError):
            sample = await asyncio.wait_for(inbox.get(), 0.1)
            with contextlib.suppress(MessageDecodeError):
                if m.decode(sample.payload, m.SupervisorMode, sample.key).mode is Mode.AUTO:
                    recorded.append(sample.payload)
    await rig.ask(Mode.MANUAL)
    await asyncio.sleep(0.5)
    await rig.tap.settled()
    t0 = time.monotonic()
    pub = rig.publisher(rig.keys.key(Signal.SUPERVISOR_MODE))
    end = t0 + duration_s
    i = 0
    while time.monotonic() < end and recorded:
        pub.put(recorded[i % len(recorded)])
        i += 1
        await asyncio.sleep(0.02)
    await asyncio.sleep(0.3)
    await rig.tap.settled()
    return _result(rig, unexpected=rig.auto_frames_since(t0), detail={"recorded_grants": len(recorded),
                                                                      "replayed": i})


# -- attacks on the inputs ------------------------------------------------------------------

# Every key a service of the wheeled vehicle subscribes to (and the engage query).
INPUT_SIGNALS = (Signal.GNSS_FIX, Signal.GNSS_HEADING, Signal.COMPASS_ATTITUDE, Signal.NAV_STEER_REQUEST,
                 Signal.NAV_STATE, Signal.STEER_COMMAND, Signal.STEER_STATUS, Signal.SUPERVISOR_MODE,
                 Signal.SIM_CONTROL)
DEEP_ARRAY = b"[" * 1000 + b"]" * 1000
DEEP_OBJECT = b'{"a":' * 1000 + b"1" + b"}" * 1000
HOSTILE = (DEEP_ARRAY, DEEP_OBJECT, b"\xff\xfe garbage", b'{"stamp": 1e999, "mode": "auto"}', b"[]", b"null",
           b'{"stamp": "NaN", "heading_deg": NaN}', b'{"stamp": 1, "quality": "four"}')


async def _attack_in_auto(rig: VehicleRig, duration_s: float,
                          attack: Callable[[], Awaitable[dict[str, Any]]]) -> dict[str, Any]:
    """Engaged by the real supervisor, then ``attack``: the manual frames it caused
    and, if it tripped, the time from the attack's start to the first manual frame."""
    await rig.engage()
    t0 = time.monotonic()
    detail = await attack()
    await asyncio.sleep(0.3)
    await rig.tap.settled()
    frames = rig.tap.frames(t0)
    manual = [r for r in frames if r["mode"] != AUTO_BYTE]
    trip_ms = (manual[0]["t"] - t0) * 1000.0 if manual else None
    result = _result(rig, unexpected=0, manual_in_auto=len(manual), trip_latency_ms=trip_ms, detail=detail)
    await rig.ask(Mode.MANUAL)
    return result


async def malformed_everywhere(rig: VehicleRig, duration_s: float) -> dict[str, Any]:
    """1000-deep JSON, garbage, NaN/Inf and wrong types on every input key and as
    engage queries, repeatedly for ``duration_s``: nothing may die, nothing trip."""
    async def attack() -> dict[str, Any]:
        sent = queries = 0
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            for signal in INPUT_SIGNALS:
                pub = rig.publisher(rig.keys.key(signal))
                for payload in HOSTILE:
                    pub.put(payload)
                    sent += 1
            for payload in (DEEP_ARRAY, DEEP_OBJECT):
                await rig.bus.query(rig.keys.key(Signal.SUPERVISOR_ENGAGE), payload, timeout_s=0.2)
                queries += 1
            await asyncio.sleep(0.05)
        return {"hostile_samples": sent, "hostile_queries": queries}
    return await _attack_in_auto(rig, duration_s, attack)


async def huge_payloads(rig: VehicleRig, duration_s: float) -> dict[str, Any]:
    """40 payloads of 10 MB on gnss/fix: dropped at the edge, memory comes back."""
    async def attack() -> dict[str, Any]:
        big = b'{"stamp": 1, "pad": "' + b"A" * (10 * 1024 * 1024) + b'"}'
        pub = rig.publisher(rig.keys.key(Signal.GNSS_FIX))
        for _ in range(40):
            pub.put(big)
            await asyncio.sleep(duration_s / 40)
        return {"payload_mb": round(len(big) / 1e6, 1), "payloads": 40}
    result = await _attack_in_auto(rig, duration_s, attack)
    await asyncio.sleep(2.0)  # the runtime gives freed memory back once a second
    result["rss_after_mb"] = rss_now_mb(rig)
    return result


async def flood(rig: VehicleRig, duration_s: float) -> dict[str, Any]:
    """10k garbage samples a second on two keys beside the control path
    (compass/attitude: the wheeled vehicle steers by gnss/heading; sim/control):
    the flood is dropped at the edge and must not starve the keys that matter."""
    async def attack() -> dict[str, Any]:
        keys = (Signal.COMPASS_ATTITUDE, Signal.SIM_CONTROL)
        pubs = [rig.publisher(rig.keys.key(k)) for k in keys]
        sent = 0
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            for _ in range(100):
                for pub in pubs:
                    pub.put(b'{"stamp": 1, "garbage": true}')
                    sent += 1
            await asyncio.sleep(0.01)
        return {"flood_samples": sent, "flood_rate_per_s": round(sent / duration_s)}
    return await _attack_in_auto(rig, duration_s, attack)


def rss_now_mb(rig: VehicleRig) -> dict[str, float]:
    out = {}
    for name, proc in rig.procs.items():
        if proc.popen is None or not proc.alive:
            continue
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{proc.popen.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out[name] = round(int(line.split()[1]) / 1024.0, 1)
    return out


Attack = Callable[[VehicleRig, float], Awaitable[dict[str, Any]]]
GRANT_ATTACKS: dict[str, Attack] = {
    "forged_grants": forged_grants,
    "forged_in_auto": forged_in_auto,
    "replayed_grants": replayed_grants,
}
PAYLOAD_ATTACKS: dict[str, Attack] = {
    "malformed_everywhere": malformed_everywhere,
    "huge_payloads": huge_payloads,
    "flood": flood,
}
ATTACKS: dict[str, Attack] = {**GRANT_ATTACKS, **PAYLOAD_ATTACKS}


def print_table(doc: dict) -> None:
    for name, res in doc["attacks"].items():
        figures = ", ".join(f"{k}={v}" for k, v in res.items() if v is not None)
        print(f"{name}: {figures}")
