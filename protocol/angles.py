"""Angle conventions and the one set of angle wraps every part of rowpilot uses.

Conventions (docs/design.md "Angles"): headings in degrees clockwise from true
north in [0, 360); steering and heading changes signed, positive LEFT
(counter-clockwise), in (-180, 180]; math angles in radians counter-clockwise
from east. Every wrap refuses a non-finite angle with :class:`AngleError` (a
``ValueError``): a NaN heading must stop the computation that produced it, never
become a plausible number by a modulo (``nan % 360`` is nan, but ``round``,
``min``/``max`` and comparisons downstream turn it into something that looks valid).

Pure: no I/O.
"""

from __future__ import annotations

import math
from typing import Final

from rowpilot.protocol.errors import ProtocolError

__all__ = [
    "AngleError",
    "TWO_PI",
    "heading_error_left_deg",
    "heading_to_math_rad",
    "math_rad_to_heading_deg",
    "wrap_deg",
    "wrap_heading_deg",
    "wrap_rad",
]

TWO_PI: Final = 2.0 * math.pi


class AngleError(ProtocolError):
    """A non-finite angle was given to a wrap."""


def _finite(value: float, what: str) -> float:
    if not math.isfinite(value):
        raise AngleError(f"{what} must be finite, got {value!r}")
    return value


def wrap_deg(angle_deg: float) -> float:
    """An angle folded into (-180, 180] (358 -> -2, -180 -> 180)."""
    wrapped = math.remainder(_finite(angle_deg, "angle"), 360.0)
    return 180.0 if wrapped == -180.0 else wrapped


def wrap_rad(angle_rad: float) -> float:
    """An angle folded into (-pi, pi]."""
    wrapped = math.remainder(_finite(angle_rad, "angle"), TWO_PI)
    return math.pi if wrapped == -math.pi else wrapped


def wrap_heading_deg(heading_deg: float) -> float:
    """A heading folded into [0, 360) (the range messages accept)."""
    folded = _finite(heading_deg, "heading") % 360.0
    return 0.0 if folded >= 360.0 else folded  # -1e-20 % 360 == 360.0 in floating point


def heading_error_left_deg(target_heading_deg: float, measured_heading_deg: float) -> float:
    """Signed heading error, positive when the target is LEFT (counter-clockwise) of the
    measured heading, in (-180, 180]. Target 350, measured 0 -> +10 (turn left)."""
    return wrap_deg(measured_heading_deg - target_heading_deg)


def heading_to_math_rad(heading_deg: float) -> float:
    """Compass heading (deg clockwise from north) -> math angle (rad CCW from east)."""
    return math.radians(90.0 - heading_deg)


def math_rad_to_heading_deg(angle_rad: float) -> float:
    """Math angle (rad CCW from east) -> compass heading in [0, 360)."""
    return wrap_heading_deg(90.0 - math.degrees(angle_rad))
