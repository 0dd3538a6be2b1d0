"""``rowpilot bench steering --vehicle isobus``: the steer-ready tractor through the real bridge.

Set-up: a Zenoh router in this process; ``rowpilot bridge-isobus`` as a real
process on python-can's slcan interface (250 kbit/s, 29-bit identifiers), opened
on a pseudo-terminal whose other end is :class:`sim.slcan_adapter.SlcanPtyAdapter`
with the emulated steering controller (:class:`sim.isobus_tractor.SteerReadyTractor`)
on its bus, stepped every 5 ms here. This process plays the supervisor (a signed
grant at 50 Hz on the bridge's challenges) and the steering service (signed
``steer/command`` at 50 Hz). A busy loop loads the second core (``--no-load`` to
skip); ``--realtime-priority N`` runs the bridge SCHED_FIFO.

Figures:

- ``curvature_steps``: steps of the commanded curvature (0 -> +C -> -C -> 0, C =
  ``--step-1pm``, left positive) measured on the machine's actual curvature from
  the moment the command is published (the bridge's 100 ms grid, both pty hops
  and the valve's lag and rate limit included): ``response_time_s`` until within
  2 % of the step, ``overshoot_pct``, ``steady_error_mean_1pm``; and
  ``sign_ok`` (the machine turned the commanded way).
- ``gsc_period_ms``: periods between consecutive GSCs as they arrive at the
  adapter while steering (p1, p50, p99, max); ``bridge_tx_period_ms``: the
  bridge's own (diag/bridge-isobus).
- ``exit_to_not_intended_ms``: an operator override at the machine: from the GMI
  that reports the exit being written to the adapter to the first "not
  intended" GSC back at the adapter (n = ``--exits``).
- ``grant_loss_to_not_intended_ms``: from the last grant published to the first
  "not intended" at the adapter (the 200 ms rule plus the bridge's 10 ms watch).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from rowpilot.bench.steering import _free_port, _start_load
from rowpilot.protocol import isobus_guidance as g
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.grant import CommandSigner, GrantSigner, StandInSupervisor
from rowpilot.protocol.isobus_guidance import CurvatureCommandStatus
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohMode, ZenohSettings
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.stats import percentile, summary
from rowpilot.services.runtime.zenoh_session import open_session
from rowpilot.sim.isobus_tractor import SteerReadyParams, SteerReadyTractor, TractorState
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter

KEYS = KeySpace("benchisobus")
PUBLISH_PERIOD_S = 0.02
DT_S = 0.005
RESPONSE_BAND = 0.02
ENGAGE_TIMEOUT_S = 15.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``bench steering --vehicle isobus`` beside bench steering's own
    (``--hold-s``, ``--no-load``, ``--realtime-priority``)."""
    parser.add_argument("--step-1pm", type=float, default=0.1,
                        help="isobus: curvature steps 0 -> +C -> -C -> 0 (1/m, default 0.1)")
    parser.add_argument("--exits", type=int, default=10, help="isobus: operator overrides to time")
    parser.add_argument("--grant-losses", type=int, default=5, help="isobus: withheld grants to time")


def _periods(stamps: list[float]) -> dict:
    p = sorted((b - a) * 1000.0 for a, b in zip(stamps, stamps[1:]))
    if not p:
        return {"n": 0}
    dev = sorted(abs(x - g.GSC_PERIOD_S * 1000.0) for x in p)
    return {"n": len(p), "p1": round(percentile(p, 1), 3), "p50": round(percentile(p, 50), 3),
            "p99": round(percentile(p, 99), 3), "max": round(p[-1], 3), "min": round(p[0], 3),
            "abs_dev_p99": round(percentile(dev, 99), 3)}


@dataclass
class _Commanded:
    auto: bool = False
    seq: int = 0
    curvature_1pm: float = 0.0
    publishing: bool = True


