"""Controllers against hand-worked values, closed loops on ideal models, the Navigator."""

from __future__ import annotations

import dataclasses
import math
import statistics

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.messages import NavEventKind, NavState, SteerRequest, VehicleKind, decode, encode
from rowpilot.services.navigator.controllers import (
    CONTROLLERS,
    ControllerError,
    PaperPursuit,
    PurePursuit,
    PurePursuitParams,
    RateLimits,
    RowpilotController,
    Stanley,
    TrackingInput,
    VehicleModel,
    corner_fillet,
    make_controller,
    paper_heading_change,
)
from rowpilot.services.navigator.core import NavFix, Navigator, NavigatorParams, RowStats
from rowpilot.services.navigator.paths import (
    ArcSegment,
    Path,
    SegmentKind,
    ab_line,
    heading_to_math_rad,
    math_rad_to_heading_deg,
    polyline_path,
)
from rowpilot.services.navigator.plans import PlanParams, Side, plan_field
from rowpilot.services.runtime.config import NavigatorConfig, default_vehicle_config

TRACKED, WHEELED = VehicleKind.TRACKED, VehicleKind.WHEELED
NORTH = ab_line((0.0, -50.0), (0.0, 500.0))  # a northbound AB line along x = 0


def nav_params(kind: VehicleKind = TRACKED, float_grace_s: float = 0.0, **changes) -> NavigatorParams:
    """The navigator's parameters from the default vehicle config; RTK float refused
    at once unless ``float_grace_s`` says otherwise."""
    base = NavigatorParams.from_config(default_vehicle_config("t1", kind))
    return dataclasses.replace(base, float_grace_s=float_grace_s, **changes)


def _input(path, x, y, heading, v, kind, yaw_rate=0.0, age=0.0, index=0) -> TrackingInput:
    return TrackingInput(x, y, heading, v, path.project(x, y, index), path, kind, yaw_rate, age)


# -- the paper's pursuit ---------------------------------------------------------------------------


def test_paper_arc_from_a_parallel_offset():
    # 0.1 m left of AB, parallel, R = 0.5: the right-turn circle's centre is
    # 0.5 - 0.1 = 0.4 m beyond AB, so the circle meets AB where the radius makes
    # acos(0.4 / 0.5) = 36.87 deg with the lateral: dpsi = -36.87 deg (right),
    # P is R sin(36.87 deg) = 0.5 * 0.6 = 0.3 m ahead.
    dpsi, goal = paper_heading_change(0.1, 0.0, 0.5)
    assert math.degrees(dpsi) == pytest.approx(-36.8699, abs=1e-4)
    assert goal == pytest.approx((0.3, 0.0))
    dpsi, goal = paper_heading_change(-0.1, 0.0, 0.5)
    assert math.degrees(dpsi) == pytest.approx(36.8699, abs=1e-4)
    # 1 cm off: acos(0.49 / 0.5) = 11.48 deg (the law is steep near the line).
    assert math.degrees(paper_heading_change(0.01, 0.0, 0.5)[0]) == pytest.approx(-11.4783, abs=1e-4)


def test_paper_arc_other_cases():
    # Heading straight at AB from 0.5 m: the left circle is tangent to AB after 90 deg.
    dpsi, goal = paper_heading_change(0.5, math.radians(-90.0), 0.5)
    assert math.degrees(dpsi) == pytest.approx(90.0) and goal == pytest.approx((0.5, 0.0))
    # On AB, 10 deg to the left: the right circle re-crosses AB after 2 * 10 deg.
    assert math.degrees(paper_heading_change(0.0, math.radians(10.0), 0.5)[0]) == pytest.approx(-20.0)
    # 2 m away, parallel: no circle reaches AB; turn to face it (-90 deg).
    dpsi, goal = paper_heading_change(2.0, 0.0, 0.5)
    assert math.degrees(dpsi) == pytest.approx(-90.0) and goal is None
    # 2 m away and already facing it: keep going.
    assert paper_heading_change(2.0, math.radians(-90.0), 0.5)[0] == pytest.approx(0.0)
    assert paper_heading_change(0.0, 0.0, 0.5)[0] == 0.0


@given(st.floats(0.001, 1.0), st.sampled_from([1.0, -1.0]))
@settings(max_examples=50)
def test_paper_arc_parallel_closed_form(offset, side):
    # Parallel at |y| <= 2R: the circle on the path's side has its centre at
    # R - |y| beyond the line, so the sweep is acos((R - |y|) / R) towards the line.
    dpsi, goal = paper_heading_change(side * offset, 0.0, 0.5)
    theta = math.acos(1.0 - offset / 0.5)
    assert dpsi == pytest.approx(-side * theta)
    assert goal[0] == pytest.approx(0.5 * math.sin(theta), abs=1e-9)


