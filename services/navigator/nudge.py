"""Nudging the line (pure): the whole mission shifted to correct GNSS drift between days.

A nudge (``supervisor/line_shift``, accepted by the supervisor's checks) shifts the line the
vehicle is on sideways by ``offset_m`` (+ left of its direction of travel). GNSS
drift moves the world, not one row, so the shift is a translation of the whole
mission, ``offset_m`` times the left normal of the active line where the vehicle
is: the next swath, driven the other way, moves with it. Shifts add up; a
return takes the mission back to its plan. The translation is stored with the
mission (``"nudge": {"east_m", "north_m"}``) and shown in ``nav/state``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rowpilot.protocol.messages import LineShift, NudgeAction
from rowpilot.services.navigator.paths import ArcSegment, Path, PathSegment, Segment

__all__ = ["Nudge", "apply_nudge", "translate_path"]


@dataclass(frozen=True)
class Nudge:
    """The mission's translation, metres (east, north)."""

    east_m: float = 0.0
    north_m: float = 0.0

    @property
    def zero(self) -> bool:
        return self.east_m == 0.0 and self.north_m == 0.0


def _moved(seg: PathSegment, dx: float, dy: float) -> PathSegment:
    if isinstance(seg, Segment):
        return Segment(seg.start_east_m + dx, seg.start_north_m + dy, seg.end_east_m + dx, seg.end_north_m + dy,
                       seg.kind, seg.row)
    return ArcSegment(seg.centre_east_m + dx, seg.centre_north_m + dy, seg.radius_m, seg.start_angle_rad,
                      seg.sweep_rad, seg.kind, seg.row)


def translate_path(path: Path, nudge: Nudge) -> Path:
    """Every segment moved by the nudge (the same segments, so indices keep their meaning)."""
    if nudge.zero:
        return path
    return Path(tuple(_moved(s, nudge.east_m, nudge.north_m) for s in path.segments))


def apply_nudge(current: Nudge, msg: LineShift, line_angle_rad: float) -> Nudge:
    """The translation after ``msg``; ``line_angle_rad``: direction of travel on the active line
    (math angle). A shift moves along the line's left normal; a return goes back to the plan."""
    if msg.action is NudgeAction.RETURN:
        return Nudge()
    if not math.isfinite(msg.offset_m) or not math.isfinite(line_angle_rad):
        return current
    return Nudge(current.east_m - msg.offset_m * math.sin(line_angle_rad),
                 current.north_m + msg.offset_m * math.cos(line_angle_rad))
