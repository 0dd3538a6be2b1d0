"""Whole coverage missions through the navigator: planned fields driven in the lockstep simulator
(the shipped cores), segment switching that stays on its swath, the mission start."""

from __future__ import annotations

import math

import pytest
from shapely.geometry import Polygon

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import GgaFixQuality, GnssFix, GnssHeading, VehicleKind
from rowpilot.services.navigator.controllers import make_controller
from rowpilot.services.navigator.core import Navigator, NavigatorNode, NavigatorParams
from rowpilot.services.navigator.paths import SegmentKind
from rowpilot.services.planner.boundary import field_from_local, load_boundary
from rowpilot.services.planner.coverage import PlannerParams, VehicleSpec, plan_coverage
from rowpilot.services.planner.shapes import SHAPES
from rowpilot.services.runtime.config import AntennaConfig
from rowpilot.sim.coverage import as_field_plan, rows_in_order
from rowpilot.sim.lockstep import LockstepSettings, run_lockstep

DEMO_ORIGIN = LocalFrame(39.9, 116.3, 50.0)


def _demo_field():
    from importlib import resources

    return load_boundary(str(resources.files("rowpilot.services.planner") / "fields" / "demo-field.geojson"),
                         origin=DEMO_ORIGIN)


def _drive(plan, kind: VehicleKind, speed_kmh: float):
    result = run_lockstep(as_field_plan(plan.path, kind),
                          LockstepSettings(kind=kind, speed_kmh=speed_kmh, seed=3, start_behind_m=1.5))
    rows = sorted({s.row for s in plan.path.segments if s.kind is SegmentKind.ROW})
    return result, rows


def test_tracked_drives_the_demo_field_whole():
    plan = plan_coverage(_demo_field(), VehicleSpec.default(VehicleKind.TRACKED))
    result, rows = _drive(plan, VehicleKind.TRACKED, 2.0)
    assert result.completed
    assert rows_in_order(result.decisions) == rows  # every pass and swath, in order, none skipped
    assert not result.trips
    swaths = [r for r in result.rows if r.row >= len(plan.headland_lines)]
    assert max(r.truth.max_abs_m for r in swaths) < 0.10


def test_wheeled_drives_a_field_whole():
    f = field_from_local(Polygon([(0, 0), (46, 0), (44, 34), (0, 36)]), DEMO_ORIGIN, "small")
    plan = plan_coverage(f, VehicleSpec(VehicleKind.WHEELED, 10.0, 4.5), PlannerParams(swath_heading_deg=0.0))
    result, rows = _drive(plan, VehicleKind.WHEELED, 8.0)
    assert result.completed
    assert rows_in_order(result.decisions) == rows
    assert not result.trips
    swaths = [r for r in result.rows if r.row >= len(plan.headland_lines)]
    assert max(r.truth.max_abs_m for r in swaths) < 0.15


@pytest.mark.parametrize("kind", [VehicleKind.WHEELED, VehicleKind.TRACKED])
def test_switching_never_jumps_to_the_neighbouring_swath(kind):
    plan = plan_coverage(field_from_local(SHAPES["pond"](), DEMO_ORIGIN, "pond"), VehicleSpec.default(kind))
    path, w = plan.path, plan.vehicle.working_width_m
    row_segments = [i for i, s in enumerate(path.segments) if s.kind is SegmentKind.ROW
                    and s.row >= len(plan.headland_lines)]
    for i in row_segments:
        seg = path.segments[i]
        for frac in (0.2, 0.5, 0.8):
            x, y = seg.point_at(seg.length_m * frac)
            a = seg.angle_at(seg.length_m * frac)
            for side in (1.0, -1.0):  # 0.6 w sideways: nearer the neighbouring swath than its own
                e, n = x - side * 0.6 * w * math.sin(a), y + side * 0.6 * w * math.cos(a)
                assert path.project(e, n, i, 1.0, 4).segment_index == i


def _fix(e: float, n: float, frame: LocalFrame) -> GnssFix:
    lat, lon, _ = frame.to_geodetic(e, n, 0.0)
    return GnssFix(stamp=0.0, lat_deg=lat, lon_deg=lon, alt_m=0.0, quality=int(GgaFixQuality.RTK_FIXED), sats=20,
                   hdop=0.6, east_m=e, north_m=n, up_m=0.0, speed_mps=0.5, course_deg=0.0)


def test_a_mission_starts_on_its_first_pass_not_where_the_pass_ends():
    """A closed headland pass ends where it began: a vehicle lined up behind the start must not
    be 'resumed' onto the pass's last segment (which it also stands on)."""
    plan = plan_coverage(_demo_field(), VehicleSpec.default(VehicleKind.TRACKED))
    path = plan.path
    first = path.segments[0]
    a = first.angle_at(0.0)
    e, n = first.start[0] - 1.0 * math.cos(a), first.start[1] - 1.0 * math.sin(a)
    heading = (90.0 - math.degrees(a)) % 360.0
    last_of_pass = max(i for i, s in enumerate(path.segments) if s.row == 0)
    assert path.acquire(e, n, heading) == last_of_pass  # what a plain resume would pick
    from rowpilot.services.runtime.config import default_vehicle_config

    cfg = default_vehicle_config("t", VehicleKind.TRACKED)
    nav = Navigator(NavigatorParams.from_config(cfg), make_controller("rowpilot", VehicleKind.TRACKED),
                    VehicleKind.TRACKED)
    node = NavigatorNode(nav, path, "m", AntennaConfig(forward_m=0.0, left_m=0.0, height_m=0.0))
    node.start(0.0)
    node.on_heading(GnssHeading(stamp=0.0, heading_deg=heading, quality=4), 0.0)
    node.on_fix(_fix(e, n, DEMO_ORIGIN), 0.0, 0.0)
    assert nav.segment_index == 0


def test_demo_scenario_with_the_default_field():
    from importlib import resources

    from rowpilot.demo.scenario import DemoScenario

    field = str(resources.files("rowpilot.services.planner") / "fields" / "demo-field.geojson")
    s = DemoScenario.default(VehicleKind.TRACKED, field=field)
    path = s.mission().path
    assert s.rows == len({seg.row for seg in path.segments if seg.row is not None}) >= 3
    assert s.mission().origin.origin_lat_deg == DEMO_ORIGIN.origin_lat_deg
    e, n, heading = s.start()
    first = path.segments[0]
    proj = path.project_on(0, e, n)
    assert proj.local_s_m == pytest.approx(-1.5, abs=1e-6) and proj.xte_m == pytest.approx(-0.1, abs=1e-6)
    assert abs(proj.heading_error_deg(heading)) < 1e-6
    assert 100.0 < path.length_m < 200.0  # a short demo: about four minutes at 2 km/h
    assert "demo-field.geojson" in s.summary and first.kind is SegmentKind.ROW


def test_demo_refuses_a_bad_field(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "bad.geojson"
    bad.write_text('{"type": "Polygon", "coordinates": [[[116.3, 39.9], [116.3001, 39.9], [116.3, 39.9]]]}')
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "demo", "--field", str(bad), "--out", str(tmp_path / "o"),
                           "--listen", f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "bad.geojson: geometry: a polygon needs at least 3 distinct points" in proc.stderr