@pytest.mark.parametrize(
    "name, kind",
    [("paper-pursuit", TRACKED), ("pure-pursuit", TRACKED), ("stanley", TRACKED), ("rowpilot", TRACKED),
     ("pure-pursuit", WHEELED), ("stanley", WHEELED), ("rowpilot", WHEELED)],
)
@given(offset=st.floats(0.01, 3.0), side=st.sampled_from([1.0, -1.0]), heading=st.sampled_from([0.0, 180.0]))
@settings(max_examples=20)
def test_every_controller_steers_towards_the_line(name, kind, offset, side, heading):
    path = NORTH if heading == 0.0 else ab_line((0.0, 500.0), (0.0, -50.0))
    # side = +1: left of the path. Left of a northbound line is west, of a southbound east.
    x = -side * offset if heading == 0.0 else side * offset
    inp = _input(path, x, 10.0, heading, 1.0, kind)
    assert inp.xte_m == pytest.approx(side * offset)
    out = make_controller(name, kind).update(inp, 0.0)
    assert out.angle_deg * side < 0.0
    assert out.rate_radps > 0.0


def test_paper_pursuit_controller_and_corner():
    ctl = make_controller("paper-pursuit", TRACKED)
    assert isinstance(ctl, PaperPursuit) and ctl.params.turn_radius_m == 0.5
    out = ctl.update(_input(NORTH, -0.1, 10.0, 0.0, 0.56, TRACKED), 0.0)
    assert out.angle_deg == pytest.approx(-36.8699, abs=1e-4)
    assert out.curvature_1pm == pytest.approx(-2.0)
    assert (out.goal_east_m, out.goal_north_m) == pytest.approx((0.0, 10.3))
    # rate = clamp(2.0 * 0.6435 rad, 0.1, 1.0) = 1.0
    assert out.rate_radps == pytest.approx(1.0)
    # A right-angle corner at (0, 10): 0.5 m before it (= R tan 45 deg) the next
    # line is AB; the vehicle is 0.5 m right of it heading 90 deg left of it:
    # the right pivot circle is tangent after 90 deg.
    corner = polyline_path([(0.0, 0.0), (0.0, 10.0), (10.0, 10.0)])
    assert ctl.update(_input(corner, 0.0, 9.5, 0.0, 0.56, TRACKED), 0.1).angle_deg == pytest.approx(-90.0)
    assert ctl.update(_input(corner, 0.0, 9.0, 0.0, 0.56, TRACKED), 0.2).angle_deg == pytest.approx(0.0)


def test_paper_pursuit_is_tracked_only():
    with pytest.raises(ControllerError, match="cannot steer a wheeled"):
        make_controller("paper-pursuit", WHEELED)


# -- pure pursuit ------------------------------------------------------------------------------------


def test_pure_pursuit_wheeled_hand_worked():
    params = PurePursuitParams(lookahead_gain_s=1.0, lookahead_base_m=2.0, lookahead_min_m=2.0,
                               lookahead_max_m=10.0)
    ctl = make_controller("pure-pursuit", WHEELED, params=params)
    # v = 1 m/s: Ld = 1 * 1 + 2 = 3 m. 1 m left of AB: the goal is sqrt(9 - 1) =
    # 2.8284 m ahead on AB; bearing alpha = -atan(1 / 2.8284) = -19.471 deg,
    # sin(alpha) = -1/3, kappa = 2 (-1/3) / 3 = -0.22222 1/m,
    # delta = atan(2.8 * -0.22222) = atan(-0.62222) = -31.891 deg.
    out = ctl.update(_input(NORTH, -1.0, 10.0, 0.0, 1.0, WHEELED), 0.0)
    assert out.lookahead_m == pytest.approx(3.0)
    assert (out.goal_east_m, out.goal_north_m) == pytest.approx((0.0, 10.0 + math.sqrt(8.0)))
    assert out.curvature_1pm == pytest.approx(-2.0 / 9.0)
    assert out.angle_deg == pytest.approx(math.degrees(math.atan(-2.8 * 2.0 / 9.0)))
    assert out.angle_deg == pytest.approx(-31.891, abs=1e-3)
    # The wheel must swing 0.5566 rad: rate = clamp(4 * 0.5566, 0.157, 0.576) = 0.576.
    assert out.rate_radps == pytest.approx(0.576)
    # 0.1 s later the ECU's ramp has the wheel 0.0576 rad of the way: still far, top rate.
    again = ctl.update(_input(NORTH, -1.0, 10.0, 0.0, 1.0, WHEELED), 0.1)
    assert again.rate_radps == pytest.approx(0.576)
    for k in range(2, 12):  # 0.5566 rad at 0.0576 rad per request: there after 10
        settled = ctl.update(_input(NORTH, -1.0, 10.0, 0.0, 1.0, WHEELED), 0.1 * k)
    assert settled.rate_radps == pytest.approx(0.157)  # wheel on target: the slowest rate


