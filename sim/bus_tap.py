"""The wheeled simulator with a tap on its CAN bus, for the fault-injection tests
and ``rowpilot bench safety``.

The wheeled vehicle's bus is the slcan pty between ``bridge-can`` and the ECU
emulator, so its frames are visible only inside the simulator process. This
harness runs the same pieces as ``rowpilot sim --vehicle-kind wheeled``
(sim/wheeled_realtime.py): :class:`sim.slcan_adapter.SlcanPtyAdapter` with the
ECU firmware on the plant (:class:`sim.assembly.WheeledAssembly`), the GNSS and
compass ptys, ``sim/truth`` and fault injection on ``sim/control`` (the real
:func:`rowpilot.sim.realtime.apply_controls`), and publishes what happens on the bus as one
JSON record per event on ``rowpilot/<v>/test/bus``. Every record carries
``seq`` (consecutive from 0, so a reader can prove it missed none; a missed one
is fetched again from the queryable ``rowpilot/<v>/test/bus_history``), ``kind`` and
``t`` (``time.monotonic()``, system-wide on one machine: the clock of the fault injection and of
every service on this machine):

* ``frame``: a frame the host sent, as the adapter read it off the pty:
  ``id``, ``mode`` (Data[0]: 0 manual, 2 auto), ``len``.
* ``status``: a 0x006 the ECU sent (``t`` after the write to the pty):
  ``mode``, ``torque_mv``, ``faults``.
* ``torque``: the ECU's measured column torque crossed the threshold
  (``over`` true) or came back within it; ``t`` is the control tick's time, when
  the ADC sampled it (docs/paper-wheeled-steering.md "Driver override": 800 mV).
* ``ecu``: the firmware changed mode (``mode``, ``faults``), at the tick's time.
* ``gnss``: an epoch was due: ``written`` (false while silent), ``quality``,
  ``heading`` (an HDT was in it).
* ``compass``: compass bytes were written (``t`` of the write).
* ``control``: a ``test/control`` command was applied (its fields echoed).
* ``lag``: the ECU loop woke ``lag_ms`` (> 5 ms) behind its 1 kHz grid: this
  process was not scheduled in time, so what it timed meanwhile is late too.

``test/control`` (JSON object) takes what ``sim/control`` cannot express:
``shift_left_m`` (move the vehicle sideways, positive to its left: a cross-track
error out of nowhere), ``place_east_m`` + ``place_heading_deg`` (put the control
point back on a north-south line, north unchanged), ``straighten`` (wheels to
0 deg), ``gnss_heading_silent`` (drop the HDT sentences: the second antenna lost).

Usage: ``python -m rowpilot.sim.bus_tap --config VEHICLE.toml [--start E,N,H]
[--speed-kmh V] [--seed N]``; prints the device JSON lines as ``rowpilot sim`` does.
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import dataclasses
import json
import logging
import math
import os
import signal
import sys
import time

from rowpilot.protocol.messages import VehicleKind
from rowpilot.protocol.steering_can import HOST_TO_ECU_ID, fault_names
from rowpilot.services.runtime.bus import Overflow, Publisher
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.service import (
    EXIT_CONFIG,
    ServiceContext,
    add_common_arguments,
    resolve_config,
    run_service,
    setup_logging,
)
from rowpilot.sim.assembly import SimSettings, WheeledAssembly
from rowpilot.sim.realtime import MAX_CATCH_UP_S, announce, apply_controls, gnss_loop, publish_periodic
from rowpilot.sim.ptys import PtyPort
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter

log = logging.getLogger(__name__)

BUS_SUFFIX = "test/bus"
CONTROL_SUFFIX = "test/control"
HISTORY_SUFFIX = "test/bus_history"
# The ECU loop's longest sleep: the 1 kHz control ticks are caught up in bursts
# this far apart at most (as in sim/wheeled_realtime.py).
ECU_WAKE_S = 0.002
# A catch-up backlog beyond this is recorded ("lag"): the harness itself ran late.
LAG_RECORD_S = 0.005


def bus_key(prefix: str) -> str:
    """``rowpilot/<v>/test/bus``: the tap's records."""
    return f"{prefix}/{BUS_SUFFIX}"


def control_key(prefix: str) -> str:
    """``rowpilot/<v>/test/control``: the harness's own fault injection."""
    return f"{prefix}/{CONTROL_SUFFIX}"


def history_key(prefix: str) -> str:
    """``rowpilot/<v>/test/bus_history``: queryable, records ``from``..``to`` again."""
    return f"{prefix}/{HISTORY_SUFFIX}"


class Recorder:
    """Numbers every record, publishes it at once (one sample per record) and keeps
    it, so that a reader can fetch what Zenoh dropped (a publisher's default
    congestion control drops samples when the machine is overloaded)."""

    def __init__(self, pub: Publisher) -> None:
        self._pub = pub
        self.history: list[bytes] = []

    def emit(self, kind: str, t: float, fields: dict[str, object]) -> None:
        doc = {"seq": len(self.history), "kind": kind, "t": t}
        doc.update(fields)
        line = json.dumps(doc, separators=(",", ":")).encode()
        self.history.append(line)
        self._pub.put(line)

    def lines(self, first: int, end: int) -> bytes:
        """Records ``first`` .. ``end - 1`` as JSON lines."""
        return b"\n".join(self.history[max(first, 0):max(end, 0)])


