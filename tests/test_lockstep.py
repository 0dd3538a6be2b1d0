"""The lockstep simulator (sim/lockstep.py): determinism, fidelity of its sensor
models to the device emulators, and closed loops of every controller.

The speed claim (200x real time for the orchard run) is a benchmark
(``rowpilot bench sim``), not asserted here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol import compass_tcm as tcm
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import VehicleKind
from rowpilot.protocol.nmea import GgaMessage, HdtMessage, NmeaFramer, decode_sentence
from rowpilot.bench.tracking import Job, _merge, summarise
from rowpilot.services.navigator.controllers import CONTROLLERS
from rowpilot.services.navigator.core import RowStats
from rowpilot.sim.compass_emulator import TcmEmulator, TcmEmulatorParams
from rowpilot.sim.gnss_emulator import GnssEmulator, GnssEmulatorParams, TrueAntenna
from rowpilot.sim.lockstep import (
    CompassModel,
    GnssErrorModel,
    LockstepSettings,
    field_plan,
    orchard_plan,
    run_lockstep,
)

TRACKED, WHEELED = VehicleKind.TRACKED, VehicleKind.WHEELED


def _figures(result):
    return [(r.row, r.measured.count, r.measured.mean_m, r.measured.std_m, r.truth.max_m, r.truth.min_m)
            for r in result.rows] + [result.sim_time_s]


def test_same_seed_same_run_different_seed_different_run():
    plan = orchard_plan(rows=2, row_length_m=12.0)
    a = run_lockstep(plan, LockstepSettings(controller="rowpilot", seed=3))
    b = run_lockstep(plan, LockstepSettings(controller="rowpilot", seed=3))
    c = run_lockstep(plan, LockstepSettings(controller="rowpilot", seed=4))
    assert a.completed and b.completed and c.completed
    assert _figures(a) == _figures(b)
    assert _figures(a) != _figures(c)


def test_gnss_error_model_is_the_emulators():
    """Same generator, same errors: the lockstep's fix equals the emulator's NMEA
    position to the sentences' resolution, and its HDT heading to 0.001 deg."""
    frame = LocalFrame(39.9, 116.3, 50.0)
    emulator = GnssEmulator(GnssEmulatorParams(), frame, np.random.default_rng(42))
    model = GnssErrorModel(GnssEmulatorParams(), np.random.default_rng(42))
    framer = NmeaFramer()
    for k in range(30):
        t = 1_700_000_000.0 + 0.1 * k
        truth = TrueAntenna(3.0 + 0.05 * k, 10.0 + 0.5 * k, 1.4, 0.55, 10.0, 10.0)
        gga = hdt = None
        for raw in framer.feed(emulator.epoch(t, truth)):
            msg = decode_sentence(raw)
            gga = msg if isinstance(msg, GgaMessage) else gga
            hdt = msg if isinstance(msg, HdtMessage) else hdt
        assert gga is not None and hdt is not None
        east, north, _ = frame.to_enu(gga.lat_deg, gga.lon_deg, gga.alt_m)
        fix = model.measure(t, truth.east_m, truth.north_m, truth.heading_deg, truth.speed_mps)
        assert fix.east_m == pytest.approx(east, abs=1e-4)
        assert fix.north_m == pytest.approx(north, abs=1e-4)
        assert fix.heading_deg == pytest.approx(hdt.heading_deg, abs=1e-3)
    # The error is the spec's order (8 mm + 1 ppm RMS), not zero.
    assert 0.0 < math.hypot(fix.east_m - truth.east_m, fix.north_m - truth.north_m) < 0.06


def test_compass_model_is_the_emulators():
    emulator = TcmEmulator(TcmEmulatorParams(), np.random.default_rng(5))
    model = CompassModel(TcmEmulatorParams(), np.random.default_rng(5))
    framer = tcm.TcmFramer()
    for k in range(20):
        attitude = (359.9 - 3.0 * k, 2.0, -1.5)
        frames = list(framer.feed(emulator.data_frame(*attitude)))
        data = frames[0].to_compass_data()
        heading, pitch, roll = model.read(*attitude)
        assert heading == pytest.approx(data.heading_deg, abs=1e-3)
        assert pitch == pytest.approx(data.pitch_deg, abs=1e-3)
        assert roll == pytest.approx(data.roll_deg, abs=1e-3)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_tracked_orchard_closed_loop_every_controller(name):
    """Two rows and a pivot turn of the orchard plan at 2 km/h, every controller:
    the mission completes, the turn is done, the TRUE error on the rows stays
    inside the orchard's 0.3 m safe distance."""
    result = run_lockstep(orchard_plan(rows=2, row_length_m=20.0),
                          LockstepSettings(controller=name, speed_kmh=2.0, seed=1, turn_corridor_m=1.0))
    assert result.completed
    assert [r.row for r in result.rows] == [0, 1]
    assert all(t.completed for t in result.turns) and len(result.turns) == 1
    assert result.true_max_abs_xte_m() < 0.3