def test_pure_pursuit_tracked_turns_to_face_the_goal():
    params = PurePursuitParams(1.0, 2.0, 2.0, 10.0, RateLimits.for_kind(TRACKED))
    ctl = PurePursuit(VehicleModel.default(TRACKED), params)
    # Same geometry: the heading change is alpha = -19.471 deg.
    out = ctl.update(_input(NORTH, -1.0, 10.0, 0.0, 1.0, TRACKED), 0.0)
    assert out.angle_deg == pytest.approx(-math.degrees(math.atan(1.0 / math.sqrt(8.0))))


def test_lookahead_is_clamped():
    p = PurePursuitParams()
    assert p.lookahead_m(0.0) == 2.0 and p.lookahead_m(20.0) == 10.0 and p.lookahead_m(3.0) == 5.0


# -- Stanley -----------------------------------------------------------------------------------------


def test_stanley_front_axle_offset():
    ctl = make_controller("stanley", WHEELED)
    assert isinstance(ctl, Stanley) and ctl.params.front_offset_m == 2.8
    # 0.5 m left of AB, parallel, v = 2: front axle xte = 0.5,
    # delta = -atan(2.5 * 0.5 / (1 + 2)) = -atan(0.41667) = -22.620 deg.
    out = ctl.update(_input(NORTH, -0.5, 10.0, 0.0, 2.0, WHEELED), 0.0)
    assert out.angle_deg == pytest.approx(-22.6199, abs=1e-4)


def test_stanley_heading_term():
    ctl = make_controller("stanley", WHEELED)
    # On AB heading 10 deg right (compass 010): heading error -10 deg (right);
    # the front axle is 2.8 sin(10 deg) = 0.48622 m right: xte = -0.48622.
    # delta = -(-10 deg + atan(2.5 * -0.48622 / 3)) = 10 + atan(0.40518) = 10 + 22.057 = 32.057 deg.
    out = ctl.update(_input(NORTH, 0.0, 10.0, 10.0, 2.0, WHEELED), 0.0)
    assert out.angle_deg == pytest.approx(10.0 + math.degrees(math.atan(2.5 * 2.8 * math.sin(math.radians(10)) / 3)))
    assert out.angle_deg == pytest.approx(32.057, abs=1e-3)


def test_stanley_tracked():
    ctl = make_controller("stanley", TRACKED)
    # Control point 0.2 m left, v = 0.5, k = 2.5, k_soft = 0.5:
    # dpsi = -atan(2.5 * 0.2 / (0.5 + 0.5)) = -atan(0.5) = -26.565 deg.
    out = ctl.update(_input(NORTH, -0.2, 10.0, 0.0, 0.5, TRACKED), 0.0)
    assert out.angle_deg == pytest.approx(-26.5651, abs=1e-4)
    assert out.curvature_1pm is None


# -- rowpilot ----------------------------------------------------------------------------------------


def _rowpilot(kind=WHEELED, **changes) -> RowpilotController:
    # Defaults for the vehicle, without latency, preview or integral unless asked.
    base = RowpilotController.default_params(VehicleModel.default(kind))
    values = {"latency_s": 0.0, "preview_s": 0.0, "integral_distance_m": 0.0, **changes}
    return RowpilotController(VehicleModel.default(kind), dataclasses.replace(base, **values))


def test_rowpilot_lateral_term():
    ctl = _rowpilot(distance_time_s=1.2)
    # v = 2: lam = max(2.0, 2 * 1.2) = 2.4 m. e = 0.5, h = 0:
    # kappa = -0.5 / 2.4^2 = -0.086806; delta = atan(2.8 * -0.086806) = -13.661 deg.
    out = ctl.update(_input(NORTH, -0.5, 10.0, 0.0, 2.0, WHEELED), 0.0)
    assert out.curvature_1pm == pytest.approx(-0.5 / 5.76)
    assert out.angle_deg == pytest.approx(-13.661, abs=1e-3)
    assert out.lookahead_m == pytest.approx(2.4)


def test_rowpilot_heading_term():
    ctl = _rowpilot(distance_time_s=1.2)
    # On AB, 5 deg left (compass 355): kappa = -(2 * 0.9 / 2.4) sin 5 / cos 5
    # = -0.75 * 0.087489 = -0.065617; delta = atan(2.8 * -0.065617) = -10.411 deg.
    out = ctl.update(_input(NORTH, 0.0, 10.0, 355.0, 2.0, WHEELED), 0.0)
    assert out.curvature_1pm == pytest.approx(-0.75 * math.tan(math.radians(5.0)))
    assert out.angle_deg == pytest.approx(-10.411, abs=1e-3)


