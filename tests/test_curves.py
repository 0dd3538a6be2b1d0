"""Curved guidance: arc chains, AB curves and offset passes, the mission's curve segments, tracking."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.curves import arc_chain, resample
from rowpilot.services.navigator.mission import MissionError, load_mission, mission_from_json
from rowpilot.services.navigator.paths import ArcSegment, Path, PathError
from rowpilot.services.planner.coverage import VehicleSpec
from rowpilot.services.planner.guidance import offset_passes, plan_ab_curve

ORIGIN = LocalFrame(52.0, 5.0, 0.0)


def _circle(radius: float, n: int, sweep: float = math.pi) -> list[tuple[float, float]]:
    return [(radius * math.cos(sweep * i / n), radius * math.sin(sweep * i / n)) for i in range(n + 1)]


def test_arc_chain_of_a_circle_has_its_radius_and_no_kinks():
    segs = arc_chain(_circle(25.0, 2000), 0.5)
    assert all(isinstance(s, ArcSegment) for s in segs)
    assert all(abs(s.radius_m - 25.0) < 0.02 for s in segs)
    for a, b in zip(segs, segs[1:]):
        assert math.dist(a.end, b.start) < 1e-9
        assert abs(math.remainder(b.angle_at(0.0) - a.angle_at(a.length_m), 2 * math.pi)) < math.radians(0.01)
    assert Path(tuple(segs)).length_m == pytest.approx(25.0 * math.pi, rel=1e-4)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=2, max_size=12),
       st.floats(0.2, 3.0))
def test_arc_chain_passes_through_the_resampled_points(points, spacing):
    try:
        pts = resample(points, spacing)
    except PathError:
        return  # fewer than two distinct points
    try:
        segs = arc_chain(pts, spacing, resampled=True)
    except PathError:
        # A polyline that doubles back on itself (e.g. (0,1) -> (0,0) -> (0,1)) has no
        # arc through the turn: refused with a PathError, never a crash. It must reverse.
        headings = [math.atan2(b[1] - a[1], b[0] - a[0]) for a, b in zip(pts, pts[1:])]
        assert any(abs(abs(math.remainder(h2 - h1, 2 * math.pi)) - math.pi) < 1e-3
                   for h1, h2 in zip(headings, headings[1:])), pts
        return
    assert math.dist(segs[0].start, pts[0]) < 1e-6
    for seg, p in zip(segs, pts[1:]):
        assert math.dist(seg.end, p) < 1e-6


def test_offset_passes_are_parallel_and_lose_their_loops_inside_tight_bends():
    bend = [(0.0, 0.5 * i) for i in range(40)] + [(10 - 10 * math.cos(t), 20 + 10 * math.sin(t))
                                                   for t in [math.pi * i / 100 for i in range(101)]]
    bend += [(20.0, 20 - 0.5 * i) for i in range(41)]
    passes = dict(offset_passes(bend, 6.0, 2, 2, smooth_m=4.0))
    assert set(passes) >= {-1, 0, 1, 2}
    for k, pts in passes.items():
        line = LineString(pts)
        assert line.is_simple, k  # no self-intersection (the inside loop removed)
        if k > 0:  # outside the bend: a parallel curve k widths away
            mid = line.interpolate(0.5, normalized=True)
            assert LineString(passes[0]).distance(mid) == pytest.approx(6.0 * k, abs=0.3)


def test_ab_curve_plan_drives_every_pass_with_turns():
    pts = _circle(40.0, 400, math.pi / 2)
    plan = plan_ab_curve(pts, ORIGIN, VehicleSpec.default(VehicleKind.WHEELED), left=2, right=2)
    m = plan.metrics
    assert m["swaths"] == 5 and m["passes"] == [-2, -1, 0, 1, 2]
    assert m["turns"] == 4 and m["turns_within_min_radius"] and m["covered_fraction"] >= 0.99
    assert m["pass_min_radius_m"] == pytest.approx(28.0, abs=0.5)
    for a, b in zip(plan.path.segments, plan.path.segments[1:]):
        assert math.dist(a.end, b.start) < 0.02


def test_mission_curve_segments(tmp_path):
    doc = {"format": "rowpilot-mission", "version": 1, "mission_id": "contour",
           "segments": [{"type": "curve", "kind": "row", "row": 0, "points_m": [list(p) for p in _circle(25, 200)],
                         "spacing_m": 0.5},
                        {"type": "line", "kind": "headland", "start_m": [-25.0, 0.0], "end_m": [-25.0, -5.0]}]}
    (tmp_path / "m.json").write_text(json.dumps(doc))
    mission = load_mission(tmp_path / "m.json")
    assert mission.path.length_m == pytest.approx(25 * math.pi + 5, rel=1e-3)
    bad = dict(doc, segments=[{"type": "curve", "kind": "row", "points_m": [[0, 0]]}])
    with pytest.raises(MissionError, match=r"x\.json: segments\[0\]: curve: needs at least two distinct points"):
        mission_from_json(json.dumps(bad), "x.json")
    bad = dict(doc, segments=[{"type": "curve", "kind": "row", "points_m": [[0, 0], [1, 1]], "spacing_m": 0}])
    with pytest.raises(MissionError, match="spacing_m"):
        mission_from_json(json.dumps(bad), "x.json")


def test_plan_command_with_an_ab_curve(tmp_path):
    csv = tmp_path / "drive.csv"
    csv.write_text("east,north\n" + "\n".join(f"{x:.3f},{y:.3f}" for x, y in _circle(30.0, 300)) + "\n")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "plan", "--ab-curve", str(csv), "--passes-left", "1",
                           "--out", str(out), "--no-png"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["metrics"]["passes"] == [0, 1]
    assert len(load_mission(out / "mission.json").path.segments) > 300
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "plan", "--ab-curve", str(tmp_path / "none.csv"),
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "none.csv" in proc.stderr and "Traceback" not in proc.stderr


def test_tracking_a_25_m_curve_at_8_kmh():
    """The issue's goal: an AB curve of 25 m radius at 8 km/h (wheeled), max true |xte| <= 0.08 m."""
    from rowpilot.bench.curve import curve_figures, u_curve
    from rowpilot.sim.coverage import as_field_plan
    from rowpilot.sim.lockstep import LockstepSettings, run_lockstep

    plan = plan_ab_curve(u_curve(), ORIGIN, VehicleSpec.default(VehicleKind.WHEELED))
    result = run_lockstep(as_field_plan(plan.path, VehicleKind.WHEELED),
                          LockstepSettings(kind=VehicleKind.WHEELED, speed_kmh=8.0, seed=2, start_behind_m=5.0,
                                           trace=True))
    assert result.completed and not result.trips
    (row,) = curve_figures(plan.path, result).values()
    assert row["radius_m"] == pytest.approx(25.0, abs=0.5)
    assert row["max_abs_xte_m"] <= 0.08
