"""Paths: angle conventions, projection (xte sign), segment switching, loaders."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.paths import (
    ArcSegment,
    CsvColumns,
    Path,
    PathError,
    Segment,
    SegmentKind,
    ab_line,
    ab_line_from_heading,
    heading_to_math_rad,
    load_csv_path,
    load_geojson_path,
    load_path,
    math_rad_to_heading_deg,
    polyline_path,
    wrap_deg,
)
from rowpilot.services.navigator.plans import PlanParams, Side, plan_field
from rowpilot.services.runtime.errors import ServiceError

coord = st.floats(-1000.0, 1000.0)
heading = st.floats(0.0, 359.999)


# -- angles -------------------------------------------------------------------------


def test_heading_conversion_compass_to_math():
    assert heading_to_math_rad(0.0) == pytest.approx(math.pi / 2)  # north = +y
    assert heading_to_math_rad(90.0) == pytest.approx(0.0)  # east = +x
    assert heading_to_math_rad(180.0) == pytest.approx(-math.pi / 2)
    assert math_rad_to_heading_deg(math.pi) == pytest.approx(270.0)  # west
    assert 0.0 <= math_rad_to_heading_deg(math.pi / 2 + 1e-16) < 360.0  # never 360.0


@given(heading)
def test_heading_round_trip(h):
    back = math_rad_to_heading_deg(heading_to_math_rad(h))
    assert abs(wrap_deg(back - h)) < 1e-9 and 0.0 <= back < 360.0


def test_wrap_deg_range():
    assert wrap_deg(190.0) == pytest.approx(-170.0)
    assert wrap_deg(-180.0) == 180.0
    assert wrap_deg(720.0 + 5.0) == pytest.approx(5.0)


# -- projection on lines --------------------------------------------------------------


def test_xte_sign_northbound_line():
    path = ab_line((0.0, 0.0), (0.0, 10.0))
    west = path.project(-1.0, 4.0)  # heading north, west is on the left
    east = path.project(2.0, 4.0)
    assert west.xte_m == pytest.approx(1.0)
    assert east.xte_m == pytest.approx(-2.0)
    assert west.local_s_m == pytest.approx(4.0)
    assert (west.east_m, west.north_m) == pytest.approx((0.0, 4.0))
    assert west.path_heading_deg == pytest.approx(0.0)
    assert west.distance_to_segment_end_m == pytest.approx(6.0)
    assert west.progress == pytest.approx(0.4)


def test_xte_sign_eastbound_and_southbound():
    east_line = ab_line((0.0, 0.0), (10.0, 0.0))
    assert east_line.project(3.0, 0.5).xte_m == pytest.approx(0.5)  # north of an eastbound line: left
    south_line = ab_line((0.0, 10.0), (0.0, 0.0))
    assert south_line.project(1.0, 5.0).xte_m == pytest.approx(1.0)  # east of a southbound line: left
    assert south_line.project(1.0, 5.0).path_heading_deg == pytest.approx(180.0)


@given(coord, coord, heading, st.floats(1.0, 500.0), st.floats(0.0, 1.0), st.floats(-50.0, 50.0))
def test_line_projection_recovers_offset(ax, ay, h, length, frac, offset):
    seg_path = ab_line_from_heading((ax, ay), h, length)
    theta = heading_to_math_rad(h)
    s = frac * length
    # Point s along, offset to the left normal (-sin, cos).
    px = ax + s * math.cos(theta) - offset * math.sin(theta)
    py = ay + s * math.sin(theta) + offset * math.cos(theta)
    proj = seg_path.project_on(0, px, py)
    assert proj.xte_m == pytest.approx(offset, abs=1e-6)
    assert proj.local_s_m == pytest.approx(s, abs=1e-6)
    assert proj.heading_error_deg(h) == pytest.approx(0.0, abs=1e-9)


def test_heading_error_positive_when_pointing_left():
    path = ab_line((0.0, 0.0), (0.0, 10.0))
    proj = path.project(0.0, 1.0)
    assert proj.heading_error_deg(350.0) == pytest.approx(10.0)  # 10 deg left of north
    assert proj.heading_error_deg(15.0) == pytest.approx(-15.0)


def test_xte_beyond_ends_uses_the_ab_line():
    path = ab_line((0.0, 0.0), (0.0, 10.0))
    before, after = path.project_on(0, -0.5, -3.0), path.project_on(0, 0.25, 14.0)
    assert before.local_s_m == pytest.approx(-3.0) and before.xte_m == pytest.approx(0.5)
    assert after.past_end and after.xte_m == pytest.approx(-0.25)
    assert (after.east_m, after.north_m) == pytest.approx((0.0, 10.0))  # nearest point clamps


# -- arcs ---------------------------------------------------------------------------------


def test_left_arc_projection():
    # Heading north at the origin, left turn of radius 2: centre (-2, 0).
    arc = ArcSegment.from_start(0.0, 0.0, 0.0, 2.0, 180.0)
    assert (arc.centre_east_m, arc.centre_north_m) == pytest.approx((-2.0, 0.0))
    assert arc.end == pytest.approx((-4.0, 0.0))
    assert arc.curvature_1pm == pytest.approx(0.5)
    s, xte = arc.local_projection(-2.0, 1.5)  # above the centre, inside the turn
    assert s == pytest.approx(math.pi)  # a quarter turn: r * pi / 2
    assert xte == pytest.approx(0.5)  # inside a left turn is left
    s, xte = arc.local_projection(-2.0, 2.5)
    assert xte == pytest.approx(-0.5)


def test_right_arc_projection_and_heading():
    arc = ArcSegment.from_start(0.0, 0.0, 0.0, 2.0, -90.0)  # north, turning right to east
    assert arc.end == pytest.approx((2.0, 2.0))
    assert arc.curvature_1pm == pytest.approx(-0.5)
    path = Path((arc,))
    mid = path.project(2.0 - math.sqrt(2.0), math.sqrt(2.0))  # on the arc, half way
    assert mid.xte_m == pytest.approx(0.0, abs=1e-12)
    assert mid.path_heading_deg == pytest.approx(45.0)
    outside = path.project(2.0, 2.5)  # beyond the end point's radius: outside a right turn = left
    assert outside.xte_m == pytest.approx(0.5)


def test_arc_outside_extent_uses_tangent_lines():
    arc = ArcSegment.from_start(0.0, 0.0, 0.0, 2.0, 180.0)
    s, xte = arc.local_projection(0.5, -1.0)  # behind the start, right of the start tangent
    assert (s, xte) == pytest.approx((-1.0, -0.5))
    s, xte = arc.local_projection(-4.5, -1.0)  # past the end (heading south), to its right
    assert (s, xte) == pytest.approx((2.0 * math.pi + 1.0, -0.5))


def test_degenerate_segments_are_refused():
    with pytest.raises(PathError):
        Segment(1.0, 1.0, 1.0, 1.0)
    with pytest.raises(PathError):
        ArcSegment.from_start(0.0, 0.0, 0.0, -1.0, 90.0)
    with pytest.raises(PathError):
        Path(())
    with pytest.raises(PathError):
        ab_line((0.0, 0.0), (0.0, 0.0))
    assert issubclass(PathError, ServiceError)


def test_point_and_heading_along_path():
    path = polyline_path([(0.0, 0.0), (0.0, 10.0), (10.0, 10.0)])
    assert path.length_m == pytest.approx(20.0)
    assert path.point_at(15.0) == pytest.approx((5.0, 10.0))
    assert path.heading_at(15.0) == pytest.approx(90.0)
    assert path.point_at(25.0) == pytest.approx((15.0, 10.0))  # extrapolated along the last segment
    assert path.point_at(-2.0) == pytest.approx((0.0, -2.0))
    assert path.curvature_at(5.0) == 0.0


def test_ab_line_from_heading_and_extension():
    path = ab_line_from_heading((1.0, 2.0), 90.0, 10.0)
    assert path.segments[0].end == pytest.approx((11.0, 2.0))
    ext = ab_line((0.0, 0.0), (0.0, 10.0), extend_m=5.0)
    assert ext.segments[0].start == pytest.approx((0.0, -5.0))
    assert ext.length_m == pytest.approx(20.0)


# -- segment switching --------------------------------------------------------------------


def _corner_path() -> Path:
    return polyline_path([(0.0, 0.0), (0.0, 10.0), (10.0, 10.0)])


def test_switch_when_passing_the_end():
    path = _corner_path()
    assert path.project(0.0, 9.5, 0, switch_window_m=0.0).segment_index == 0
    proj = path.project(0.2, 10.01, 0, switch_window_m=0.0)
    assert proj.segment_index == 1 and proj.kind is SegmentKind.ROW


def test_switch_early_when_cutting_a_corner():
    path = _corner_path()
    # 0.5 m before the corner but 0.7 m to the right (towards the next segment):
    # nearer the next line (0.5 m) than the current one (0.7 m).
    assert path.project(0.7, 9.5, 0, switch_window_m=1.0).segment_index == 1
    assert path.project(0.7, 9.5, 0, switch_window_m=0.2).segment_index == 0  # outside the window


def test_never_switches_backwards():
    path = _corner_path()
    proj = path.project(0.0, 5.0, 1)  # a point on segment 0 while segment 1 is current
    assert proj.segment_index == 1
    assert proj.xte_m == pytest.approx(-5.0)  # measured from segment 1, not segment 0


def test_short_segments_are_passed_in_one_update():
    path = polyline_path([(0.0, 0.0), (0.0, 1.0), (0.0, 1.2), (0.0, 1.4), (0.0, 10.0)])
    assert path.project(0.0, 2.0, 0).segment_index == 3
    assert path.project(0.0, 2.0, 0, max_advance=1).segment_index == 1


def _serpentine(rows: int = 4) -> Path:
    params = PlanParams(0.0, 0.0, 0.0, 70.0, 5.0, rows, Side.RIGHT, VehicleKind.TRACKED, headland_offset_m=2.0)
    return plan_field(params).path


@given(st.floats(-2.9, 2.9), st.floats(1.0, 69.0))
@settings(max_examples=60)
def test_no_jump_to_the_adjacent_row(offset, north):
    # Rows 5 m apart; a vehicle on row 0 but up to 2.9 m towards row 1 (closer to
    # row 1 than to row 0) stays on row 0.
    path = _serpentine()
    proj = path.project(-offset, north, 0)
    assert proj.segment_index == 0 and proj.row == 0
    assert proj.xte_m == pytest.approx(offset)


def test_driving_the_serpentine_never_skips_and_progress_is_monotonic():
    path = _serpentine(4)
    index, last_s, seen = 0, -1.0, [0]
    s = 0.0
    while s < path.length_m - 0.05:
        x, y = path.point_at(s)
        # A vehicle weaving +-0.4 m about the rows (three waves per row, none
        # at the row ends) and exactly on the headland links.
        i = path.index_at(s)
        local, length = s - path.segment_start_m(i), path.segments[i].length_m
        a = heading_to_math_rad(path.heading_at(s))
        wobble = 0.4 * math.sin(6.0 * math.pi * local / length) if path.segments[i].kind is SegmentKind.ROW else 0.0
        proj = path.project(x - wobble * math.sin(a), y + wobble * math.cos(a), index)
        assert proj.segment_index - index in (0, 1)
        if proj.segment_index != index:
            seen.append(proj.segment_index)
        index = proj.segment_index
        assert proj.s_m >= last_s - 1e-6
        last_s = proj.s_m
        s += 0.25
    assert seen == list(range(len(path.segments)))


def test_acquire_picks_the_row_matching_position_and_heading():
    path = _serpentine(3)
    # On row 1 (x = 5, driven southwards), heading south.
    assert path.segments[path.acquire(5.3, 30.0, 180.0)].row == 1
    # Same place heading north: rows 0 and 2 run north but are over 2 m away.
    assert path.acquire(5.3, 30.0, 0.0, max_xte_m=2.0) is None
    assert path.segments[path.acquire(5.3, 30.0, 0.0, max_xte_m=5.0)].row == 2


# -- loaders -------------------------------------------------------------------------------


FRAME = LocalFrame(40.0, 116.0, 50.0)


def test_csv_local_with_header_and_kinds(tmp_path):
    f = tmp_path / "path.csv"
    f.write_text("# recorded by hand\neast,north,kind,row\n0,0,row,3\n0,10,headland,\n5,10,row,4\n5,0,row,4\n")
    path = load_csv_path(f)
    assert [s.kind for s in path.segments] == [SegmentKind.ROW, SegmentKind.HEADLAND, SegmentKind.ROW]
    assert [s.row for s in path.segments] == [3, None, 4]
    assert path.segments[2].end == (5.0, 0.0)


def test_csv_headerless_defaults_to_local_and_drops_duplicates(tmp_path):
    f = tmp_path / "ab.csv"
    f.write_text("0;0\n0;0\n0;20\n")
    path = load_csv_path(f)
    assert len(path.segments) == 1 and path.length_m == pytest.approx(20.0)
    assert path.segments[0].row == 0


def test_csv_lat_lon_needs_and_uses_the_frame(tmp_path):
    lat2, lon2 = 40.0 + 0.0009, 116.0 + 0.0012  # about 100 m north, 102 m east
    f = tmp_path / "ll.csv"
    f.write_text(f"latitude,longitude\n40.0,116.0\n{lat2},{lon2}\n")
    path = load_csv_path(f, FRAME)
    e, n, _u = FRAME.to_enu(lat2, lon2, 50.0)
    assert path.segments[0].start == pytest.approx((0.0, 0.0), abs=1e-6)
    assert path.segments[0].end == pytest.approx((e, n), abs=1e-6)
    assert 95.0 < n < 105.0 and 95.0 < e < 110.0
    with pytest.raises(PathError, match="line 2.*origin"):
        load_csv_path(f)
    g = tmp_path / "ll_noheader.csv"
    g.write_text(f"40.0,116.0\n{lat2},{lon2}\n")
    assert load_csv_path(g, FRAME, CsvColumns.LAT_LON).segments[0].end == pytest.approx((e, n), abs=1e-6)


def test_csv_bad_line_is_named(tmp_path):
    f = tmp_path / "bad.csv"
    f.write_text("east,north\n0,0\n\n0,abc\n")
    with pytest.raises(PathError, match=r"bad\.csv: line 4: not a number"):
        load_csv_path(f)
    f.write_text("east,north\n0,0\n1\n")
    with pytest.raises(PathError, match="line 3: expected at least 2 fields"):
        load_csv_path(f)
    f.write_text("east,north,kind\n0,0,ditch\n0,1,row\n")
    with pytest.raises(PathError, match="line 2: kind 'ditch'"):
        load_csv_path(f)
    f.write_text("name,time\nx,1\n")
    with pytest.raises(PathError, match="line 1: header"):
        load_csv_path(f)
    f.write_text("# nothing\n\n")
    with pytest.raises(PathError, match="no waypoints"):
        load_csv_path(f)
    f.write_text("east,north\n1,1\n1,1\n")
    with pytest.raises(PathError, match="two distinct points"):
        load_csv_path(f)
    with pytest.raises(PathError, match="cannot read"):
        load_csv_path(tmp_path / "missing.csv")


def _ll(e: float, n: float) -> list[float]:
    lat, lon, _alt = FRAME.to_geodetic(e, n, 0.0)
    return [lon, lat]  # GeoJSON order


def test_geojson_linestring_feature_lon_lat_order(tmp_path):
    f = tmp_path / "row.geojson"
    doc = {"type": "Feature", "properties": {"row": 7},
           "geometry": {"type": "LineString", "coordinates": [_ll(0, 0), _ll(30, 0)]}}
    f.write_text(json.dumps(doc))
    path = load_path(f, FRAME)
    seg = path.segments[0]
    assert seg.end == pytest.approx((30.0, 0.0), abs=1e-6)  # east, not north: [lon, lat] read right
    assert seg.row == 7 and seg.kind is SegmentKind.ROW


def test_geojson_multilinestring_rows_joined_by_headland(tmp_path):
    f = tmp_path / "rows.geojson"
    rows = [[_ll(0, 0), _ll(0, 20)], [_ll(5, 20), _ll(5, 0)]]
    doc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": {"type": "MultiLineString", "coordinates": rows}}]}
    f.write_text(json.dumps(doc))
    path = load_geojson_path(f, FRAME)
    assert [s.kind for s in path.segments] == [SegmentKind.ROW, SegmentKind.HEADLAND, SegmentKind.ROW]
    assert [s.row for s in path.segments] == [0, None, 1]
    assert path.segments[1].start == pytest.approx((0.0, 20.0), abs=1e-6)
    assert path.segments[1].end == pytest.approx((5.0, 20.0), abs=1e-6)


def test_geojson_errors_name_feature_and_coordinate(tmp_path):
    f = tmp_path / "bad.geojson"
    good = {"type": "Feature", "properties": {}, "geometry": {"type": "LineString",
                                                                "coordinates": [_ll(0, 0), _ll(0, 9)]}}
    bad = {"type": "Feature", "properties": {}, "geometry": {"type": "LineString",
                                                               "coordinates": [_ll(0, 0), _ll(0, 9), ["x", 1]]}}
    f.write_text(json.dumps({"type": "FeatureCollection", "features": [good, bad]}))
    with pytest.raises(PathError, match=r"features\[1\]\.geometry\.coordinates\[2\]"):
        load_geojson_path(f, FRAME)
    point = {"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": _ll(0, 0)}}
    f.write_text(json.dumps({"type": "FeatureCollection", "features": [good, point]}))
    with pytest.raises(PathError, match=r"features\[1\].*'Point' is not LineString"):
        load_geojson_path(f, FRAME)
    f.write_text('{"type": "FeatureCollection",\n "features": [}')
    with pytest.raises(PathError, match="not valid JSON.*line 2"):
        load_geojson_path(f, FRAME)
    f.write_text(json.dumps({"type": "LineString", "coordinates": [[200.0, 40.0], [116.0, 40.0]]}))
    with pytest.raises(PathError, match=r"coordinates\[0\]: longitude"):
        load_geojson_path(f, FRAME)


def test_load_path_dispatch(tmp_path):
    with pytest.raises(PathError, match="unknown path file type"):
        load_path(tmp_path / "x.kml")
    with pytest.raises(PathError, match="origin is needed"):
        load_path(tmp_path / "x.geojson")
