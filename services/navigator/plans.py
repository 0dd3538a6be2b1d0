"""Serpentine field and orchard plans, and their NavPlan for monitors.

The plan starts from the first row's line A -> B and repeats it every
``row_spacing_m`` towards one side; rows are driven alternately A -> B and
B -> A (docs/paper-orchard-navigation.md, "Path plan and site": "serpentine plan over
consecutive rows").

Turn shapes at the headland (docs/navigation.md, "Plan shapes"):

* Tracked sprayer, pivot turns, as in the paper: "straight along a row, about
  90 deg turn at the headland, along the headland to the next row, about 90 deg
  turn into it". The plan is: row, a straight lead-out of ``headland_offset_m``
  beyond the row end, the headland link (perpendicular, one row spacing long),
  the lead-in back to the next row's end, the next row. The corners are the
  paper's surveyed turn points; the vehicle pivots on its fixed 0.5 m radius.
* Wheeled, minimum turn radius r, spacing w: a U-turn when w >= 2 r (quarter
  arc, straight along the headland for w - 2 r, quarter arc; a semicircle when
  w = 2 r), depth r into the headland. When w < 2 r the vehicle cannot reach the
  next row directly and takes an omega ("bulb") turn: turn away by beta, loop
  round by 180 + 2 beta, turn away by beta, with cos(beta) = (w + 2 r) / (4 r);
  depth r + 2 r sin(beta). A turn deeper than ``headland_width_m`` is refused
  with :class:`PlanError` (the vehicle would leave the headland).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from rowpilot.protocol.messages import NavPlan, PlanSegment, VehicleKind
from rowpilot.services.navigator.paths import (
    ArcSegment,
    Path,
    PathSegment,
    Segment,
    SegmentKind,
    math_rad_to_heading_deg,
)
from rowpilot.services.runtime.errors import ServiceError

__all__ = [
    "FieldPlan",
    "PlanError",
    "PlanParams",
    "Side",
    "TurnShape",
    "omega_beta_rad",
    "plan_field",
    "to_nav_plan",
    "turn_depth_m",
    "turn_shape_for",
]


class PlanError(ServiceError):
    """Plan parameters that give no drivable plan (e.g. a turn that leaves the headland)."""


class Side(str, enum.Enum):
    """Which side of A -> B the following rows lie on."""

    LEFT = "left"
    RIGHT = "right"


class TurnShape(str, enum.Enum):
    PIVOT = "pivot"  # tracked: two ~90 deg pivots joined by the headland link
    U_TURN = "u-turn"  # wheeled, spacing >= 2 r
    OMEGA = "omega"  # wheeled, spacing < 2 r


@dataclass(frozen=True)
class PlanParams:
    """Everything a serpentine plan is generated from (also stored in the mission file)."""

    a_east_m: float
    a_north_m: float
    b_east_m: float
    b_north_m: float
    row_spacing_m: float
    row_count: int
    side: Side
    vehicle_kind: VehicleKind
    headland_width_m: float = 8.0  # usable depth beyond the row ends
    headland_offset_m: float = 2.0  # tracked: headland link this far beyond the row end
    min_turn_radius_m: float = 4.5  # wheeled: the chassis' minimum turn radius

    def __post_init__(self) -> None:
        object.__setattr__(self, "side", Side(self.side))
        object.__setattr__(self, "vehicle_kind", VehicleKind(self.vehicle_kind))
        for name in ("a_east_m", "a_north_m", "b_east_m", "b_north_m", "row_spacing_m",
                     "headland_width_m", "headland_offset_m", "min_turn_radius_m"):
            if not math.isfinite(getattr(self, name)):
                raise PlanError(f"plan: {name} must be a finite number")
        if math.hypot(self.b_east_m - self.a_east_m, self.b_north_m - self.a_north_m) < 0.01:
            raise PlanError("plan: A and B of the first row must be at least 1 cm apart")
        if self.row_spacing_m <= 0.0:
            raise PlanError(f"plan: row_spacing_m = {self.row_spacing_m} must be positive")
        if isinstance(self.row_count, bool) or not isinstance(self.row_count, int) or self.row_count < 1:
            raise PlanError(f"plan: row_count = {self.row_count!r} must be a positive integer")
        if self.headland_width_m <= 0.0:
            raise PlanError(f"plan: headland_width_m = {self.headland_width_m} must be positive")
        if self.headland_offset_m < 0.0:
            raise PlanError(f"plan: headland_offset_m = {self.headland_offset_m} must not be negative")
        if self.min_turn_radius_m <= 0.0:
            raise PlanError(f"plan: min_turn_radius_m = {self.min_turn_radius_m} must be positive")


@dataclass(frozen=True)
class FieldPlan:
    params: PlanParams
    path: Path
    turn_shape: TurnShape
    turn_depth_m: float  # how far beyond the row ends the control point goes


def turn_shape_for(params: PlanParams) -> TurnShape:
    if params.vehicle_kind is VehicleKind.TRACKED:
        return TurnShape.PIVOT
    return TurnShape.U_TURN if params.row_spacing_m >= 2.0 * params.min_turn_radius_m else TurnShape.OMEGA


def omega_beta_rad(spacing_m: float, radius_m: float) -> float:
    """Angle of the omega turn's first (outward) arc.

    Three circles of radius r: C1 beside the exit point, C2 the loop, C3 beside
    the entry point, C2 tangent to both. Putting the exit at the origin heading
    +y with the next row at x = w: C1 = (-r, 0), C2 = C1 + 2 r (cos b, sin b);
    symmetry needs C2.x = w / 2, so cos b = (w + 2 r) / (4 r). At w = 2 r, b = 0
    and the omega becomes the semicircle.
    """
    return math.acos(min(1.0, (spacing_m + 2.0 * radius_m) / (4.0 * radius_m)))


def turn_depth_m(params: PlanParams) -> float:
    """Distance beyond the row end the control point reaches in a turn."""
    shape = turn_shape_for(params)
    r = params.min_turn_radius_m
    if shape is TurnShape.PIVOT:
        return params.headland_offset_m
    if shape is TurnShape.U_TURN:
        return r
    return r + 2.0 * r * math.sin(omega_beta_rad(params.row_spacing_m, r))


class _Turtle:
    """Appends segments from a moving pose (a local builder, not shared state)."""

    def __init__(self, east_m: float, north_m: float, angle_rad: float) -> None:
        self.east_m, self.north_m, self.angle_rad = east_m, north_m, angle_rad
        self.segments: list[PathSegment] = []

    def line(self, length_m: float, kind: SegmentKind, row: int | None) -> None:
        if length_m < 1e-6:
            return
        e = self.east_m + length_m * math.cos(self.angle_rad)
        n = self.north_m + length_m * math.sin(self.angle_rad)
        self.segments.append(Segment(self.east_m, self.north_m, e, n, kind, row))
        self.east_m, self.north_m = e, n

    def line_to(self, east_m: float, north_m: float, kind: SegmentKind, row: int | None) -> None:
        if math.hypot(east_m - self.east_m, north_m - self.north_m) < 1e-6:
            return
        self.segments.append(Segment(self.east_m, self.north_m, east_m, north_m, kind, row))
        self.angle_rad = math.atan2(north_m - self.north_m, east_m - self.east_m)
        self.east_m, self.north_m = east_m, north_m

    def arc(self, radius_m: float, turn_rad: float, kind: SegmentKind) -> None:
        if abs(turn_rad) < 1e-9:
            return
        arc = ArcSegment.from_start(
            self.east_m, self.north_m, math_rad_to_heading_deg(self.angle_rad), radius_m, math.degrees(turn_rad), kind
        )
        self.segments.append(arc)
        self.east_m, self.north_m = arc.end
        self.angle_rad += turn_rad


def plan_field(params: PlanParams) -> FieldPlan:
    """The serpentine plan for ``params``; :class:`PlanError` if a turn does not fit."""
    shape = turn_shape_for(params)
    depth = turn_depth_m(params)
    if params.row_count > 1 and depth > params.headland_width_m + 1e-9:
        raise PlanError(
            f"plan: a {shape.value} turn with spacing {params.row_spacing_m} m and turn radius "
            f"{params.min_turn_radius_m} m needs {depth:.2f} m of headland, only "
            f"{params.headland_width_m} m available"
        )
    ax, ay, bx, by = params.a_east_m, params.a_north_m, params.b_east_m, params.b_north_m
    row_angle = math.atan2(by - ay, bx - ax)
    # Unit vector from one row to the next: the left or right normal of A -> B.
    side_sign = 1.0 if params.side is Side.LEFT else -1.0
    gx, gy = -side_sign * math.sin(row_angle), side_sign * math.cos(row_angle)
    w = params.row_spacing_m

    def row_ends(k: int) -> tuple[tuple[float, float], tuple[float, float]]:
        a = (ax + k * w * gx, ay + k * w * gy)
        b = (bx + k * w * gx, by + k * w * gy)
        return (a, b) if k % 2 == 0 else (b, a)

    start, _ = row_ends(0)
    turtle = _Turtle(start[0], start[1], row_angle)
    for k in range(params.row_count):
        _, row_end = row_ends(k)  # the turtle stands on the row's start
        turtle.line_to(*row_end, SegmentKind.ROW, k)
        if k + 1 < params.row_count:
            next_start, _ = row_ends(k + 1)
            # The next row is to the left of the travel direction when g is.
            travel = row_angle if k % 2 == 0 else row_angle + math.pi
            left = math.cos(travel) * gy - math.sin(travel) * gx > 0.0
            turn_sign = 1.0 if left else -1.0
            _append_turn(turtle, params, shape, turn_sign, next_start)
    return FieldPlan(params, Path(tuple(turtle.segments)), shape, depth)


def _append_turn(
    turtle: _Turtle, params: PlanParams, shape: TurnShape, turn_sign: float, next_start: tuple[float, float]
) -> None:
    w, r = params.row_spacing_m, params.min_turn_radius_m
    half_pi = math.pi / 2.0
    if shape is TurnShape.PIVOT:
        # Lead-out, ~90 deg corner, headland link, ~90 deg corner, lead-in.
        d = params.headland_offset_m
        turtle.line(d, SegmentKind.HEADLAND, None)
        back = turtle.angle_rad + math.pi
        corner = (next_start[0] - d * math.cos(back), next_start[1] - d * math.sin(back))
        turtle.line_to(*corner, SegmentKind.HEADLAND, None)
        turtle.line_to(*next_start, SegmentKind.HEADLAND, None)
    elif shape is TurnShape.U_TURN:
        turtle.arc(r, turn_sign * half_pi, SegmentKind.TURN)
        turtle.line(w - 2.0 * r, SegmentKind.HEADLAND, None)
        turtle.arc(r, turn_sign * half_pi, SegmentKind.TURN)
    else:
        beta = omega_beta_rad(w, r)
        turtle.arc(r, -turn_sign * beta, SegmentKind.TURN)
        turtle.arc(r, turn_sign * (math.pi + 2.0 * beta), SegmentKind.TURN)
        turtle.arc(r, -turn_sign * beta, SegmentKind.TURN)
    # The turn geometry lands on the next row's start up to rounding; snap to it.
    turtle.east_m, turtle.north_m = next_start


def _segment_points(seg: PathSegment, step_deg: float = 5.0) -> list[tuple[float, float]]:
    if isinstance(seg, Segment):
        return [seg.start, seg.end]
    n = max(2, math.ceil(abs(seg.turn_deg) / step_deg) + 1)
    return [seg.point_at(seg.length_m * i / (n - 1)) for i in range(n)]


def to_nav_plan(
    path: Path,
    mission_id: str,
    stamp: float,
    origin_lat_deg: float | None = None,
    origin_lon_deg: float | None = None,
) -> NavPlan:
    """The path as a nav/plan message: each segment as points (arcs every 5 deg)."""
    segments = [
        PlanSegment(kind=seg.kind.value, points=_segment_points(seg), row=seg.row) for seg in path.segments
    ]
    return NavPlan(
        stamp=stamp,
        mission_id=mission_id,
        segments=segments,
        origin_lat_deg=origin_lat_deg,
        origin_lon_deg=origin_lon_deg,
    )