async def serve_history(ctx: ServiceContext, recorder: Recorder) -> None:
    """Answers ``{"from": a, "to": b}`` with records a .. b-1 (JSON lines)."""
    inbox = ctx.bus.queryable(history_key(ctx.keys.prefix))
    async for req in inbox:
        try:
            ask = json.loads(req.payload)
            req.reply(recorder.lines(int(ask["from"]), int(ask["to"])))
        except (ValueError, TypeError, KeyError) as err:
            log.warning("bus_tap: bad history query %r: %s", req.payload[:80], err)
            req.reply(b"")


class TappedWheeled(WheeledAssembly):
    """The simulator's wheeled assembly, reporting what the tests must time."""

    def __init__(self, settings: SimSettings, wheelbase_m: float, kingpin_track_m: float,
                 threshold_mv: float, recorder: Recorder) -> None:
        super().__init__(settings, wheelbase_m, kingpin_track_m)
        self.recorder = recorder
        self.threshold_mv = threshold_mv
        self.heading_silent = False
        self._torque_over = False
        self._ecu_mode = self.firmware.mode

    # -- the bus ------------------------------------------------------------------------

    def can_input(self, arbitration_id: int, data: bytes, now: float) -> None:
        """Every host frame is recorded, even while the ECU is deaf (steering_silent)."""
        if arbitration_id == HOST_TO_ECU_ID:
            self.recorder.emit("frame", now, {"id": arbitration_id, "mode": data[0] if data else None,
                                              "len": len(data)})
        super().can_input(arbitration_id, data, now)

    def step(self, now: float) -> bytes | None:
        payload = super().step(now)
        status = self.firmware.status()
        over = abs(status.torque_mv) > self.threshold_mv  # strictly beyond, as the supervisor reads it
        if over != self._torque_over:
            self._torque_over = over
            self.recorder.emit("torque", now, {"over": over, "torque_mv": status.torque_mv,
                                               "ecu_mode": self.firmware.mode.name.lower()})
        mode = self.firmware.mode
        if mode is not self._ecu_mode:
            self._ecu_mode = mode
            self.recorder.emit("ecu", now, {"mode": mode.name.lower(), "faults": list(fault_names(status.faults))})
        return payload

    def status_sent(self, t: float) -> None:
        status = self.firmware.status()
        self.recorder.emit("status", t, {"mode": status.mode.name.lower(), "torque_mv": status.torque_mv,
                                         "faults": list(fault_names(status.faults))})

    # -- the serial devices ---------------------------------------------------------------

    def gnss_epoch(self, t_unix: float) -> bytes:
        data = super().gnss_epoch(t_unix)
        if self.heading_silent and data:
            data = b"".join(line for line in data.splitlines(keepends=True) if b"HDT," not in line)
        self.recorder.emit("gnss", time.monotonic(), {"written": bool(data), "quality": int(self.gnss.quality),
                                                 "heading": b"HDT," in data})
        return data

    def compass_output(self, now: float) -> bytes:
        return self._noted(super().compass_output(now))

    def compass_input(self, data: bytes, now: float) -> bytes:
        return self._noted(super().compass_input(data, now))

    def _noted(self, out: bytes) -> bytes:
        if out:
            self.recorder.emit("compass", time.monotonic(), {"bytes": len(out)})
        return out

    # -- test/control ----------------------------------------------------------------------

    def apply_test_control(self, doc: dict, now: float) -> None:
        state = self.plant.state
        changes: dict[str, float] = {}
        if "shift_left_m" in doc:
            # yaw_rad is counter-clockwise from east: left of the heading is yaw + 90 deg.
            shift = float(doc["shift_left_m"])
            changes["x_m"] = state.x_m + shift * math.cos(state.yaw_rad + math.pi / 2.0)
            changes["y_m"] = state.y_m + shift * math.sin(state.yaw_rad + math.pi / 2.0)
        if "place_east_m" in doc:
            changes["x_m"] = float(doc["place_east_m"])
            heading_deg = float(doc.get("place_heading_deg", 0.0))
            changes["yaw_rad"] = math.pi / 2.0 - math.radians(heading_deg)
            changes["lateral_slip_mps"] = 0.0
        if doc.get("straighten"):
            changes["bicycle_angle_deg"] = 0.0
        if changes:
            self.plant.state = dataclasses.replace(state, **changes)
        if "gnss_heading_silent" in doc:
            self.heading_silent = bool(doc["gnss_heading_silent"])
        self.recorder.emit("control", now, {k: v for k, v in doc.items() if isinstance(v, (bool, int, float))})