def test_rowpilot_curvature_feed_forward():
    ctl = _rowpilot()
    arc = Path((ArcSegment.from_start(0.0, 0.0, 0.0, 10.0, 90.0),))  # left turn, radius 10
    # On the arc, aligned: kappa = c = 0.1; delta = atan(0.28) = 15.642 deg.
    out = ctl.update(_input(arc, 0.0, 0.0, 0.0, 2.0, WHEELED), 0.0)
    assert out.curvature_1pm == pytest.approx(0.1)
    assert out.angle_deg == pytest.approx(15.642, abs=1e-3)
    # With preview: 0.5 s * 2 m/s = 1 m before the arc, the arc's curvature is fed forward.
    lead_in = Path((ab_line((0.0, -5.0), (0.0, 0.0)).segments[0], arc.segments[0]))
    early = _rowpilot(preview_s=0.5).update(_input(lead_in, 0.0, -0.5, 0.0, 2.0, WHEELED), 0.0)
    late = _rowpilot(preview_s=0.5).update(_input(lead_in, 0.0, -1.5, 0.0, 2.0, WHEELED), 0.0)
    assert early.curvature_1pm == pytest.approx(0.1) and late.curvature_1pm == pytest.approx(0.0)


def test_rowpilot_latency_prediction():
    ctl = _rowpilot(latency_s=0.15, distance_time_s=1.2)
    # Fix 0.1 s old + 0.15 s latency = 0.25 s at 2 m/s, turning left at 4 deg/s:
    # mid heading 90 + 0.5 deg (math), 0.5 m travelled, final heading 91 deg (math).
    inp = _input(NORTH, 0.0, 10.0, 0.0, 2.0, WHEELED, yaw_rate=4.0, age=0.1)
    x, y, a = ctl.predict(inp)
    assert x == pytest.approx(0.5 * math.cos(math.radians(90.5)))
    assert y == pytest.approx(10.0 + 0.5 * math.sin(math.radians(90.5)))
    assert math.degrees(a) == pytest.approx(91.0)
    # The command is computed from the predicted pose (-4.4 mm, heading 1 deg left).
    out = ctl.update(inp, 0.0)
    e, h = -x, math.radians(1.0)
    expected = -((1.8 / 2.4) * math.sin(h) + e / 5.76) / math.cos(h)
    assert out.curvature_1pm == pytest.approx(expected)


def test_rowpilot_tracked_heading_change():
    ctl = _rowpilot(TRACKED)
    # Cascade on the heading (docs/navigation.md): v = 0.5, lam = max(0.4, 0.4 * 0.5) = 0.4 m;
    # 0.2 m left, parallel: desired heading error -atan(0.2 / 0.4) = -26.565 deg, so the
    # heading change is -26.565 deg (the prediction moves along the line only).
    out = ctl.update(_input(NORTH, -0.2, 10.0, 0.0, 0.5, TRACKED), 0.0)
    assert out.angle_deg == pytest.approx(-math.degrees(math.atan(0.5)), abs=1e-4)
    # The curvature asked of the heading loop (lag 0.15 s): dpsi / (v T_h), at the 2 1/m limit.
    assert out.curvature_1pm == pytest.approx(-2.0)
    # On the line, pointing 2 deg left: turn back by 2 deg.
    out = ctl.update(_input(NORTH, 0.0, 10.0, 358.0, 0.5, TRACKED), 0.1)
    assert out.angle_deg == pytest.approx(-2.0, abs=1e-6)


def test_rowpilot_saturates_at_the_steering_limit():
    ctl = _rowpilot()
    out = ctl.update(_input(NORTH, -5.0, 10.0, 0.0, 2.0, WHEELED), 0.0)
    # kappa limit tan(40 deg) / 2.8 = 0.29968 -> delta = -40 deg.
    assert out.curvature_1pm == pytest.approx(-math.tan(math.radians(40.0)) / 2.8)
    assert out.angle_deg == pytest.approx(-40.0)


def test_rowpilot_corner_fillet():
    corner = polyline_path([(0.0, 0.0), (0.0, 10.0), (10.0, 10.0)])
    # Tracked turn radius 0.5, factor 1.2 -> R = 0.6, reach R tan(45) = 0.6 m each side.
    near = corner.project(0.0, 9.5, 0)
    arc = corner_fillet(corner, near, 0.6)
    assert arc is not None and arc.start == pytest.approx((0.0, 9.4)) and arc.end == pytest.approx((0.6, 10.0))
    assert arc.turn_deg == pytest.approx(-90.0)
    assert corner_fillet(corner, corner.project(0.0, 9.0, 0), 0.6) is None
    after = corner.project(0.5, 10.0, 1)
    assert corner_fillet(corner, after, 0.6) == arc
    ctl = _rowpilot(TRACKED)
    # On the fillet's start, aligned: feed-forward kappa = -1 / 0.6.
    out = ctl.update(_input(corner, 0.0, 9.4 + 1e-9, 0.0, 0.5, TRACKED), 0.0)
    assert out.curvature_1pm == pytest.approx(-1.0 / 0.6, rel=1e-6)


