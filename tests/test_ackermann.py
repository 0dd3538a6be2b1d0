"""Ackermann conversion (services/steering/ackermann.py) against hand-worked values and properties.

Spec docs/paper-wheeled-steering.md, "Ackermann".
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.services.steering.ackermann import (
    bicycle_from_right_wheel,
    left_wheel_from_bicycle,
    right_wheel_from_bicycle,
    turn_radius_m,
    wheel_angles_from_bicycle,
)

# Hand-worked case 1: L = 2.5 m, B = 1.6 m, d = 20 deg.
#   cot 20 deg = 1 / 0.363970 = 2.747477;  B / (2L) = 1.6 / 5.0 = 0.32
#   inner (left) : cot = 2.747477 - 0.32 = 2.427477 -> tan = 0.411950 -> 22.389 deg
#   outer (right): cot = 2.747477 + 0.32 = 3.067477 -> tan = 0.326000 -> 18.056 deg
#   check: 3.067477 - 2.427477 = 0.64 = B / L; mean of the cots = 2.747477 = cot d.
# Hand-worked case 2: L = 3.0 m, B = 1.6 m, d = 10 deg.
#   cot 10 deg = 5.671282;  B / (2L) = 0.266667
#   inner: cot = 5.404615 -> tan = 0.185027 -> 10.483 deg
#   outer: cot = 5.937948 -> tan = 0.168408 -> 9.559 deg
HAND_CASES = [
    # (L, B, d, inner_deg, outer_deg)
    (2.5, 1.6, 20.0, 22.389, 18.056),
    (3.0, 1.6, 10.0, 10.483, 9.559),
]

geometry = st.tuples(st.floats(1.5, 4.0), st.floats(0.8, 2.2))
bicycle_angle = st.floats(-60.0, 60.0, allow_nan=False)


@pytest.mark.parametrize(("wheelbase_m", "track_m", "d_deg", "inner_deg", "outer_deg"), HAND_CASES)
def test_left_turn_matches_hand_values(wheelbase_m, track_m, d_deg, inner_deg, outer_deg):
    left_deg, right_deg = wheel_angles_from_bicycle(d_deg, wheelbase_m, track_m)
    # In a left turn the left wheel is inner, the right (sensor) wheel outer.
    assert left_deg == pytest.approx(inner_deg, abs=5e-4)
    assert right_deg == pytest.approx(outer_deg, abs=5e-4)


@pytest.mark.parametrize(("wheelbase_m", "track_m", "d_deg", "inner_deg", "outer_deg"), HAND_CASES)
def test_right_turn_matches_hand_values(wheelbase_m, track_m, d_deg, inner_deg, outer_deg):
    left_deg, right_deg = wheel_angles_from_bicycle(-d_deg, wheelbase_m, track_m)
    # In a right turn the right wheel is inner (larger magnitude), the left wheel outer.
    assert right_deg == pytest.approx(-inner_deg, abs=5e-4)
    assert left_deg == pytest.approx(-outer_deg, abs=5e-4)


@pytest.mark.parametrize(("wheelbase_m", "track_m", "d_deg", "inner_deg", "outer_deg"), HAND_CASES)
def test_inverse_matches_hand_values(wheelbase_m, track_m, d_deg, inner_deg, outer_deg):
    # Hand values carry 3 decimals; 5e-4 deg of wheel angle moves d by about as much.
    assert bicycle_from_right_wheel(outer_deg, wheelbase_m, track_m) == pytest.approx(d_deg, abs=1e-3)
    assert bicycle_from_right_wheel(-inner_deg, wheelbase_m, track_m) == pytest.approx(-d_deg, abs=1e-3)


def test_zero_is_straight_ahead():
    assert wheel_angles_from_bicycle(0.0, 2.5, 1.6) == (0.0, 0.0)
    assert bicycle_from_right_wheel(0.0, 2.5, 1.6) == 0.0
    assert turn_radius_m(0.0, 2.5) == math.inf


def test_zero_track_is_the_bicycle_itself():
    assert right_wheel_from_bicycle(25.0, 2.5, 0.0) == pytest.approx(25.0, abs=1e-12)


def test_turn_radius_is_wheelbase_over_tan():
    assert turn_radius_m(20.0, 2.5) == pytest.approx(2.5 / math.tan(math.radians(20.0)))
    assert turn_radius_m(-20.0, 2.5) == pytest.approx(-2.5 / math.tan(math.radians(20.0)))


@pytest.mark.parametrize("bad", [math.nan, math.inf, 90.0, -95.0])
def test_rejects_bicycle_angles_outside_geometry(bad):
    with pytest.raises(ValueError):
        right_wheel_from_bicycle(bad, 2.5, 1.6)


@pytest.mark.parametrize(("wheelbase_m", "track_m"), [(0.0, 1.6), (-2.5, 1.6), (2.5, -0.1), (2.5, 5.0)])
def test_rejects_bad_geometry(wheelbase_m, track_m):
    with pytest.raises(ValueError):
        wheel_angles_from_bicycle(10.0, wheelbase_m, track_m)


def test_inverse_rejects_readings_outside_geometry():
    with pytest.raises(ValueError):
        bicycle_from_right_wheel(120.0, 2.5, 1.6)
    with pytest.raises(ValueError):
        bicycle_from_right_wheel(math.nan, 2.5, 1.6)


@settings(max_examples=300, deadline=None)
@given(d_deg=bicycle_angle, geom=geometry)
def test_round_trip_bicycle_right_bicycle(d_deg, geom):
    wheelbase_m, track_m = geom
    right_deg = right_wheel_from_bicycle(d_deg, wheelbase_m, track_m)
    assert bicycle_from_right_wheel(right_deg, wheelbase_m, track_m) == pytest.approx(d_deg, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(right_deg=st.floats(-45.0, 45.0, allow_nan=False), geom=geometry)  # beyond the stops (+-42) is not geometry
def test_round_trip_right_bicycle_right(right_deg, geom):
    wheelbase_m, track_m = geom
    d_deg = bicycle_from_right_wheel(right_deg, wheelbase_m, track_m)
    assert right_wheel_from_bicycle(d_deg, wheelbase_m, track_m) == pytest.approx(right_deg, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(d_deg=bicycle_angle.filter(lambda d: abs(d) > 0.5), geom=geometry)
def test_spec_cot_relations_hold(d_deg, geom):
    wheelbase_m, track_m = geom
    left_deg, right_deg = wheel_angles_from_bicycle(d_deg, wheelbase_m, track_m)
    cot_left = 1.0 / math.tan(math.radians(left_deg))
    cot_right = 1.0 / math.tan(math.radians(right_deg))
    cot_d = 1.0 / math.tan(math.radians(d_deg))
    # Signed cot: right (y = -B/2) minus left (y = +B/2) is B / L in both turn directions.
    assert cot_right - cot_left == pytest.approx(track_m / wheelbase_m, rel=1e-9, abs=1e-9)
    assert 0.5 * (cot_left + cot_right) == pytest.approx(cot_d, rel=1e-9, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(d_deg=bicycle_angle.filter(lambda d: abs(d) > 1e-6), geom=geometry)
def test_inner_wheel_turns_more_and_signs_follow_d(d_deg, geom):
    wheelbase_m, track_m = geom
    left_deg, right_deg = wheel_angles_from_bicycle(d_deg, wheelbase_m, track_m)
    inner, outer = (left_deg, right_deg) if d_deg > 0 else (right_deg, left_deg)
    assert math.copysign(1.0, left_deg) == math.copysign(1.0, right_deg) == math.copysign(1.0, d_deg)
    assert abs(inner) > abs(d_deg) > abs(outer)


@settings(max_examples=200, deadline=None)
@given(d_deg=bicycle_angle, geom=geometry)
def test_mirror_symmetry(d_deg, geom):
    wheelbase_m, track_m = geom
    assert left_wheel_from_bicycle(d_deg, wheelbase_m, track_m) == pytest.approx(
        -right_wheel_from_bicycle(-d_deg, wheelbase_m, track_m), abs=1e-12
    )