async def ecu_loop(ctx: ServiceContext, assembly: TappedWheeled, adapter: SlcanPtyAdapter,
                   compass: PtyPort) -> None:
    """The 1 kHz ECU ticks on the wall clock's grid (as sim/wheeled_realtime.py)."""
    dt = assembly.dt_s
    t_sim = ctx.clock()
    while True:
        now = ctx.clock()
        if now - t_sim > LAG_RECORD_S:
            # This process was not run on time: what it timed meanwhile is late too.
            assembly.recorder.emit("lag", now, {"lag_ms": (now - t_sim) * 1000.0})
        if now - t_sim > MAX_CATCH_UP_S:
            ctx.diag.count("ecu_ticks_skipped", int((now - t_sim) / dt))
            t_sim = now
        while t_sim <= now:
            payload = assembly.step(t_sim)
            if payload is not None:
                adapter.send(0x006, payload)
                assembly.status_sent(time.monotonic())
            compass.write(assembly.compass_output(t_sim))
            t_sim += dt
        await asyncio.sleep(max(0.0, min(t_sim - ctx.clock(), ECU_WAKE_S)))


async def apply_test_controls(ctx: ServiceContext, assembly: TappedWheeled) -> None:
    inbox = ctx.bus.subscribe(control_key(ctx.keys.prefix), maxsize=32, overflow=Overflow.DROP_NEWEST)
    async for sample in inbox:
        try:
            doc = json.loads(sample.payload)
            if not isinstance(doc, dict):
                raise ValueError("not a JSON object")
            assembly.apply_test_control(doc, ctx.clock())
        except (ValueError, TypeError) as err:
            log.warning("bus_tap: bad test/control %r: %s", sample.payload[:80], err)


async def run_harness(ctx: ServiceContext, settings: SimSettings) -> None:
    geometry = ctx.config.wheeled
    recorder = Recorder(ctx.bus.publisher(bus_key(ctx.keys.prefix)))
    assembly = TappedWheeled(settings, geometry.wheelbase_m, geometry.kingpin_track_m,
                             ctx.config.supervisor.torque_threshold_mv, recorder)
    loop = asyncio.get_running_loop()
    gnss = PtyPort("gnss", "nmea")
    compass = PtyPort("compass", "tcm")
    # The adapter stamps host frames with time.monotonic(): the tests' clock.
    adapter = SlcanPtyAdapter(lambda can_id, data, now: assembly.can_input(can_id, data, now), clock=time.monotonic)
    adapter.start()
    try:
        compass.start_reading(loop, lambda data: compass.write(assembly.compass_input(data, ctx.clock())))
        devices = announce(ctx, [(gnss.name, gnss.protocol, gnss.path), (compass.name, compass.protocol, compass.path),
                                 ("ecu", "slcan", adapter.slave_path)])
        async with asyncio.TaskGroup() as tg:
            tg.create_task(ecu_loop(ctx, assembly, adapter, compass))
            tg.create_task(gnss_loop(ctx, assembly, gnss))
            tg.create_task(publish_periodic(ctx, assembly, devices))
            tg.create_task(apply_controls(ctx, assembly))
            tg.create_task(apply_test_controls(ctx, assembly))
            tg.create_task(serve_history(ctx, recorder))
    finally:
        adapter.close()
        for port in (gnss, compass):
            port.close(loop)


def _settings(args: argparse.Namespace, cfg) -> SimSettings:
    east, north, heading = (float(v) for v in args.start.split(","))
    g = cfg.gnss
    return SimSettings(kind=VehicleKind.WHEELED, seed=args.seed, speed_mps=args.speed_kmh / 3.6, start_east_m=east,
                       start_north_m=north, start_heading_deg=heading % 360.0,
                       origin_lat_deg=39.9 if math.isnan(g.origin_lat_deg) else g.origin_lat_deg,
                       origin_lon_deg=116.3 if math.isnan(g.origin_lon_deg) else g.origin_lon_deg,
                       origin_alt_m=g.origin_alt_m, antenna_height_m=cfg.antenna.height_m,
                       antenna_forward_m=cfg.antenna.forward_m, antenna_left_m=cfg.antenna.left_m)


def _die_with_parent() -> None:
    """As rowpilot/cli.py does for every service: SIGTERM when the process that
    started us (``ROWPILOT_PARENT_PID``) dies, so no harness outlives its test."""
    parent = os.environ.get("ROWPILOT_PARENT_PID")
    if not parent or not sys.platform.startswith("linux"):
        return
    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:  # the parent died before prctl took effect
        sys.exit(0)


def main(argv: list[str] | None = None) -> int:
    _die_with_parent()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_arguments(parser)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--speed-kmh", type=float, default=5.0)
    parser.add_argument("--start", default="0,0,0", help="EAST,NORTH,HEADING of the control point")
    args = parser.parse_args(argv)
    try:
        cfg = resolve_config(args, default_kind=VehicleKind.WHEELED)
        if cfg.kind is not VehicleKind.WHEELED:
            raise ConfigError(f"bus_tap: vehicle {cfg.id} is {cfg.kind.value}, not wheeled")
        settings = _settings(args, cfg)
    except (ConfigError, ValueError) as err:
        setup_logging(args.log_level)
        log.error("%s", err)
        return EXIT_CONFIG
    return run_service("sim", args, lambda ctx: run_harness(ctx, settings), config=cfg)


if __name__ == "__main__":
    sys.exit(main())