class _IsobusBench:
    def __init__(self, args: argparse.Namespace, endpoint: str) -> None:
        self.args = args
        self.endpoint = endpoint
        self.tractor = SteerReadyTractor(SteerReadyParams(max_curvature_1pm=0.25))
        self.adapter = SlcanPtyAdapter(self._on_frame, bus_bitrate=g.ISOBUS_BITRATE, extended=True)
        self.commanded = _Commanded()
        self.gsc: list[tuple[float, g.GuidanceSystemCommand]] = []
        self.exit_gmi_at: float | None = None
        self.samples: list[tuple[float, float]] | None = None  # (time, actual curvature)
        self.driver_torque_nm = 0.0
        self.last_diag: m.Diagnostics | None = None
        self.last_grant_at = 0.0

    def _send(self, frames: list[g.J1939Frame]) -> None:
        for frame in frames:
            self.adapter.send(frame.can_id, frame.data)
            if frame.ident.pgn == g.PGN_GMI and self.exit_gmi_at is None \
                    and g.decode_gmi(frame.data).reset_request is g.ResetRequest.REQUIRED:
                self.exit_gmi_at = time.monotonic()

    def _on_frame(self, can_id: int, data: bytes, now: float) -> None:
        self._send(self.tractor.receive(can_id, data, now))
        if g.decode_id(can_id).pgn == g.PGN_GSC:
            self.gsc.append((now, g.decode_gsc(data)))

    async def _machine(self) -> None:
        self._send(self.tractor.start(time.monotonic()))
        t = time.monotonic()
        while True:
            now = time.monotonic()
            if now - t > 0.5:
                t = now
            self.adapter.poll()
            while t <= now:
                self._send(self.tractor.step(t, DT_S, self.driver_torque_nm))
                if self.samples is not None:
                    self.samples.append((t, self.tractor.curvature_1pm))
                t += DT_S
            await asyncio.sleep(max(0.0, t - time.monotonic()))

    async def run(self) -> dict:
        self.adapter.start()
        bus = await ZenohBus.connect(ZenohSettings(connect=(self.endpoint,)))
        work = Path(tempfile.mkdtemp(prefix="rowpilot-bench-isobus-"))
        signer = GrantSigner(load_or_create_grant_key(work / "rowpilot-grant.key"), KEYS.vehicle)
        self.grants = StandInSupervisor(signer)
        self.commands = CommandSigner(signer)
        bridge = subprocess.Popen(
            [sys.executable, "-m", "rowpilot", "bridge-isobus", "--vehicle", KEYS.vehicle, "--connect", self.endpoint,
             "--log-level", "WARNING", "--can-interface", "slcan", "--can-channel", self.adapter.slave_path,
             "--realtime-priority", str(self.args.realtime_priority)],
            start_new_session=True, cwd=work)
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self._machine()), tg.create_task(self._publish(bus)),
                         tg.create_task(self._watch_diag(bus))]
                try:
                    return await self._measure()
                finally:
                    for task in tasks:
                        task.cancel()
        finally:
            bridge.kill()
            bridge.wait()
            bus.close()
            self.adapter.close()
            shutil.rmtree(work, ignore_errors=True)

    async def _publish(self, bus: ZenohBus) -> None:
        modes = bus.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
        commands = bus.publisher(KEYS.key(Signal.STEER_COMMAND))
        challenges = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=4)
        while True:
            c = self.commanded
            while (sample := challenges.get_nowait()) is not None:
                with contextlib.suppress(MessageDecodeError):
                    status = m.decode(sample.payload, m.SteerStatus, sample.key)
                    self.grants.saw(status)
                    self.commands.saw(status)
            if c.publishing:
                if c.auto:
                    modes.send(self.grants.auto(c.seq, time.monotonic(), 0.2))
                    self.last_grant_at = time.monotonic()
                else:
                    modes.send(self.grants.manual(c.seq, time.monotonic()))
            commands.send(self.commands.sign(m.SteerCommand(
                stamp=time.time(), kind=m.VehicleKind.ISOBUS, mode=m.Mode.AUTO,
                target_angle_deg=math.degrees(math.atan(c.curvature_1pm * 2.8)), curvature_1pm=c.curvature_1pm)))
            await asyncio.sleep(PUBLISH_PERIOD_S)

    async def _watch_diag(self, bus: ZenohBus) -> None:
        async for sample in bus.subscribe(KEYS.diagnostics("bridge-isobus"), maxsize=4):
            with contextlib.suppress(MessageDecodeError):
                self.last_diag = m.decode(sample.payload, m.Diagnostics)

    async def _engage(self) -> None:
        """Manual (a new seq), then auto (the next), until the machine follows."""
        deadline = time.monotonic() + ENGAGE_TIMEOUT_S
        c = self.commanded
        while time.monotonic() < deadline:
            c.publishing, c.auto = True, False
            c.seq += 1
            await asyncio.sleep(0.3)
            c.seq += 1
            c.auto = True
            for _ in range(40):
                await asyncio.sleep(0.02)
                if self.tractor.state is TractorState.ENGAGED:
                    return
        raise RuntimeError(f"the tractor never engaged through the bridge (state {self.tractor.state.value})")

    async def _measure(self) -> dict:
        await self._engage()
        size = self.args.step_1pm
        steps = []
        arrivals_from = time.monotonic()
        for frm, to in ((0.0, size), (size, -size), (-size, 0.0)):
            steps.append(await self._step(frm, to))
        periods = _periods([t for t, c in self.gsc if t >= arrivals_from])
        exits = await self._exits(self.args.exits)
        losses = await self._grant_losses(self.args.grant_losses)
        doc = {"curvature_steps": steps, "gsc_period_ms": periods, "exit_to_not_intended_ms": summary(exits),
               "grant_loss_to_not_intended_ms": summary(losses), "load": not self.args.no_load,
               "realtime_priority": self.args.realtime_priority}
        if self.last_diag is not None:
            counters = self.last_diag.counters
            doc["bridge_tx_period_ms"] = {name: counters[f"tx_period_{name}_us"] / 1000.0
                                          for name in ("p1", "p50", "p99", "max")
                                          if f"tx_period_{name}_us" in counters}
        return doc

    async def _step(self, frm: float, to: float) -> dict:
        """One step from ``frm`` (reached first, engaged); on a loaded machine an
        engagement can drop (a grant delivered late latches the bridge): the step
        is then taken again, up to three times, and ``attempts`` says so."""
        for attempt in range(1, 4):
            if self.tractor.state is not TractorState.ENGAGED:
                await self._engage()
            self.commanded.curvature_1pm = frm
            await asyncio.sleep(1.0)
            self.samples = []
            t0 = time.monotonic()
            self.commanded.curvature_1pm = to
            held = True
            end = t0 + self.args.hold_s
            while time.monotonic() < end:
                await asyncio.sleep(0.02)
                held = held and self.tractor.state is TractorState.ENGAGED
            samples, self.samples = self.samples, None
            if held:
                break
        return {**self._step_figures(samples, t0, frm, to), "attempts": attempt}

    def _step_figures(self, samples: list[tuple[float, float]], t0: float, frm: float, to: float) -> dict:
        size = to - frm
        band = RESPONSE_BAND * abs(size)
        response = next((t - t0 for t, k in samples if t >= t0 and abs(k - to) <= band), math.nan)
        beyond = max((math.copysign(1.0, size) * (k - to) for t, k in samples if t >= t0), default=0.0)
        steady = [abs(k - to) for t, k in samples if t >= samples[-1][0] - 0.5] if samples else []
        return {"from_1pm": frm, "to_1pm": to, "response_time_s": round(response, 3),
                "overshoot_pct": round(max(beyond, 0.0) / abs(size) * 100.0, 3),
                "steady_error_mean_1pm": round(sum(steady) / len(steady), 5) if steady else math.nan,
                "sign_ok": bool(samples) and math.copysign(1.0, samples[-1][1] - frm) == math.copysign(1.0, size)}

    async def _exits(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            await self._engage()
            await asyncio.sleep(0.3)
            self.exit_gmi_at = None
            self.driver_torque_nm = 5.0
            deadline = time.monotonic() + 3.0
            while self.exit_gmi_at is None and time.monotonic() < deadline:
                await asyncio.sleep(0.002)
            self.driver_torque_nm = 0.0
            exit_at = self.exit_gmi_at
            if exit_at is None:
                continue
            while time.monotonic() < exit_at + 1.0:
                first = next((t for t, c in self.gsc if t >= exit_at
                              and c.status is CurvatureCommandStatus.NOT_INTENDED), None)
                if first is not None:
                    out.append((first - exit_at) * 1000.0)
                    break
                await asyncio.sleep(0.002)
        return out

    async def _grant_losses(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            await self._engage()
            await asyncio.sleep(0.3)
            self.commanded.publishing = False  # commands go on, grants stop
            await asyncio.sleep(0.01)
            lost_at = self.last_grant_at
            while time.monotonic() < lost_at + 1.0:
                first = next((t for t, c in self.gsc if t >= lost_at
                              and c.status is CurvatureCommandStatus.NOT_INTENDED), None)
                if first is not None:
                    out.append((first - lost_at) * 1000.0)
                    break
                await asyncio.sleep(0.002)
            self.commanded.publishing = True
        return out


async def run(args: argparse.Namespace) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(mode=ZenohMode.ROUTER, connect=(), listen=(endpoint,)))
    load = None if args.no_load else _start_load()
    try:
        return await _IsobusBench(args, endpoint).run()
    finally:
        if load is not None:
            load.kill()
            load.wait()
        router.close()
