"""Field plans (pivot, U-turn, omega), mission files, NavPlan export, lever arm."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import NavPlan, VehicleKind, decode, encode
from rowpilot.services.navigator.core import control_point_from_antenna
from rowpilot.services.navigator.mission import (
    Mission,
    MissionError,
    load_mission,
    mission_from_json,
    mission_from_plan,
    mission_to_json,
    save_mission,
)
from rowpilot.protocol.angles import heading_to_math_rad, wrap_deg
from rowpilot.services.navigator.paths import ArcSegment, Segment, SegmentKind
from rowpilot.services.navigator.plans import (
    PlanError,
    PlanParams,
    Side,
    TurnShape,
    omega_beta_rad,
    plan_field,
    to_nav_plan,
    turn_depth_m,
)
from rowpilot.services.runtime.config import AntennaConfig

TRACKED, WHEELED = VehicleKind.TRACKED, VehicleKind.WHEELED


def _params(kind=WHEELED, spacing=5.0, rows=3, side=Side.RIGHT, **extra) -> PlanParams:
    # First row from (0, 0) north to (0, 70), the orchard paper's row length.
    return PlanParams(0.0, 0.0, 0.0, 70.0, spacing, rows, side, kind, **extra)


def _headings(seg) -> tuple[float, float]:
    """Compass heading at the start and at the end of a segment."""
    if isinstance(seg, Segment):
        return seg.heading_deg, seg.heading_deg
    start = seg.start_heading_deg
    return start, (start - seg.turn_deg) % 360.0  # a left turn lowers the compass heading


def _check_continuous(path, tangent: bool) -> None:
    for a, b in zip(path.segments, path.segments[1:]):
        assert math.dist(a.end, b.start) < 1e-9
        if tangent:
            assert abs(wrap_deg(_headings(a)[1] - _headings(b)[0])) < 1e-6


def _rows(path):
    return [s for s in path.segments if s.kind is SegmentKind.ROW]


# -- tracked pivot plan ------------------------------------------------------------------


def test_tracked_pivot_plan_shape():
    plan = plan_field(_params(TRACKED, rows=3, headland_offset_m=2.0))
    assert plan.turn_shape is TurnShape.PIVOT
    path = plan.path
    rows = _rows(path)
    assert [r.row for r in rows] == [0, 1, 2]
    assert [r.heading_deg for r in rows] == pytest.approx([0.0, 180.0, 0.0], abs=1e-9)  # alternating
    assert [r.start[0] for r in rows] == pytest.approx([0.0, 5.0, 10.0])  # rows to the right (east)
    # Row 0 -> lead-out 2 m -> link 5 m east -> lead-in 2 m -> row 1.
    kinds = [s.kind for s in path.segments[:5]]
    assert kinds == [SegmentKind.ROW] + [SegmentKind.HEADLAND] * 3 + [SegmentKind.ROW]
    lead_out, link, lead_in = path.segments[1:4]
    assert lead_out.length_m == pytest.approx(2.0) and lead_out.heading_deg == pytest.approx(0.0)
    assert link.length_m == pytest.approx(5.0) and link.heading_deg == pytest.approx(90.0)
    assert link.start == pytest.approx((0.0, 72.0))  # at the headland offset beyond the row end
    assert lead_in.heading_deg == pytest.approx(180.0)
    # The two corners are 90 deg pivots (right, right).
    assert wrap_deg(link.heading_deg - lead_out.heading_deg) == pytest.approx(90.0)
    assert wrap_deg(lead_in.heading_deg - link.heading_deg) == pytest.approx(90.0)
    # The second turn, at the south end, is at -2 m and turns left twice.
    south_link = path.segments[6]
    assert south_link.start == pytest.approx((5.0, -2.0)) and south_link.heading_deg == pytest.approx(90.0)
    _check_continuous(path, tangent=False)
    assert plan.turn_depth_m == pytest.approx(2.0)


def test_tracked_plan_without_offset_links_row_ends_directly():
    path = plan_field(_params(TRACKED, rows=2, headland_offset_m=0.0)).path
    assert [s.kind for s in path.segments] == [SegmentKind.ROW, SegmentKind.HEADLAND, SegmentKind.ROW]
    assert path.segments[1].start == pytest.approx((0.0, 70.0))


def test_side_left_puts_rows_west():
    path = plan_field(_params(TRACKED, rows=3, side=Side.LEFT)).path
    assert [r.start[0] for r in _rows(path)] == pytest.approx([0.0, -5.0, -10.0])


# -- wheeled -------------------------------------------------------------------------------


def test_u_turn_flat_bottom_when_spacing_exceeds_twice_the_radius():
    plan = plan_field(_params(WHEELED, spacing=12.0, min_turn_radius_m=4.5, headland_width_m=6.0))
    assert plan.turn_shape is TurnShape.U_TURN
    turn = plan.path.segments[1:4]
    assert [type(s) for s in turn] == [ArcSegment, Segment, ArcSegment]
    assert [s.turn_deg for s in (turn[0], turn[2])] == pytest.approx([-90.0, -90.0])  # right, right
    assert turn[1].length_m == pytest.approx(12.0 - 9.0)  # w - 2 r along the headland
    assert turn[1].kind is SegmentKind.HEADLAND and turn[0].kind is SegmentKind.TURN
    assert turn[1].start[1] == pytest.approx(70.0 + 4.5)  # depth r
    _check_continuous(plan.path, tangent=True)
    # The second turn (south end, heading south, next row east) turns left.
    assert plan.path.segments[5].turn_deg == pytest.approx(90.0)


def test_semicircle_when_spacing_is_twice_the_radius():
    plan = plan_field(_params(WHEELED, spacing=9.0, min_turn_radius_m=4.5, headland_width_m=5.0))
    turn = [s for s in plan.path.segments[1:] if s.kind is not SegmentKind.ROW][:2]
    assert [type(s) for s in turn] == [ArcSegment, ArcSegment]  # no straight piece
    assert sum(s.turn_deg for s in turn) == pytest.approx(-180.0)
    _check_continuous(plan.path, tangent=True)


def test_omega_turn_geometry():
    r, w = 4.5, 5.0
    plan = plan_field(_params(WHEELED, spacing=w, min_turn_radius_m=r, headland_width_m=12.0))
    assert plan.turn_shape is TurnShape.OMEGA
    arcs = plan.path.segments[1:4]
    beta = math.degrees(omega_beta_rad(w, r))
    # cos(beta) = (w + 2 r) / (4 r) = 14 / 18 -> beta = 38.942 deg
    assert beta == pytest.approx(math.degrees(math.acos(14.0 / 18.0)))
    # Away (left) by beta, round (right) by 180 + 2 beta, away again: net -180 (a right U).
    assert [a.turn_deg for a in arcs] == pytest.approx([beta, -(180.0 + 2 * beta), beta])
    # Depth r + 2 r sin(beta) = 4.5 + 9 * 0.62854 = 10.157 m.
    assert plan.turn_depth_m == pytest.approx(4.5 + 9.0 * math.sin(math.radians(beta)))
    _check_continuous(plan.path, tangent=True)
    assert plan.path.segments[4].start == pytest.approx((5.0, 70.0))


@given(st.floats(1.0, 20.0), st.floats(1.0, 8.0))
@settings(max_examples=40)
def test_turns_stay_within_the_headland_and_land_on_the_next_row(spacing, radius):
    params = _params(WHEELED, spacing=spacing, rows=2, min_turn_radius_m=radius, headland_width_m=30.0)
    plan = plan_field(params)
    assert plan.turn_shape is (TurnShape.U_TURN if spacing >= 2 * radius else TurnShape.OMEGA)
    depth = turn_depth_m(params)
    turn = [s for s in plan.path.segments if s.kind is not SegmentKind.ROW]
    for seg in turn:
        for i in range(33):
            _e, n = seg.point_at(seg.length_m * i / 32)
            assert 70.0 - 1e-6 <= n <= 70.0 + depth + 1e-6
    _check_continuous(plan.path, tangent=True)
    assert sum(s.turn_deg for s in turn if isinstance(s, ArcSegment)) == pytest.approx(-180.0)


def test_turn_too_deep_for_the_headland_is_refused():
    with pytest.raises(PlanError, match="omega turn.*needs 10.16 m of headland, only 8.0"):
        plan_field(_params(WHEELED, spacing=5.0, min_turn_radius_m=4.5, headland_width_m=8.0))
    with pytest.raises(PlanError, match="u-turn"):
        plan_field(_params(WHEELED, spacing=10.0, min_turn_radius_m=4.5, headland_width_m=4.0))
    with pytest.raises(PlanError, match="pivot turn.*needs 9.00 m"):
        plan_field(_params(TRACKED, headland_offset_m=9.0, headland_width_m=8.0))
    # A single row needs no turn.
    assert len(plan_field(_params(WHEELED, rows=1, headland_width_m=1.0)).path.segments) == 1


@pytest.mark.parametrize(
    "change, message",
    [
        ({"row_spacing_m": 0.0}, "row_spacing_m"),
        ({"row_count": 0}, "row_count"),
        ({"b_north_m": 0.0}, "A and B"),
        ({"headland_offset_m": -1.0}, "headland_offset_m"),
        ({"min_turn_radius_m": -1.0}, "min_turn_radius_m"),
        ({"a_east_m": math.nan}, "a_east_m"),
    ],
)
def test_bad_plan_parameters(change, message):
    values = dict(a_east_m=0.0, a_north_m=0.0, b_east_m=0.0, b_north_m=70.0, row_spacing_m=5.0, row_count=3,
                  side=Side.RIGHT, vehicle_kind=TRACKED)
    values.update(change)
    with pytest.raises(PlanError, match=message):
        PlanParams(**values)


def test_diagonal_rows_keep_spacing():
    # First row heading 045; rows to the right are offset along (cos -45, sin -45).
    params = PlanParams(0.0, 0.0, 50.0, 50.0, 5.0, 3, Side.RIGHT, TRACKED)
    rows = _rows(plan_field(params).path)
    for k, row in enumerate(rows):
        proj = plan_field(params).path.project_on(0, *row.start)
        assert proj.xte_m == pytest.approx(-5.0 * k)


# -- NavPlan ---------------------------------------------------------------------------------


def test_to_nav_plan_samples_arcs_on_the_circle():
    plan = plan_field(_params(WHEELED, spacing=9.0, min_turn_radius_m=4.5, headland_width_m=5.0))
    msg = to_nav_plan(plan.path, "field-1", 12.5, 40.0, 116.0)
    assert isinstance(msg, NavPlan) and msg.mission_id == "field-1"
    assert len(msg.segments) == len(plan.path.segments)
    assert [s.kind for s in msg.segments][:2] == ["row", "turn"]
    assert msg.segments[0].row == 0 and msg.segments[1].row is None
    assert msg.segments[0].points == [(0.0, 0.0), (0.0, 70.0)]
    arc = plan.path.segments[1]
    for e, n in msg.segments[1].points:
        assert math.hypot(e - arc.centre_east_m, n - arc.centre_north_m) == pytest.approx(4.5)
    assert len(msg.segments[1].points) >= 19  # 90 deg every 5 deg
    assert decode(encode(msg), NavPlan) == msg


# -- mission files -----------------------------------------------------------------------------


def _mission() -> Mission:
    plan = plan_field(_params(WHEELED, spacing=5.0, min_turn_radius_m=4.5, headland_width_m=12.0))
    return mission_from_plan(plan, "cherry-3", LocalFrame(40.0, 116.0, 50.0))


def test_mission_round_trip(tmp_path):
    mission = _mission()
    f = tmp_path / "m.json"
    save_mission(mission, f)
    loaded = load_mission(f)
    assert loaded.mission_id == "cherry-3" and loaded.plan == mission.plan
    assert loaded.origin == mission.origin
    assert len(loaded.path.segments) == len(mission.path.segments)
    for a, b in zip(mission.path.segments, loaded.path.segments):
        assert type(a) is type(b) and a.kind == b.kind and a.row == b.row
        assert a.start == pytest.approx(b.start, abs=1e-9) and a.end == pytest.approx(b.end, abs=1e-9)
    doc = json.loads(f.read_text())
    assert doc["format"] == "rowpilot-mission" and doc["segments"][1]["type"] == "arc"
    assert loaded.nav_plan(1.0).origin_lat_deg == 40.0


def test_mission_from_plan_only_is_generated():
    text = json.dumps({"format": "rowpilot-mission", "version": 1, "mission_id": "gen",
                       "plan": {"a_east_m": 0, "a_north_m": 0, "b_east_m": 0, "b_north_m": 70,
                                "row_spacing_m": 5, "row_count": 2, "side": "right",
                                "vehicle_kind": "tracked"}})
    mission = mission_from_json(text)
    assert mission.origin is None
    assert [s.kind for s in mission.path.segments] == [SegmentKind.ROW] + [SegmentKind.HEADLAND] * 3 + [SegmentKind.ROW]


def test_mission_errors_name_file_and_field(tmp_path):
    doc = json.loads(mission_to_json(_mission()))
    bad = dict(doc, segments=list(doc["segments"]))
    bad["segments"][1] = dict(bad["segments"][1], radius_m=-1.0)
    with pytest.raises(MissionError, match=r"m\.json: segments\[1\]: arc radius"):
        mission_from_json(json.dumps(bad), "m.json")
    bad["segments"][1] = dict(bad["segments"][1], radius_m="big")
    with pytest.raises(MissionError, match=r"m\.json: .*\$\.segments\[1\]\.radius_m"):
        mission_from_json(json.dumps(bad), "m.json")
    with pytest.raises(MissionError, match="unknown field"):
        mission_from_json(json.dumps(dict(doc, colour="red")), "m.json")
    with pytest.raises(MissionError, match="version 2"):
        mission_from_json(json.dumps(dict(doc, version=2)), "m.json")
    with pytest.raises(MissionError, match="not valid JSON"):
        mission_from_json(b"{", "m.json")
    with pytest.raises(MissionError, match="segments or a plan"):
        mission_from_json(json.dumps({"mission_id": "x"}), "m.json")
    with pytest.raises(MissionError, match="cannot read"):
        load_mission(tmp_path / "none.json")
    plan_bad = dict(doc, segments=[], plan=dict(doc["plan"], headland_width_m=3.0))
    with pytest.raises(MissionError, match="needs 10.16 m of headland"):
        mission_from_json(json.dumps(plan_bad), "m.json")


# -- lever arm and terrain compensation ------------------------------------------------------------


def test_roll_shifts_the_antenna_sideways():
    # Heading north, 5 deg roll (right side down), antenna 1.5 m up: the antenna
    # is 1.5 sin(5 deg) = 0.13073 m right (east) of the control point.
    antenna = AntennaConfig(height_m=1.5)
    e, n = control_point_from_antenna(10.0, 20.0, 0.0, 5.0, 0.0, antenna)
    assert e == pytest.approx(10.0 - 1.5 * math.sin(math.radians(5.0)))
    assert e == pytest.approx(10.0 - 0.130734, abs=1e-6)
    assert n == pytest.approx(20.0)


def test_pitch_shifts_the_antenna_along_track():
    # Heading east, 3 deg nose up: antenna 1.5 sin(3 deg) = 0.07850 m behind (west).
    e, n = control_point_from_antenna(0.0, 0.0, 90.0, 0.0, 3.0, AntennaConfig(height_m=1.5))
    assert e == pytest.approx(0.078504, abs=1e-6)
    assert n == pytest.approx(0.0, abs=1e-12)


def test_lever_arm_forward_and_left():
    # Heading east; antenna 1 m ahead and 0.5 m left (north) of the control point.
    antenna = AntennaConfig(height_m=0.0, forward_m=1.0, left_m=0.5)
    assert control_point_from_antenna(5.0, 5.0, 90.0, 0.0, 0.0, antenna) == pytest.approx((4.0, 4.5))
    # Heading south: ahead is south, left is east.
    assert control_point_from_antenna(5.0, 5.0, 180.0, 0.0, 0.0, antenna) == pytest.approx((4.5, 6.0))


@given(st.floats(0.0, 359.9), st.floats(-15.0, 15.0), st.floats(-15.0, 15.0), st.floats(0.0, 3.0))
@settings(max_examples=50)
def test_terrain_offset_is_the_rotated_mast(heading, roll, pitch, height):
    # The horizontal offset has length h * sqrt(sin^2(roll) + cos^2(roll) sin^2(pitch)).
    e, n = control_point_from_antenna(0.0, 0.0, heading, roll, pitch, AntennaConfig(height_m=height))
    r, p = math.radians(roll), math.radians(pitch)
    expected = height * math.sqrt(math.sin(r) ** 2 + (math.cos(r) * math.sin(p)) ** 2)
    assert math.hypot(e, n) == pytest.approx(expected, abs=1e-9)
    # Lateral part: control point is LEFT of the antenna by h sin(roll).
    theta = heading_to_math_rad(heading)
    left = -e * math.sin(theta) + n * math.cos(theta)
    assert left == pytest.approx(height * math.sin(r), abs=1e-9)