def _row_input(path, x, y, heading, index=0):
    return _input(path, x, y, heading, 2.0, WHEELED, index=index)


def test_rowpilot_integral_learns_and_flips_with_direction():
    serp = polyline_path([(0.0, 0.0), (0.0, 50.0), (5.0, 50.0), (5.0, 0.0)],
                         kinds=[SegmentKind.ROW, SegmentKind.HEADLAND, SegmentKind.ROW], rows=[0, None, 1])
    ctl = _rowpilot(integral_distance_m=25.0, distance_time_s=1.2)
    # 10 updates 0.1 s apart, 0.1 m left, 2 m/s: 9 intervals * 0.1 m * 0.2 m = 0.18 m^2,
    # stored along row 0's left normal (west): (-0.18, 0).
    for k in range(10):
        ctl.update(_row_input(serp, -0.1, 10.0 + 0.2 * k, 0.0), 0.1 * k)
    assert ctl.integral_m2 == pytest.approx((-0.18, 0.0))
    # Back on the line, the bias 0.18 / 25 = 0.0072 m steers right:
    # kappa = -0.0072 / 5.76 = -0.00125.
    out = ctl.update(_row_input(serp, 0.0, 12.0, 0.0), 1.0)
    assert out.curvature_1pm == pytest.approx(-0.00125, rel=1e-3)
    # On row 1, driven south, the same westward drift is to the right: steer left
    # (on the line, e = 0, so this update adds nothing to the integral).
    south = ctl.update(_row_input(serp, 5.0, 30.0, 180.0, index=2), 5.0)
    assert south.curvature_1pm == pytest.approx(0.00125, rel=1e-2)


def test_rowpilot_integral_anti_windup():
    ctl = _rowpilot(integral_distance_m=25.0)
    # Outside the 0.3 m zone, or heading 5 deg off (> 3 deg), nothing is learnt.
    for k in range(5):
        ctl.update(_row_input(NORTH, -0.5, 10.0, 0.0), 0.1 * k)
    for k in range(5, 10):
        ctl.update(_row_input(NORTH, -0.1, 10.0, 5.0), 0.1 * k)
    assert ctl.integral_m2 == (0.0, 0.0)
    # Clamped at integral_limit 0.3 m * 25 m = 7.5 m^2.
    for k in range(10, 400):
        ctl.update(_row_input(NORTH, -0.29, 10.0, 0.0), 0.1 * k)
    assert ctl.integral_m2 == pytest.approx((-7.5, 0.0))
    # Not on turn segments.
    turn = Path((ArcSegment.from_start(0.0, 0.0, 0.0, 10.0, 90.0),))
    fresh = _rowpilot(integral_distance_m=25.0)
    for k in range(5):
        fresh.update(_row_input(turn, 0.1, 0.0, 0.0), 0.1 * k)
    assert fresh.integral_m2 == (0.0, 0.0)
    ctl.reset()
    assert ctl.integral_m2 == (0.0, 0.0)


# -- registry --------------------------------------------------------------------------------------


def test_registry():
    assert set(CONTROLLERS) == {"paper-pursuit", "pure-pursuit", "stanley", "rowpilot"}
    assert make_controller("rowpilot", TRACKED).params.distance_min_m == 0.4
    assert NavigatorConfig().controller in CONTROLLERS
    with pytest.raises(ControllerError, match="unknown controller 'lqr'.*known: paper-pursuit"):
        make_controller("lqr", WHEELED)
    with pytest.raises(ControllerError, match="takes StanleyParams"):
        make_controller("stanley", WHEELED, params=PurePursuitParams())
    with pytest.raises(ControllerError, match="vehicle model is tracked"):
        make_controller("stanley", WHEELED, vehicle=VehicleModel.default(TRACKED))


def test_vehicle_model_from_config():
    from rowpilot.services.runtime.config import default_vehicle_config

    tracked = VehicleModel.from_config(default_vehicle_config("t1", TRACKED))
    assert tracked.turn_radius_m == 0.5 and tracked.max_curvature_1pm == 2.0
    wheeled = VehicleModel.from_config(default_vehicle_config("w1", WHEELED))
    assert wheeled.wheelbase_m == 2.8 and wheeled.max_angle_deg == 40.0


# -- closed loop on ideal models ----------------------------------------------------------------------


