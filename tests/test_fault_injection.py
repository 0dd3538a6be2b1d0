"""Fault injection on the whole wheeled vehicle.

Real processes over Zenoh on loopback: a router (this process), the simulator
with a tap on its CAN bus (sim/bus_tap.py: the ECU emulator behind
slcan on a pty), ``gnss``, ``compass``, ``navigator`` on one long row,
``steering``, ``bridge-can`` and ``supervisor``, started once for the module
(:class:`rowpilot.bench.safety.VehicleRig`, shared with ``rowpilot bench
safety``). Every test engages through ``supervisor/engage`` as an operator does,
sees auto frames on the bus, injects one fault and times it to the first manual
frame (0x005 Data[0] != 2) read off the bus, then checks that no frame with
mode 2 follows it until the next engage request.

Bounds are the goals (docs/design.md "Safety rules") with room for a loaded
2-core CI machine; the goals themselves are measured by ``rowpilot bench safety``
(docs/safety.md).
"""

from __future__ import annotations

import os
import time

import pytest
import pytest_asyncio

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.messages import Mode
from rowpilot.bench.safety import RigSettings, Trip, VehicleRig

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(300)]

STATUS_TIMEOUT_MS = 200.0  # steer/status older than 200 ms
GNSS_STALE_MS = 300.0  # gnss/fix older than 3 periods of 10 Hz
ATTITUDE_STALE_MS = 150.0  # compass/attitude older than 3 periods of 20 Hz
FLOAT_GRACE_MS = 2000.0  # supervisor.rtk_float_grace_s
KILL_GOAL_MS = 250.0
LOADED_MARGIN_MS = 100.0  # scheduling on a loaded 2-core machine


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def rig(tmp_path_factory):
    vehicle_rig = VehicleRig(RigSettings(vehicle=f"fault{os.getpid()}"), tmp_path_factory.mktemp("fault"))
    try:
        await vehicle_rig.start()
        yield vehicle_rig
        # "After a trip" runs to the next engage request: the last one ends here.
        await vehicle_rig.tap.settled()
        vehicle_rig.count_auto_after_trip()
        assert vehicle_rig.auto_frames_after_trip == 0
        assert vehicle_rig.tap.lost == 0, "records lost on the bus tap: the frame counts would not be proven"
    finally:
        await vehicle_rig.close()


def _context(rig: VehicleRig, trip: Trip) -> str:
    dead = {name: rig.procs[name].log_tail() for name in rig.dead()}
    return f"{trip.cause}: {trip.latency_ms:.1f} ms, reason {trip.reason!r}, extra {trip.extra}, dead {dead}"


async def _check(rig: VehicleRig, trip: Trip, bound_ms: float, codes: tuple[str, ...] = (),
                 min_ms: float = 0.0, killed: tuple[str, ...] = ()) -> None:
    """The common assertions: latency within bounds, the supervisor's reason names
    one of ``codes``, no auto frame after the first manual one, and no process
    has died but those killed on purpose."""
    auto_after = await rig.finish(trip)
    assert min_ms <= trip.latency_ms < bound_ms, _context(rig, trip)
    if codes:
        assert any(code in trip.reason for code in codes), _context(rig, trip)
    assert auto_after == 0, _context(rig, trip)
    assert sorted(rig.dead()) == sorted(killed), _context(rig, trip)


async def _restarted(rig: VehicleRig, trip: Trip | None, names: tuple[str, ...]) -> None:
    """Start the killed services again; still no auto frame since the trip (the
    restarted ones join manual: a new engage is needed)."""
    await rig.restart(names)
    if trip is not None:
        await rig.tap.settled()
        assert rig.auto_frames_since(trip.manual_t) == 0, _context(rig, trip)


# -- the trips ------------------------------------------------------------------------------


async def test_driver_torque_beyond_threshold(rig):
    """docs/paper-wheeled-steering.md "Driver override": goal < 20 ms end to end (bench), and
    < 5 ms from the bridge's receipt of the status (its local trip)."""
    trip = await rig.torque_trip()
    await _check(rig, trip, 100.0, ("TORQUE_OVERRIDE", "ECU_FAULT"))
    assert trip.extra["receipt_to_manual_ms"] < 20.0, _context(rig, trip)
    # The ECU left auto: by its own override rule (the third line), or because the
    # bridge's local trip (1-2 ms) got a manual frame to it before its 2-sample
    # debounce completed; either way a layer below the supervisor acted.
    ecu = rig.tap.of("ecu", trip.fault_t)
    assert ecu and ecu[0]["mode"] != "auto"
    manual_first = [f for f in rig.tap.of("frame", trip.fault_t)
                    if f["id"] == 0x005 and f["mode"] != 2 and f["t"] <= ecu[0]["t"]]
    assert "driver_override" in ecu[0]["faults"] or manual_first, _context(rig, trip)


async def test_ecu_status_silence(rig):
    trip = await rig.silence_trip()
    await _check(rig, trip, STATUS_TIMEOUT_MS + LOADED_MARGIN_MS, ("ECU_STATUS_TIMEOUT", "ECU_LINK_DOWN"),
                 min_ms=STATUS_TIMEOUT_MS)


