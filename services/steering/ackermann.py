"""Ackermann steering geometry: bicycle (centre) angle <-> front wheel angles.

One place for the conversion, shared by the steering service (which reads the
wheel-angle sensor on the RIGHT front kingpin) and the simulator (which turns the
bicycle angle into the sensor's wheel).

Spec docs/paper-wheeled-steering.md, "Ackermann": wheelbase L, kingpin
track B, bicycle angle d (positive left):

    cot(d_outer) - cot(d_inner) = B / L,   cot(d) = (cot(d_inner) + cot(d_outer)) / 2

so each wheel satisfies cot(d_wheel) = cot(d) -/+ B / (2 L). Written with cot the
formula is singular at d = 0; instead we use the equivalent turn-centre form: the
rear-axle turn centre lies at signed radius R = L / tan(d) (positive = centre on
the left) and a wheel whose kingpin sits at lateral offset y (positive left) points
at it when tan(d_wheel) = L / (R - y), i.e.

    d_wheel = atan2(L sin d, L cos d - y sin d)

which is smooth through d = 0, keeps signs right in both turn directions and needs
no special case. Right wheel: y = -B/2; left wheel: y = +B/2. In a left turn (d > 0)
the right wheel is the outer wheel (smaller magnitude); in a right turn it is the
inner wheel (larger magnitude), as the spec says.

The inverse for the right wheel solves the same relation for d:
    d = atan2(L sin d_r, L cos d_r - (B/2) sin d_r)
which is exact (no iteration).
"""

from __future__ import annotations

import math

__all__ = [
    "MAX_BICYCLE_ANGLE_DEG",
    "bicycle_from_right_wheel",
    "left_wheel_from_bicycle",
    "right_wheel_from_bicycle",
    "turn_radius_m",
    "wheel_angle_from_bicycle",
    "wheel_angles_from_bicycle",
]

# A bicycle angle of 90 deg would put the turn centre on the rear axle centre; the
# geometry (and any real chassis) stops well short of it. Inputs must stay inside.
MAX_BICYCLE_ANGLE_DEG = 89.0


def _check_geometry(wheelbase_m: float, kingpin_track_m: float) -> None:
    if not (wheelbase_m > 0.0 and math.isfinite(wheelbase_m)):
        raise ValueError(f"wheelbase_m must be positive and finite, got {wheelbase_m!r}")
    if not (0.0 <= kingpin_track_m < 2.0 * wheelbase_m and math.isfinite(kingpin_track_m)):
        raise ValueError(f"kingpin_track_m must be in [0, 2 * wheelbase), got {kingpin_track_m!r}")


def _check_bicycle(d_deg: float) -> None:
    if not (math.isfinite(d_deg) and abs(d_deg) <= MAX_BICYCLE_ANGLE_DEG):
        raise ValueError(f"bicycle angle must be within +-{MAX_BICYCLE_ANGLE_DEG} deg, got {d_deg!r}")


def wheel_angle_from_bicycle(d_deg: float, lateral_offset_m: float, wheelbase_m: float) -> float:
    """Angle (deg, positive left) of a wheel whose kingpin is `lateral_offset_m` left of centre.

    Turn-centre form of the Ackermann condition: tan(d_wheel) = L / (R - y), R = L / tan(d).
    """
    if not (wheelbase_m > 0.0 and math.isfinite(wheelbase_m)):
        raise ValueError(f"wheelbase_m must be positive and finite, got {wheelbase_m!r}")
    _check_bicycle(d_deg)
    d_rad = math.radians(d_deg)
    return math.degrees(
        math.atan2(wheelbase_m * math.sin(d_rad), wheelbase_m * math.cos(d_rad) - lateral_offset_m * math.sin(d_rad))
    )


def left_wheel_from_bicycle(d_deg: float, wheelbase_m: float, kingpin_track_m: float) -> float:
    """Left front wheel angle (deg, positive left): inner wheel in a left turn."""
    _check_geometry(wheelbase_m, kingpin_track_m)
    return wheel_angle_from_bicycle(d_deg, +0.5 * kingpin_track_m, wheelbase_m)


def right_wheel_from_bicycle(d_deg: float, wheelbase_m: float, kingpin_track_m: float) -> float:
    """Right front wheel angle (deg, positive left): the wheel carrying the angle sensor."""
    _check_geometry(wheelbase_m, kingpin_track_m)
    return wheel_angle_from_bicycle(d_deg, -0.5 * kingpin_track_m, wheelbase_m)


def wheel_angles_from_bicycle(d_deg: float, wheelbase_m: float, kingpin_track_m: float) -> tuple[float, float]:
    """(left_deg, right_deg) for bicycle angle `d_deg` (all positive left)."""
    return (
        left_wheel_from_bicycle(d_deg, wheelbase_m, kingpin_track_m),
        right_wheel_from_bicycle(d_deg, wheelbase_m, kingpin_track_m),
    )


def bicycle_from_right_wheel(right_deg: float, wheelbase_m: float, kingpin_track_m: float) -> float:
    """Exact inverse of `right_wheel_from_bicycle`: bicycle angle (deg, positive left).

    Raises ValueError for a right-wheel angle no bicycle angle within
    +-MAX_BICYCLE_ANGLE_DEG produces (e.g. a faulty sensor reading far past the stops).
    """
    _check_geometry(wheelbase_m, kingpin_track_m)
    if not math.isfinite(right_deg):
        raise ValueError(f"right wheel angle must be finite, got {right_deg!r}")
    r_rad = math.radians(right_deg)
    half_track_m = 0.5 * kingpin_track_m
    # Same relation as the forward map with the right wheel's offset y = -B/2
    # solved for d: tan d = L tan d_r / (L - (B/2) tan d_r).
    d_deg = math.degrees(
        math.atan2(wheelbase_m * math.sin(r_rad), wheelbase_m * math.cos(r_rad) - half_track_m * math.sin(r_rad))
    )
    if abs(d_deg) > MAX_BICYCLE_ANGLE_DEG or abs(right_deg) >= 180.0:
        raise ValueError(f"right wheel angle {right_deg!r} deg is outside the steering geometry")
    return d_deg


def turn_radius_m(d_deg: float, wheelbase_m: float) -> float:
    """Signed turn radius of the rear-axle centre, R = L / tan(d) (positive = turning left).

    Returns math.inf for d = 0 (straight ahead).
    """
    _check_bicycle(d_deg)
    if d_deg == 0.0:
        return math.inf
    return wheelbase_m / math.tan(math.radians(d_deg))