@pytest.mark.parametrize("name", sorted(set(CONTROLLERS) - {"paper-pursuit"}))
def test_wheeled_field_closed_loop_every_controller(name):
    """Two passes and a U-turn at 8 km/h through the ECU firmware at 1 kHz: the
    mission completes and, once the line is acquired after the turn (10 m), the
    true error is inside 0.3 m. Stanley only has to complete: with its published
    gain (k = 2.5 1/s) behind the ECU's ramp it weaves +-0.5 m after the U-turn at
    this speed (the benchmark reports it), which the supervisor trips at its 0.3 m
    safe distance: the controllers are compared here under a standing grant."""
    result = run_lockstep(field_plan(passes=2, length_m=30.0),
                          LockstepSettings(kind=WHEELED, controller=name, speed_kmh=8.0, seed=1, start_behind_m=5.0,
                                           turn_corridor_m=1.5, settle_m=10.0, supervisor=False))
    assert result.completed
    assert [r.row for r in result.rows] == [0, 1]
    assert all(t.completed for t in result.turns)
    if name != "stanley":
        assert max(r.settled_truth.max_abs_m for r in result.rows) < 0.3


def test_rowpilot_tracked_holds_the_line_without_the_limit_cycle():
    """The demo's +-15 cm oscillation (12 m wavelength) at 2 km/h is gone."""
    result = run_lockstep(orchard_plan(rows=1, row_length_m=30.0),
                          LockstepSettings(controller="rowpilot", speed_kmh=2.0, seed=2, start_behind_m=2.0))
    assert result.completed
    assert result.true_max_abs_xte_m() < 0.06
    assert result.true_mean_abs_xte_m() < 0.015


def test_wheeled_acquisition_from_one_metre_without_overshoot():
    # 1 m off the line is outside the supervisor's engage preconditions (safe
    # distance 0.3 m): the acquisition itself is studied under a standing grant.
    result = run_lockstep(field_plan(passes=1, length_m=50.0),
                          LockstepSettings(kind=WHEELED, controller="rowpilot", speed_kmh=8.0, seed=1,
                                           start_left_m=1.0, start_behind_m=5.0, settle_m=25.0, trace=True,
                                           supervisor=False))
    assert result.completed
    on_row = [x for x, on in zip(result.trace.true_xte_m, result.trace.on_row) if on]
    assert on_row[0] > 0.8  # it starts a metre left
    assert min(on_row) > -0.1  # no overshoot beyond 0.1 m
    assert result.rows[0].settled_truth.max_abs_m < 0.05


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=20), min_size=1, max_size=5))
def test_bench_pools_row_statistics_exactly(chunks):
    """bench tracking pools per-run Welford statistics: same as one pass over all samples."""
    parts = []
    for chunk in chunks:
        s = RowStats()
        for v in chunk:
            s = s.add(v)
        parts.append(s)
    flat = [v for chunk in chunks for v in chunk]
    merged = _merge(parts)
    assert merged.count == len(flat)
    assert merged.mean_m == pytest.approx(sum(flat) / len(flat), abs=1e-12)
    if len(flat) > 1:
        mean = sum(flat) / len(flat)
        std = math.sqrt(sum((v - mean) ** 2 for v in flat) / (len(flat) - 1))
        assert merged.std_m == pytest.approx(std, rel=1e-9, abs=1e-12)
    assert merged.max_m == max(flat) and merged.min_m == min(flat)


def test_bench_summary_fields():
    job = Job(TRACKED, "rowpilot", 2.0, 1)
    result = run_lockstep(orchard_plan(rows=2, row_length_m=10.0), LockstepSettings(controller="rowpilot", seed=1))
    doc = summarise([result, result])
    assert job.controller == doc["controller"] == "rowpilot"
    assert {"vehicle", "controller", "speed_kmh", "runs", "max_abs_xte_m", "mean_abs_xte_m", "mean_xte_m",
            "std_xte_m", "true_max_abs_xte_m", "true_mean_abs_xte_m", "rows", "turns_ok"} <= set(doc)
    assert doc["runs"] == 2 and doc["vehicle"] == "tracked" and doc["turns_ok"]
    assert [r["row"] for r in doc["rows"]] == [0, 1]
    assert doc["max_abs_xte_m"] == pytest.approx(result.measured_max_abs_xte_m(), abs=1e-4)


def test_the_real_supervisor_refuses_to_engage_outside_the_safe_distance():
    """The lockstep runs the supervisor's core: 1 m off the line, engage is refused
    (XTE beyond the safe distance) and the vehicle never leaves manual."""
    result = run_lockstep(field_plan(passes=1, length_m=20.0),
                          LockstepSettings(kind=WHEELED, controller="rowpilot", speed_kmh=8.0, seed=1,
                                           start_left_m=1.0, start_behind_m=5.0, max_time_s=6.0))
    assert not [d for d in result.decisions if d.source == "supervisor" and d.what == "auto"]


def test_lockstep_decisions_engage_and_trip_at_mission_end():
    """Engagement, segment switches and the final trip come from the real cores."""
    result = run_lockstep(orchard_plan(rows=2, row_length_m=10.0), LockstepSettings(controller="rowpilot", seed=1))
    seq = [(d.source, d.what, d.code or d.row) for d in result.decisions]
    assert seq[0] == ("navigator", "mission_loaded", 0)
    assert ("supervisor", "auto", "engaged") in seq
    assert seq[-1] == ("supervisor", "manual", "NAV_NOT_READY")
    nav = [(w, r) for s_, w, r in seq if s_ == "navigator"]
    assert nav[-2:] == [("row_finished", 1), ("mission_complete", 1)]