def _simulate(ctl, path, kind, x0, y0, heading_deg, v, duration_s, navigate=None):
    """Ideal plants, 10 Hz requests, 10 ms integration.

    Wheeled: kinematic bicycle (L = 2.8 m) whose wheel follows the request with
    a 0.1 s lag and at most 0.5 rad/s. Tracked: unicycle whose heading chases
    (heading at request + heading change) with a 0.15 s lag, never turning
    tighter than the 0.5 m pivot radius. Returns [(t, xte)] per request.
    """
    x, y, th = x0, y0, heading_to_math_rad(heading_deg)
    delta = target = 0.0
    heading_goal = th
    log, index, t, step, next_request = [], 0, 0.0, 0.01, 0.0
    while t < duration_s:
        if t >= next_request - 1e-9:
            next_request += 0.1
            proj = path.project(x, y, index)
            index = proj.segment_index
            yaw_rate = v * math.tan(delta) / 2.8 if kind is WHEELED else 0.0
            out = ctl.update(TrackingInput(x, y, math_rad_to_heading_deg(th), v, proj, path, kind,
                                           math.degrees(yaw_rate)), t)
            if kind is WHEELED:
                target = math.radians(out.angle_deg)
            else:
                heading_goal = th + math.radians(out.angle_deg)
            log.append((t, proj.xte_m))
        if kind is WHEELED:
            delta += max(-0.5, min(0.5, (target - delta) / 0.1)) * step
            omega = v * math.tan(delta) / 2.8
        else:
            omega = max(-v / 0.5, min(v / 0.5, (heading_goal - th) / 0.15))
        th += omega * step
        x += v * math.cos(th) * step
        y += v * math.sin(th) * step
        t += step
    return log


@pytest.mark.parametrize(
    "name, kind, speed",
    [
        ("paper-pursuit", TRACKED, 0.56),
        ("pure-pursuit", TRACKED, 0.56),
        ("stanley", TRACKED, 0.56),
        ("rowpilot", TRACKED, 0.56),
        ("pure-pursuit", WHEELED, 2.0),
        ("stanley", WHEELED, 2.0),
        ("rowpilot", WHEELED, 2.0),
    ],
)
def test_converges_to_the_line_from_one_metre(name, kind, speed):
    ctl = make_controller(name, kind)
    log = _simulate(ctl, NORTH, kind, -1.0, 0.0, 0.0, speed, 40.0)
    assert log[0][1] == pytest.approx(1.0)
    settled = [abs(xte) for t, xte in log if t > 25.0]
    assert max(settled) < 0.02  # within 2 cm after 25 s
    assert min(xte for _t, xte in log) > -0.15  # overshoot under 15 cm
    reached = next(t for t, xte in log if abs(xte) < 0.1)
    assert reached < 15.0


def _drive_mission(name, kind, plan, speed):
    """Closed loop through the Navigator over a whole plan on the ideal plants."""
    ctl = make_controller(name, kind)
    nav = Navigator(nav_params(kind), ctl, kind)
    events = [nav.load(plan.path, "test", 0.0)]
    first = plan.path.segments[0]
    x, y = first.start
    th = first.angle_at(0.0)
    delta = target = 0.0
    heading_goal = th
    t, step, next_request = 0.0, 0.01, 0.0
    while t < 400.0 and not nav.done:
        if t >= next_request - 1e-9:
            next_request += 0.1
            out = nav.update(NavFix(x, y, math_rad_to_heading_deg(th), speed, 4, 0.0), t)
            events += out.events
            if out.steer_request is not None:
                if kind is WHEELED:
                    target = math.radians(out.steer_request.angle_deg)
                else:
                    heading_goal = th + math.radians(out.steer_request.angle_deg)
        if kind is WHEELED:
            delta += max(-0.5, min(0.5, (target - delta) / 0.1)) * step
            omega = speed * math.tan(delta) / 2.8
        else:
            omega = max(-speed / 0.5, min(speed / 0.5, (heading_goal - th) / 0.15))
        th += omega * step
        x += speed * math.cos(th) * step
        y += speed * math.sin(th) * step
        t += step
    return nav, events


@pytest.mark.parametrize("name", ["paper-pursuit", "rowpilot"])
def test_tracked_mission_closed_loop(name):
    plan = plan_field(PlanParams(0.0, 0.0, 0.0, 20.0, 5.0, 3, Side.RIGHT, TRACKED, headland_offset_m=2.0))
    nav, events = _drive_mission(name, TRACKED, plan, 0.56)
    assert nav.done
    assert [e.kind for e in events] == [
        NavEventKind.MISSION_LOADED,
        NavEventKind.ROW_STARTED, NavEventKind.ROW_FINISHED, NavEventKind.TURN_STARTED, NavEventKind.TURN_FINISHED,
        NavEventKind.ROW_STARTED, NavEventKind.ROW_FINISHED, NavEventKind.TURN_STARTED, NavEventKind.TURN_FINISHED,
        NavEventKind.ROW_STARTED, NavEventKind.ROW_FINISHED, NavEventKind.MISSION_COMPLETE,
    ]
    assert [e.row for e in events if e.kind is NavEventKind.ROW_STARTED] == [0, 1, 2]
    # Well inside the orchard's D0 = 0.3 m after the pivots.
    assert max(s.max_abs_m for s in nav.row_stats.values()) < 0.05


