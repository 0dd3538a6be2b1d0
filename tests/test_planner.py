"""rowpilot plan: boundary readers, the coverage planner's invariants, the outputs and the command."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon, box

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.mission import load_mission
from rowpilot.services.navigator.paths import ArcSegment, SegmentKind
from rowpilot.services.planner.boundary import BoundaryError, field_from_local, load_boundary
from rowpilot.services.planner.coverage import (CoverageError, PlannerParams, VehicleSpec, _sample, _skip_order,
                                                baseline_params, plan_coverage)
from rowpilot.services.planner.export import plan_geojson, write_outputs
from rowpilot.services.planner.shapes import SHAPES
from rowpilot.services.planner.turns import TurnKind, dubins, swath_turn
from support.fields import ORIGIN, feature, geojson_polygon, isoxml, kml, write_geojson

WHEELED = VehicleSpec.default(VehicleKind.WHEELED)
TRACKED = VehicleSpec.default(VehicleKind.TRACKED)


def _field(poly, name="f"):
    return field_from_local(poly, ORIGIN, name)


def _check_plan(plan) -> None:
    """The invariants every plan keeps."""
    m = plan.metrics
    assert m["covered_fraction"] >= 0.99, m
    assert m["route_points_outside"] == 0, m
    assert m["turns_within_min_radius"], m
    pts = _sample(list(plan.path.segments), 0.25)
    assert shapely.contains_xy(plan.field.area.buffer(0.01), pts[:, 0], pts[:, 1]).all()
    for obstacle in plan.field.obstacles:
        for s in plan.swaths:
            assert not shapely.LineString([s.start, s.end]).intersects(obstacle)
    segs = plan.path.segments
    for a, b in zip(segs, segs[1:]):  # a continuous path: each segment starts where the last ended
        assert math.dist(a.end, b.start) < 0.02, (a, b)
    rows = [s.row for s in segs if s.kind is SegmentKind.ROW]
    assert rows == sorted(rows)  # numbered in driving order


# -- boundaries ------------------------------------------------------------------------------------


def test_geojson_polygon_with_hole_and_pole(tmp_path):
    poly = Polygon([(0, 0), (200, 0), (200, 120), (0, 120)], [Point(60, 60).buffer(15).exterior.coords])
    lat, lon, _ = ORIGIN.to_geodetic(150, 60, 0)
    file = write_geojson(tmp_path / "f.geojson", feature(geojson_polygon(poly), name="north"),
                         feature({"type": "Point", "coordinates": [lon, lat]}, role="pole", radius_m=1.5))
    f = load_boundary(file)
    assert len(f.obstacles) == 2
    assert f.area.area == pytest.approx(poly.area - math.pi * 1.5 ** 2, rel=2e-3)


def test_polygon_inside_another_is_an_obstacle(tmp_path):
    outer, pond = box(0, 0, 150, 100), Point(75, 50).buffer(10)
    file = write_geojson(tmp_path / "f.geojson", feature(geojson_polygon(outer)), feature(geojson_polygon(pond)))
    assert len(load_boundary(file).obstacles) == 1


def test_multipolygon_and_kml_and_isoxml_agree(tmp_path):
    poly = Polygon([(0, 0), (200, 0), (180, 120), (10, 110)], [Point(100, 60).buffer(12).exterior.coords])
    gj = write_geojson(tmp_path / "f.geojson", feature({"type": "MultiPolygon",
                                                       "coordinates": [geojson_polygon(poly)["coordinates"]]}))
    (tmp_path / "f.kml").write_text(kml([("field", poly)]))
    (tmp_path / "TASKDATA.XML").write_text(isoxml(poly, [Point(30, 30).buffer(1.0, quad_segs=4)]))
    a, b, c = load_boundary(gj), load_boundary(tmp_path / "f.kml"), load_boundary(tmp_path / "TASKDATA.XML")
    assert a.area.area == pytest.approx(b.area.area, rel=1e-6)
    assert len(c.obstacles) == 2 and c.name == "North field"
    assert c.area.area == pytest.approx(a.area.area - Point(0, 0).buffer(1.0, quad_segs=4).area, rel=1e-4)


def test_shapefile(tmp_path):
    shapefile = pytest.importorskip("shapefile")
    poly = box(0, 0, 120, 80)
    with shapefile.Writer(str(tmp_path / "field"), shapeType=shapefile.POLYGON) as w:
        w.field("role", "C")
        w.poly([list(reversed(geojson_polygon(poly)["coordinates"][0]))])
        w.record("field")
    assert load_boundary(tmp_path / "field.shp").area.area == pytest.approx(poly.area, rel=1e-4)


@pytest.mark.parametrize("content, where", [
    ('{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, "geometry": '
     '{"type": "Polygon", "coordinates": [[[5.2, 52.1], [5.203, 52.101], [5.203, 52.1], [5.2, 52.101], '
     '[5.2, 52.1]]]}}]}', "features[0].geometry: invalid polygon: Self-intersection"),
    ('{"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": '
     '[[[5.2, 52.1], ["x", 52.1]]]}}', "feature.geometry.coordinates[0][1]: expected [lon, lat]"),
    ('{"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": '
     '[[[5.2, 52.1], [5.201, 52.1], [5.2, 52.1]]]}}', "at least 3 distinct points"),
    ('{"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": '
     '[[[5.2, 95.0], [5.201, 95.0], [5.201, 95.1], [5.2, 95.0]]]}}', "latitude 95.0 outside"),
    ('{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[5.2, 52.1], [5.3, 52.1]]}}',
     "no polygon"),
    ('{"type": ', "not valid JSON"),
])
def test_bad_geojson_names_the_file_and_feature(tmp_path, content, where):
    file = tmp_path / "bad.geojson"
    file.write_text(content)
    with pytest.raises(BoundaryError) as err:
        load_boundary(file)
    assert str(file) in str(err.value) and where in str(err.value)


def test_bad_kml_isoxml_and_suffix(tmp_path):
    (tmp_path / "a.kml").write_text("<kml><Document><Placemark><Polygon><outerBoundaryIs><LinearRing>"
                                    "<coordinates>5.2,52.1 x,y</coordinates></LinearRing></outerBoundaryIs>"
                                    "</Polygon></Placemark></Document></kml>")
    with pytest.raises(BoundaryError, match=r"a\.kml: Placemark\[0\]\.Polygon\[0\]\.outerBoundaryIs: coordinate 1"):
        load_boundary(tmp_path / "a.kml")
    (tmp_path / "t.xml").write_text("<ISO11783_TaskData></ISO11783_TaskData>")
    with pytest.raises(BoundaryError, match="no PFD"):
        load_boundary(tmp_path / "t.xml")
    (tmp_path / "f.dxf").write_text("")
    with pytest.raises(BoundaryError, match="unknown boundary type"):
        load_boundary(tmp_path / "f.dxf")
    with pytest.raises(BoundaryError, match="cannot read"):
        load_boundary(tmp_path / "missing.geojson")


# -- turns -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind, lateral, radius", [(TurnKind.U_TURN, 12.0, 4.5), (TurnKind.OMEGA, 6.0, 4.5),
                                                   (TurnKind.OMEGA, -6.0, 4.5), (TurnKind.PIVOT, 5.0, 0.5)])
def test_turns_land_on_the_next_swath(kind, lateral, radius):
    segs = swath_turn((0.0, 100.0), math.pi / 2, (lateral, 96.0), kind, radius)
    assert math.dist(segs[-1].end, (lateral, 96.0)) < 1e-6
    assert abs(math.remainder(segs[-1].angle_at(segs[-1].length_m) + math.pi / 2, 2 * math.pi)) < 1e-6
    assert all(s.radius_m >= radius - 1e-9 for s in segs if isinstance(s, ArcSegment))


@settings(max_examples=60, deadline=None)
@given(st.tuples(*[st.floats(-30, 30)] * 2, st.floats(-4, 4)), st.tuples(*[st.floats(-30, 30)] * 2, st.floats(-4, 4)))
def test_dubins_reaches_the_goal(start, goal):
    segs = dubins(start, goal, 4.5)
    end = segs[-1].end if segs else start[:2]  # nothing to drive between equal poses
    assert math.dist(end, goal[:2]) < 1e-2
    assert all(s.radius_m == 4.5 for s in segs if isinstance(s, ArcSegment))


def test_skip_order_visits_every_swath_once():
    for n in range(1, 12):
        for s in range(2, 5):
            assert sorted(_skip_order(n, s)) == list(range(n))


# -- plans -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", ["rectangle", "l-shape", "pond", "power-poles", "irregular"])
@pytest.mark.parametrize("vehicle", [WHEELED, TRACKED], ids=["wheeled", "tracked"])
def test_plans_keep_their_invariants(shape, vehicle):
    plan = plan_coverage(_field(SHAPES[shape](), shape), vehicle)
    _check_plan(plan)


def test_skips_replace_omegas_when_the_width_is_below_twice_the_radius():
    f = _field(SHAPES["rectangle"]())
    narrow = plan_coverage(f, WHEELED)  # 6 m < 9 m
    assert narrow.pattern.startswith("skip") and narrow.metrics["turns_by_kind"]["u-turn"] > 10
    plain = plan_coverage(f, WHEELED, PlannerParams(pattern="serpentine"))
    assert plain.metrics["turns_by_kind"] == {"omega": plain.metrics["turns"]}
    assert narrow.metrics["non_working_length_m"] < 0.85 * plain.metrics["non_working_length_m"]
    wide = plan_coverage(f, VehicleSpec(VehicleKind.WHEELED, 10.0, 4.5), PlannerParams(swath_heading_deg=90.0))
    assert wide.pattern == "serpentine" and set(wide.metrics["turns_by_kind"]) == {"u-turn"}


def test_ab_heading_and_headland_passes():
    f = _field(box(0, 0, 300, 200))
    plan = plan_coverage(f, WHEELED, PlannerParams(swath_heading_deg=30.0, headland_passes=3))
    assert plan.headland_passes == 3 and len(plan.headland_lines) == 3
    for s in plan.swaths:
        heading = math.degrees(math.atan2(s.end[0] - s.start[0], s.end[1] - s.start[1])) % 180.0
        assert heading == pytest.approx(30.0, abs=1e-6)
    _check_plan(plan)


@pytest.mark.parametrize("vehicle", [WHEELED, TRACKED], ids=["wheeled", "tracked"])
def test_searched_angle_never_loses_to_the_longest_edge(vehicle):
    # The longest edge is a candidate, so the search can only do better.
    for poly in (Polygon([(0, 0), (300, 0), (520, 380), (420, 380)]), SHAPES["l-shape"]()):
        f = _field(poly)
        best = plan_coverage(f, vehicle, PlannerParams(pattern="serpentine"))
        base = plan_coverage(f, vehicle, baseline_params(PlannerParams()))
        assert best.metrics["non_working_length_m"] <= base.metrics["non_working_length_m"]


def test_headland_last_and_no_room(tmp_path):
    f = _field(SHAPES["rectangle"]())
    plan = plan_coverage(f, TRACKED, PlannerParams(headland_order="last"))
    assert plan.path.segments[0].kind is SegmentKind.ROW and plan.swaths[0].strip is not None
    _check_plan(plan)
    with pytest.raises(CoverageError, match="too small"):
        plan_coverage(_field(box(0, 0, 20, 20)), WHEELED)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(w=st.floats(120, 260), h=st.floats(80, 200), skew=st.floats(-60, 60), hole=st.booleans(),
       hx=st.floats(0.3, 0.7), hy=st.floats(0.3, 0.7), kind=st.sampled_from([WHEELED, TRACKED]))
def test_random_quadrilaterals_with_a_pond(w, h, skew, hole, hx, hy, kind):
    outer = Polygon([(0, 0), (w, 0), (w + skew, h), (skew * 0.3, h)])
    if hole:
        pond = Point(w * hx + skew * hy * 0.5, h * hy).buffer(min(w, h) * 0.08)
        if outer.buffer(-30).contains(pond):
            outer = outer.difference(pond)
    _check_plan(plan_coverage(_field(outer), kind, PlannerParams(angle_step_deg=15.0, candidates=2)))


# -- outputs and the command -----------------------------------------------------------------------


def test_outputs_round_trip(tmp_path):
    plan = plan_coverage(_field(SHAPES["pond"](), "pond"), WHEELED)
    files = write_outputs(plan, tmp_path / "out", "pond-1")
    mission = load_mission(files["mission"])
    assert len(mission.path.segments) == len(plan.path.segments)
    assert mission.path.length_m == pytest.approx(plan.path.length_m, rel=1e-9)
    assert mission.origin.origin_lat_deg == ORIGIN.origin_lat_deg
    doc = json.loads(open(files["geojson"]).read())
    roles = {f["properties"]["role"] for f in doc["features"]}
    assert {"field", "headland-pass", "swath", "route"} <= roles
    lon, lat = doc["features"][0]["geometry"]["coordinates"][0][0]
    assert abs(lat - 52.1) < 0.01 and abs(lon - 5.2) < 0.01
    assert json.loads(open(files["metrics"]).read())["swaths"] == len(plan.swaths)
    assert open(files["png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert plan_geojson(plan)["properties"]["covered_fraction"] >= 0.99


def test_command_plans_and_refuses_bad_input(tmp_path):
    file = write_geojson(tmp_path / "f.geojson", feature(geojson_polygon(SHAPES["trapezoid"]())))
    out = tmp_path / "plan"
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "plan", str(file), "--vehicle-kind", "tracked",
                           "--out", str(out), "--no-png"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["metrics"]["covered_fraction"] >= 0.99
    assert (out / "mission.json").exists() and not (out / "preview.png").exists()
    bad = tmp_path / "bowtie.geojson"
    bad.write_text(json.dumps({"type": "Polygon", "coordinates": [[[5.2, 52.1], [5.203, 52.101], [5.203, 52.1],
                                                                    [5.2, 52.101], [5.2, 52.1]]]}))
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "plan", str(bad), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "bowtie.geojson: geometry: invalid polygon" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_curved_pieces_are_sampled_inside():
    # _sample covers arcs: a U-turn's apex is among the samples.
    segs = swath_turn((0.0, 0.0), math.pi / 2, (12.0, 0.0), TurnKind.U_TURN, 4.5)
    pts = _sample(segs, 0.25)
    assert np.max(pts[:, 1]) == pytest.approx(4.5, abs=0.01)


# -- the benchmark and the shipped fields ----------------------------------------------------------


def test_shipped_fields_plan():
    from importlib import resources

    folder = resources.files("rowpilot.services.planner") / "fields"
    for name in ("nl-field-188.geojson", "demo-field.geojson"):
        f = load_boundary(str(folder / name))
        for vehicle in (WHEELED, TRACKED):
            if name == "demo-field.geojson" and vehicle is WHEELED:
                continue  # the demo field is sized for the tracked sprayer
            _check_plan(plan_coverage(f, vehicle))
    assert "BSD 3-Clause" in (folder / "README.md").read_text()


async def test_bench_plan_subset():
    import argparse

    from rowpilot.bench import plan as bench

    doc = await bench.run(argparse.Namespace(shape=["pond", "real-nl-field-188"], vehicle_kind=None, no_100ha=True))
    assert {(r["shape"], r["vehicle"]) for r in doc["runs"]} == {
        ("pond", "wheeled"), ("pond", "tracked"), ("real-nl-field-188", "wheeled"), ("real-nl-field-188", "tracked")}
    assert doc["min_covered_fraction"] >= 0.99 and doc["route_points_outside"] == 0
    for r in doc["runs"]:
        assert r["non_working_length_m"] <= r["baseline"]["non_working_length_m"]
        assert r["headland_passes"] >= 1