async def test_gnss_silence(rig):
    trip = await rig.gnss_silence_trip()
    await _check(rig, trip, GNSS_STALE_MS + LOADED_MARGIN_MS + 50.0, ("GNSS_STALE",), min_ms=GNSS_STALE_MS)


async def test_gnss_float_beyond_the_grace(rig):
    """RTK float is tolerated for rtk_float_grace_s, then trips (docs/design.md)."""
    trip = await rig.gnss_quality_trip(int(m.GgaFixQuality.RTK_FLOAT), timeout_s=FLOAT_GRACE_MS / 1000.0 + 3.0)
    await _check(rig, trip, FLOAT_GRACE_MS + LOADED_MARGIN_MS + 100.0, ("GNSS_FLOAT_GRACE_EXCEEDED",),
                 min_ms=FLOAT_GRACE_MS)


async def test_gnss_no_fix(rig):
    trip = await rig.gnss_quality_trip(int(m.GgaFixQuality.INVALID))
    await _check(rig, trip, GNSS_STALE_MS + LOADED_MARGIN_MS + 50.0, ("GNSS_NOT_RTK_FIXED", "GNSS_STALE"))


async def test_gnss_quality_below_float(rig):
    """An autonomous fix (GGA quality 1): no grace, at the first such fix (the
    supervisor's own rule, or the navigator refusing it, whichever lands first)."""
    trip = await rig.gnss_quality_trip(int(m.GgaFixQuality.GPS))
    await _check(rig, trip, 100.0 + LOADED_MARGIN_MS, ("GNSS_NOT_RTK_FIXED", "not RTK fixed (GGA quality 1"))


async def test_compass_silence(rig):
    """The wheeled tractor steers on either heading source (the dual-antenna
    gnss/heading or the compass): losing one is no trip, the compass falling
    silent while it is the only one is."""
    trip = await rig.compass_trip()
    assert trip.extra["manual_frames_compass_silent_with_gnss_heading"] == 0, _context(rig, trip)
    assert trip.extra["manual_frames_gnss_heading_lost_with_compass"] == 0, _context(rig, trip)
    await _check(rig, trip, ATTITUDE_STALE_MS + LOADED_MARGIN_MS + 50.0, ("ATTITUDE_STALE", "NAV_NOT_READY"),
                 min_ms=ATTITUDE_STALE_MS)


async def test_xte_beyond_safe_distance(rig):
    """|xte| > 0.3 m: the next GNSS epoch (10 Hz) shows it."""
    trip = await rig.xte_trip(0.5)
    assert trip.extra["xte_before_m"] is not None and abs(trip.extra["xte_before_m"]) < 0.1, _context(rig, trip)
    await _check(rig, trip, 100.0 + LOADED_MARGIN_MS + 100.0, ("XTE_BEYOND_SAFE_DISTANCE",))


@pytest.mark.parametrize("service", ["navigator", "steering", "gnss"])
async def test_required_service_killed(rig, service):
    """SIGKILL: the liveliness token goes in milliseconds, the supervisor trips."""
    trip = None
    try:
        trip = await rig.kill_trip((service,))
        await _check(rig, trip, KILL_GOAL_MS, (f"SERVICE_LOST:{service}",), killed=(service,))
    finally:
        await _restarted(rig, trip, (service,))


async def test_bridge_killed(rig):
    """Nobody is left to send a manual frame: the ECU's own 200 ms timeout ends
    auto; the restarted bridge sends manual only (latched at start-up)."""
    trip = None
    try:
        trip = await rig.kill_trip(("bridge-can",))
        await _check(rig, trip, KILL_GOAL_MS + LOADED_MARGIN_MS, ("SERVICE_LOST:bridge-can",), killed=("bridge-can",))
        assert 195.0 <= trip.extra["last_frame_to_ecu_manual_ms"] < 250.0, _context(rig, trip)
        ended = rig.tap.of("ecu", trip.fault_t)[0]
        assert "comms_timeout" in ended["faults"]
    finally:
        await _restarted(rig, trip, ("bridge-can",))
    new_bridge = await rig.tap.first(lambda r: r["kind"] == "frame" and r["t"] > trip.manual_t, 10.0)
    assert new_bridge["mode"] != 2  # latched at start-up: manual until a new engagement


async def test_supervisor_killed(rig):
    """The bridge's grant is no longer renewed: manual within 200 ms of the last one."""
    trip = None
    try:
        trip = await rig.kill_trip(("supervisor",))
        await _check(rig, trip, KILL_GOAL_MS + LOADED_MARGIN_MS, killed=("supervisor",))
    finally:
        await _restarted(rig, trip, ("supervisor",))