def test_wheeled_mission_closed_loop_rowpilot():
    plan = plan_field(PlanParams(0.0, 0.0, 0.0, 30.0, 10.0, 3, Side.RIGHT, WHEELED, headland_width_m=6.0))
    nav, events = _drive_mission("rowpilot", WHEELED, plan, 2.0)
    assert nav.done and events[-1].kind is NavEventKind.MISSION_COMPLETE
    assert set(nav.row_stats) == {0, 1, 2}
    assert max(s.max_abs_m for s in nav.row_stats.values()) < 0.1


# -- navigator readiness, events, statistics ------------------------------------------------------------


def _navigator(controller="rowpilot", kind=TRACKED, path=None) -> Navigator:
    nav = Navigator(nav_params(kind), make_controller(controller, kind), kind)
    nav.load(path or NORTH, "m1", 0.0)
    return nav


def _fix(x=0.0, y=0.0, heading=0.0, quality=4, age=0.05, speed=0.56, **extra) -> NavFix:
    return NavFix(x, y, heading, speed, quality, age, **extra)


def test_no_mission_no_request():
    nav = Navigator(nav_params(TRACKED), make_controller("rowpilot", TRACKED), TRACKED)
    out = nav.update(_fix(), 1.0)
    assert out.steer_request is None and not out.state.ready and out.state.reason == "no mission loaded"


def test_ready_fix_gives_a_request():
    nav = _navigator()
    out = nav.update(_fix(-0.1, 5.0), 1.0)
    assert isinstance(out.steer_request, SteerRequest)
    assert out.steer_request.controller == "rowpilot" and out.steer_request.stamp == 1.0
    assert out.steer_request.angle_deg < 0.0  # left of the line: turn right
    state = out.state
    assert state.ready and state.reason == "" and state.xte_m == pytest.approx(0.1)
    assert state.segment_kind == "row" and state.row == 0 and state.controller == "rowpilot"
    assert state.distance_to_turn_m == pytest.approx(495.0)
    assert decode(encode(state), NavState) == state
    assert [e.kind for e in out.events] == [NavEventKind.ROW_STARTED]


@pytest.mark.parametrize(
    "fix, reason",
    [
        (_fix(quality=5), "not RTK fixed (GGA quality 5: rtk float)"),
        (_fix(quality=1), "not RTK fixed (GGA quality 1: gps)"),
        (_fix(quality=0), "not RTK fixed (GGA quality 0: invalid)"),
        (_fix(age=0.5), "stale fix (0.500 s old, limit 0.350 s)"),
        (_fix(x=math.nan), "invalid fix"),
    ],
)
def test_refusals_say_why(fix, reason):
    nav = _navigator()
    out = nav.update(fix, 1.0)
    assert out.steer_request is None
    assert not out.state.ready and out.state.reason.startswith(reason)
    assert out.events == []
    decode(encode(out.state), NavState)  # still a valid message


def test_refused_fix_never_switches_segment_and_resets_the_controller():
    path = polyline_path([(0.0, 0.0), (0.0, 10.0), (10.0, 10.0)])
    nav = _navigator(path=path, kind=WHEELED)
    ctl = nav.controller
    for k in range(10):
        nav.update(_fix(-0.05, 1.0 + 0.2 * k, speed=2.0), 0.1 * k)
    assert ctl.integral_m2 != (0.0, 0.0)
    out = nav.update(_fix(1.0, 10.5, quality=5), 2.0)  # beyond the corner but float
    assert out.state.segment == 0 and nav.segment_index == 0
    assert ctl.integral_m2 == (0.0, 0.0)
    out = nav.update(_fix(1.0, 10.5), 2.1)  # the same place, fixed: switches
    assert out.state.segment == 1
    assert out.events == []  # both segments belong to row 0: no row events


def test_events_and_progress_over_a_serpentine():
    plan = plan_field(PlanParams(0.0, 0.0, 0.0, 20.0, 5.0, 2, Side.RIGHT, TRACKED, headland_offset_m=2.0))
    nav = _navigator(path=plan.path)
    kinds, progress, s = [], [], 0.0
    while not nav.done:
        x, y = plan.path.point_at(s)
        out = nav.update(_fix(x, y, plan.path.heading_at(s)), s)
        kinds += [(e.kind, e.row) for e in out.events]
        progress.append(out.state.progress)
        s += 0.2
    assert kinds == [
        (NavEventKind.ROW_STARTED, 0), (NavEventKind.ROW_FINISHED, 0), (NavEventKind.TURN_STARTED, 0),
        (NavEventKind.TURN_FINISHED, 1), (NavEventKind.ROW_STARTED, 1), (NavEventKind.ROW_FINISHED, 1),
        (NavEventKind.MISSION_COMPLETE, 1),
    ]
    assert progress == sorted(progress) and progress[-1] == 1.0
    after = nav.update(_fix(5.0, -1.0, 180.0), 1000.0)
    assert after.steer_request is None and after.state.done and after.state.reason == "mission complete"


def test_row_stats_as_the_paper_measured():
    nav = _navigator()
    offsets = [0.10, -0.05, 0.02, 0.0, 0.13, -0.01]
    for k, d in enumerate(offsets):
        # Control point on the line; the antenna (measured) d to the left (west).
        nav.update(_fix(0.0, 1.0 + k, measured_east_m=-d, measured_north_m=1.0 + k), 0.1 * k)
        nav.record_truth(-d / 2.0, 1.0 + k)
    stats = nav.row_stats[0]
    assert stats.count == 6
    assert stats.mean_m == pytest.approx(statistics.mean(offsets))
    assert stats.std_m == pytest.approx(statistics.stdev(offsets))
    assert (stats.max_m, stats.min_m) == pytest.approx((0.13, -0.05))
    assert nav.truth_stats[0].mean_m == pytest.approx(statistics.mean(offsets) / 2.0)
    # Refused fixes are not counted.
    nav.update(_fix(-3.0, 9.0, quality=5), 1.0)
    assert nav.row_stats[0].count == 6


@given(st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=60))
@settings(max_examples=60)
def test_row_stats_online_matches_batch(values):
    stats = RowStats()
    for v in values:
        stats = stats.add(v)
    assert stats.count == len(values)
    assert stats.mean_m == pytest.approx(statistics.fmean(values), abs=1e-12)
    assert stats.std_m == pytest.approx(statistics.stdev(values), abs=1e-9)
    assert stats.max_m == max(values) and stats.min_m == min(values)
    assert stats.max_abs_m == max(abs(v) for v in values)


def test_yaw_rate_is_estimated_from_headings():
    nav = _navigator()
    nav.update(_fix(0.0, 1.0, heading=0.0), 1.0)
    nav.update(_fix(0.0, 1.1, heading=359.0), 1.1)
    assert nav.yaw_rate_dps == pytest.approx(10.0)  # 1 deg left in 0.1 s
    nav.update(_fix(0.0, 1.2, heading=359.0, yaw_rate_dps=-3.0), 1.2)
    assert nav.yaw_rate_dps == -3.0


def test_navigator_tracks_through_rtk_float_within_the_grace_only():
    from rowpilot.protocol.messages import VehicleKind
    from rowpilot.services.navigator.controllers import make_controller
    from rowpilot.services.navigator.core import NavFix, Navigator, NavigatorParams
    from rowpilot.services.navigator.paths import ab_line

    nav = Navigator(nav_params(TRACKED, float_grace_s=2.0), make_controller("stanley", VehicleKind.TRACKED),
                    VehicleKind.TRACKED)
    nav.load(ab_line((0.0, 0.0), (0.0, 100.0)), "m", 0.0)

    def fix(q, t):
        return nav.update(NavFix(east_m=0.05, north_m=1.0 + t * 0.5, heading_deg=0.0, speed_mps=0.5, quality=q,
                                 age_s=0.01), t)

    assert fix(4, 0.0).state.ready
    assert fix(5, 0.1).state.ready and fix(5, 2.0).state.ready  # float, within the 2 s grace
    late = fix(5, 2.2)
    assert not late.state.ready and "RTK" in late.state.reason and late.steer_request is None
    assert fix(4, 2.3).state.ready
    assert not fix(1, 2.4).state.ready  # below float: refused at once


def test_navigator_float_grace_ends_at_exactly_the_grace():
    """The supervisor's boundary (protocol.safety.within_grace): at exactly the grace
    the navigator stops producing requests."""
    from rowpilot.protocol.messages import VehicleKind
    from rowpilot.services.navigator.controllers import make_controller
    from rowpilot.services.navigator.core import NavFix, Navigator, NavigatorParams
    from rowpilot.services.navigator.paths import ab_line

    nav = Navigator(nav_params(TRACKED, float_grace_s=2.0), make_controller("stanley", VehicleKind.TRACKED),
                    VehicleKind.TRACKED)
    nav.load(ab_line((0.0, 0.0), (0.0, 100.0)), "m", 0.0)

    def fix(q, t):
        return nav.update(NavFix(east_m=0.05, north_m=1.0 + (t - 100.0) * 0.5, heading_deg=0.0, speed_mps=0.5,
                                 quality=q, age_s=0.01), t)

    assert fix(4, 100.0).state.ready
    assert fix(5, 100.5).state.ready  # float starts: float_since = 100.5
    assert fix(5, 102.4999).state.ready
    assert not fix(5, 102.5).state.ready