async def test_supervisor_and_bridge_killed(rig):
    """Both lines above the ECU gone at once: its own 200 ms timeout still ends auto."""
    trip = None
    try:
        trip = await rig.kill_trip(("supervisor", "bridge-can"))
        await _check(rig, trip, KILL_GOAL_MS + LOADED_MARGIN_MS, killed=("supervisor", "bridge-can"))
        assert 195.0 <= trip.extra["last_frame_to_ecu_manual_ms"] < 250.0, _context(rig, trip)
    finally:
        await _restarted(rig, trip, ("supervisor", "bridge-can"))


# -- malformed payloads -----------------------------------------------------------------------

# Not one of these is a valid message of any type (checked below before use).
GARBAGE: tuple[bytes, ...] = (
    b"",
    b"\x00\xff\xfe\x80garbage",
    b"not json",
    b"null",
    b"[]",
    b"{}",
    b'{"stamp": "yesterday"}',
    b'{"stamp": 1e999, "mode": "sideways"}',
    b'{"stamp": 1.0, "mode": 2, "quality": "fixed", "angle_deg": "left"}',
    b"[" * 5000,
    b'{"stamp": 1.0' + b" " * 70000 + b"}",
)

# input key -> {service: the stream its diagnostics count decode errors under}
INPUTS: dict[Signal, tuple[type, dict[str, str]]] = {
    Signal.GNSS_FIX: (m.GnssFix, {"supervisor": "gnss/fix", "navigator": "gnss/fix"}),
    Signal.GNSS_HEADING: (m.GnssHeading, {"supervisor": "gnss/heading", "navigator": "gnss/heading"}),
    Signal.COMPASS_ATTITUDE: (m.CompassAttitude, {"supervisor": "compass/attitude", "navigator": "compass/attitude"}),
    Signal.NAV_STATE: (m.NavState, {"supervisor": "nav/state"}),
    Signal.NAV_STEER_REQUEST: (m.SteerRequest, {"supervisor": "nav/steer_request", "steering": "nav/steer_request"}),
    Signal.STEER_COMMAND: (m.SteerCommand, {"bridge-can": "steer/command"}),
    Signal.STEER_STATUS: (m.SteerStatus, {"supervisor": "steer/status", "steering": "steer/status"}),
    Signal.SUPERVISOR_MODE: (m.SupervisorMode, {"bridge-can": "supervisor/mode"}),
}
BURST_ROUNDS = 3
QUERY_GARBAGE = 6  # the first six are no engage request either


def _decode_errors(diag: m.Diagnostics, stream: str) -> int:
    return diag.decode_errors.get(stream, 0)


async def test_malformed_payload_burst_trips_nothing(rig):
    """A burst of garbage on every input key and on supervisor/engage: every
    service drops it and counts it; nothing trips, nothing crashes."""
    for signal_, (msg_type, _streams) in INPUTS.items():
        for payload in GARBAGE:
            with pytest.raises(MessageDecodeError):
                m.decode(payload, msg_type, signal_.path)
    for payload in GARBAGE[:QUERY_GARBAGE]:
        with pytest.raises(MessageDecodeError):
            m.decode(payload, m.EngageRequest, Signal.SUPERVISOR_ENGAGE.path)
    engaged = await rig.engage()
    seq = rig.modes.latest.seq
    services = sorted({s for _t, streams in INPUTS.values() for s in streams})
    before = {name: await rig.diagnostics_after(name, engaged) for name in services}
    manual_frames = 0
    replies: list[m.EngageReply] = []
    for _ in range(BURST_ROUNDS):
        for signal_ in INPUTS:
            pub = rig.publisher(rig.keys.key(signal_))
            for payload in GARBAGE:
                pub.put(payload)
        for payload in GARBAGE[:QUERY_GARBAGE]:
            for raw in await rig.bus.query(rig.keys.key(Signal.SUPERVISOR_ENGAGE), payload, timeout_s=1.0):
                replies.append(m.decode(raw, m.EngageReply))
        manual_frames += await rig.hold_auto(0.05)
    burst_end = time.monotonic()
    manual_frames += await rig.hold_auto(0.5)
    assert manual_frames == 0, f"manual frames during the burst; modes {rig.modes.changes[-3:]}"
    assert rig.modes.latest.mode is Mode.AUTO and rig.modes.latest.seq == seq
    assert rig.dead() == []
    assert replies and all(not r.accepted and r.reason.startswith("bad request") for r in replies)
    after = {name: await rig.diagnostics_after(name, burst_end) for name in services}
    for signal_, (_type, streams) in INPUTS.items():
        for service, stream in streams.items():
            counted = _decode_errors(after[service], stream) - _decode_errors(before[service], stream)
            # Some may be dropped unread (a full DROP_OLDEST inbox keeps the newest:
            # on a loaded machine the real 50 Hz stream can push a whole burst out);
            # none may pass: every garbage sample is either counted or dropped.
            dropped = after[service].drops.get(stream, 0) - before[service].drops.get(stream, 0)
            assert counted > 0 or dropped > 0, (signal_, service, after[service].decode_errors,
                                                after[service].drops)
    assert _decode_errors(after["supervisor"], "supervisor/engage") > _decode_errors(before["supervisor"],
                                                                                     "supervisor/engage")
    await rig.ask(Mode.MANUAL)
