"""Path-tracking controllers: pure classes, ``update(TrackingInput, now) -> SteerOutput``.

Output conventions (docs/navigation.md, "Controllers"), as SteerRequest carries them:

* Wheeled: ``angle_deg`` is the bicycle (centre) steering angle, POSITIVE LEFT,
  about the rear-axle centre (the control point): curvature = tan(angle) / L.
* Tracked: ``angle_deg`` is the desired heading change, POSITIVE LEFT
  (counter-clockwise). The orchard paper sends psi2 = psi1 + dpsi with psi
  clockwise from north; in rowpilot's sign a left change LOWERS the compass
  heading: target compass heading = current heading - angle_deg.
* ``rate_radps``: wheeled, the wheel angular speed to move at (the ECU's
  0.157..0.576 rad/s, docs/paper-wheeled-steering.md); tracked, the turn rate the steering
  controller should use. Both come from one rule, :class:`RateLimits`.

Every controller has a frozen ``params`` dataclass, ``reset()`` and
``update(inp, now)``; :func:`make_controller` builds one by registry name.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.paths import (
    ArcSegment,
    Path,
    PathProjection,
    PathSegment,
    Segment,
    SegmentKind,
    heading_to_math_rad,
    wrap_rad,
)
from rowpilot.services.runtime.config import VehicleConfig
from rowpilot.services.runtime.errors import ServiceError

__all__ = [
    "CONTROLLERS",
    "Controller",
    "ControllerError",
    "PaperPursuit",
    "PaperPursuitParams",
    "PurePursuit",
    "PurePursuitParams",
    "RateLimits",
    "RowpilotController",
    "RowpilotParams",
    "Stanley",
    "StanleyParams",
    "SteerOutput",
    "TrackingInput",
    "VehicleModel",
    "corner_fillet",
    "make_controller",
    "paper_heading_change",
]

_HALF_PI = math.pi / 2.0


class ControllerError(ServiceError):
    """Unknown controller, parameters of the wrong type, or a vehicle it cannot steer."""


# -- vehicle, inputs, outputs -------------------------------------------------------


@dataclass(frozen=True)
class VehicleModel:
    """What a controller needs to know of the vehicle.

    ``max_angle_deg``: wheeled, the largest bicycle angle; tracked, the largest
    heading change per request (the paper's geometry tops out at 90 deg).
    ``turn_radius_m``: the tightest turn of the control point (tracked: the
    fixed pivot radius R = L / 2 = 0.5 m, docs/paper-orchard-navigation.md "Vehicle").
    """

    kind: VehicleKind
    wheelbase_m: float = 2.8
    max_angle_deg: float = 40.0
    turn_radius_m: float = 4.5

    @classmethod
    def default(cls, kind: VehicleKind) -> VehicleModel:
        if VehicleKind(kind) is VehicleKind.TRACKED:
            return cls(VehicleKind.TRACKED, wheelbase_m=0.0, max_angle_deg=90.0, turn_radius_m=0.5)
        return cls(VehicleKind.WHEELED)

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> VehicleModel:
        if cfg.kind is VehicleKind.TRACKED:
            return cls(VehicleKind.TRACKED, 0.0, 90.0, cfg.tracked.track_distance_m / 2.0)
        w = cfg.wheeled
        return cls(VehicleKind.WHEELED, w.wheelbase_m, w.max_wheel_angle_deg, w.min_turn_radius_m)

    @property
    def max_curvature_1pm(self) -> float:
        """What the chassis can do: tracked 1 / R, wheeled tan(max angle) / L.

        (A wheeled plan's ``min_turn_radius_m`` is a planning margin above the
        steering limit; the controller may use the rest to correct errors.)
        """
        if self.kind is VehicleKind.TRACKED:
            return 1.0 / self.turn_radius_m
        return math.tan(math.radians(self.max_angle_deg)) / self.wheelbase_m


@dataclass(frozen=True)
class RateLimits:
    """rate = clamp(gain * |angle change|, min, max).

    The angle change is, wheeled, the distance from where the wheel is expected
    to be (the ECU ramps towards each target at the commanded rate: the estimate
    follows that ramp, ``period_s`` per request) to the new target, so the wheel
    gets there in about 1 / gain s; tracked, the heading change itself.

    (Before the lockstep fit the wheeled change was the step of the request since the last
    one: a turn entry asked 31 deg once at the top rate, then crept towards it at
    the slowest 0.157 rad/s as the later requests changed little, and the tractor
    ran 2 m wide of its 4.5 m U-turns at 8 km/h.)
    """

    min_radps: float
    max_radps: float
    gain_1ps: float
    period_s: float = 0.1  # the request period (GNSS 10 Hz)

    @classmethod
    def for_kind(cls, kind: VehicleKind) -> RateLimits:
        if VehicleKind(kind) is VehicleKind.TRACKED:
            return cls(0.1, 1.0, 2.0)
        # The ECU's Data[7] range (docs/paper-wheeled-steering.md, CAN protocol).
        return cls(0.157, 0.576, 4.0)

    def rate(self, change_rad: float) -> float:
        return min(max(self.gain_1ps * abs(change_rad), self.min_radps), self.max_radps)


@dataclass(frozen=True)
class TrackingInput:
    """One control cycle's input: control-point pose, speed and the path projection.

    ``yaw_rate_dps`` is positive LEFT (counter-clockwise), like every signed
    angle here. ``fix_age_s``: how old the position is at ``now``.
    """

    east_m: float
    north_m: float
    heading_deg: float
    speed_mps: float
    projection: PathProjection
    path: Path
    vehicle_kind: VehicleKind
    yaw_rate_dps: float = 0.0
    fix_age_s: float = 0.0

    @property
    def angle_rad(self) -> float:
        return heading_to_math_rad(self.heading_deg)

    @property
    def xte_m(self) -> float:
        return self.projection.xte_m

    @property
    def heading_error_deg(self) -> float:
        """+ when the vehicle points left of the path."""
        return self.projection.heading_error_deg(self.heading_deg)

    def curvature_ahead_1pm(self, distance_m: float) -> float:
        return self.path.curvature_at(self.projection.s_m + distance_m)

    def lookahead_point(self, distance_m: float) -> tuple[float, float]:
        """The path point ``distance_m`` further along the path than the projection."""
        return self.path.point_at(self.projection.s_m + distance_m)


@dataclass(frozen=True)
class SteerOutput:
    angle_deg: float  # wheeled: bicycle angle; tracked: heading change; + left
    rate_radps: float
    curvature_1pm: float | None = None  # the curvature asked of the vehicle, + left
    lookahead_m: float | None = None
    goal_east_m: float | None = None
    goal_north_m: float | None = None


# -- base -----------------------------------------------------------------------------


class Controller:
    """Base: clamps the angle, derives the rate, remembers the last angle."""

    name: ClassVar[str] = ""
    kinds: ClassVar[frozenset[VehicleKind]] = frozenset(VehicleKind)
    params_type: ClassVar[type] = object

    def __init__(self, vehicle: VehicleModel, params: Any = None) -> None:
        if vehicle.kind not in self.kinds:
            raise ControllerError(f"controller {self.name!r} cannot steer a {vehicle.kind.value} vehicle")
        if params is None:
            params = self.default_params(vehicle)
        if not isinstance(params, self.params_type):
            raise ControllerError(
                f"controller {self.name!r} takes {self.params_type.__name__}, got {type(params).__name__}"
            )
        self.vehicle = vehicle
        self.params = params
        self._last_angle_rad = 0.0
        self._wheel_est_rad = 0.0  # wheeled: where the ECU's ramp should have the wheel

    @classmethod
    def default_params(cls, vehicle: VehicleModel) -> Any:
        raise NotImplementedError

    def reset(self) -> None:
        self._last_angle_rad = 0.0
        self._wheel_est_rad = 0.0

    def update(self, inp: TrackingInput, now: float) -> SteerOutput:
        raise NotImplementedError

    @property
    def _tracked(self) -> bool:
        return self.vehicle.kind is VehicleKind.TRACKED

    def _finish(
        self,
        angle_rad: float,
        rate: RateLimits,
        curvature_1pm: float | None,
        lookahead_m: float | None = None,
        goal: tuple[float, float] | None = None,
    ) -> SteerOutput:
        limit = math.radians(self.vehicle.max_angle_deg)
        angle = min(max(angle_rad, -limit), limit)
        self._last_angle_rad = angle
        if self._tracked:
            rate_radps = rate.rate(abs(angle))
        else:
            rate_radps = rate.rate(abs(angle - self._wheel_est_rad))
            step = rate_radps * rate.period_s
            self._wheel_est_rad += min(max(angle - self._wheel_est_rad, -step), step)
        return SteerOutput(
            angle_deg=math.degrees(angle),
            rate_radps=rate_radps,
            curvature_1pm=curvature_1pm,
            lookahead_m=lookahead_m,
            goal_east_m=None if goal is None else goal[0],
            goal_north_m=None if goal is None else goal[1],
        )

    def _angle_for_curvature(self, curvature_1pm: float) -> float:
        """Wheeled only: bicycle angle delta = atan(L kappa)."""
        return math.atan(self.vehicle.wheelbase_m * curvature_1pm)


@dataclass(frozen=True)
class _Line:
    """A straight reference line; ``ahead`` when it is the next segment's (a corner is near)."""

    east_m: float
    north_m: float
    angle_rad: float
    ahead: bool


def _reference_line(path: Path, proj: PathProjection, turn_radius_m: float) -> _Line:
    """The straight line to steer for.

    Normally the tangent at the projection. Before a corner (a heading jump at
    the join with the next segment), the next segment's line once the vehicle
    is within R tan(|corner| / 2) of the corner: an arc of radius R tangent to
    both lines starts there, so a vehicle turning on R (the tracked pivot)
    starts its turn in time instead of overshooting the corner.
    """
    i = proj.segment_index
    if i + 1 < len(path.segments):
        seg, nxt = path.segments[i], path.segments[i + 1]
        corner = wrap_rad(nxt.angle_at(0.0) - seg.angle_at(seg.length_m))
        if abs(corner) > math.radians(1.0):
            start_turn_m = turn_radius_m * math.tan(min(abs(corner), math.radians(150.0)) / 2.0)
            if proj.distance_to_segment_end_m <= start_turn_m + 1e-9:
                x, y = nxt.point_at(0.0)
                return _Line(x, y, nxt.angle_at(0.0), ahead=True)
    return _Line(proj.east_m, proj.north_m, proj.path_angle_rad, ahead=False)


def _to_line_frame(east_m: float, north_m: float, angle_rad: float, line: _Line) -> tuple[float, float, float]:
    """(along, lateral + left, heading relative to the line) of a pose."""
    dx, dy = east_m - line.east_m, north_m - line.north_m
    c, s = math.cos(line.angle_rad), math.sin(line.angle_rad)
    return dx * c + dy * s, -dx * s + dy * c, wrap_rad(angle_rad - line.angle_rad)


# -- the orchard paper's pursuit --------------------------------------------------------


@dataclass(frozen=True)
class PaperPursuitParams:
    turn_radius_m: float = 0.5  # R = L / 2, the pivot radius (docs/paper-orchard-navigation.md)
    max_heading_change_deg: float = 90.0
    rate: RateLimits = field(default_factory=lambda: RateLimits.for_kind(VehicleKind.TRACKED))


def paper_heading_change(lateral_m: float, heading_rad: float, radius_m: float) -> tuple[float, tuple[float, float] | None]:
    """The paper's heading change in the path frame: (dpsi_rad + left, goal P or None).

    Path AB is the x axis; the vehicle at C = (0, lateral_m) heading
    ``heading_rad`` relative to AB (+ left). The vehicle can only go straight or
    turn on radius R, so its next arc is one of two circles through C, centre
    O = C + sigma R (-sin e, cos e) (sigma = +1 left, -1 right). The goal point P
    is where that circle meets AB, first reached going forward and within half a
    turn; of the candidates, the one arriving most nearly along AB (then the
    shorter arc) is taken. dpsi = sigma * (arc angle C -> P).

    If neither circle reaches AB the vehicle is more than an arc away: it turns
    to head straight at the line (dpsi = -sign(lateral) 90 deg - e), which is
    zero when already heading at it.
    """
    y, e, r = lateral_m, heading_rad, radius_m
    if abs(y) < 1e-12 and abs(e) < 1e-12:
        return 0.0, (0.0, 0.0)
    best: tuple[tuple[float, float, bool], float, tuple[float, float]] | None = None
    for sigma in (1.0, -1.0):
        ox, oy = -sigma * r * math.sin(e), y + sigma * r * math.cos(e)
        sin_phi = -oy / r
        if abs(sin_phi) > 1.0:
            continue
        phi_c = e - sigma * _HALF_PI  # angle of C seen from O
        for phi in (math.asin(sin_phi), math.pi - math.asin(sin_phi)):
            theta = (sigma * (phi - phi_c)) % (2.0 * math.pi)
            if theta < 1e-9 or theta > math.pi + 1e-9:
                continue  # C itself, or more than half a turn away
            arrival = abs(wrap_rad(e + sigma * theta))
            key = (round(arrival, 9), theta, sigma != -math.copysign(1.0, e))
            if best is None or key < best[0]:
                best = (key, sigma * theta, (ox + r * math.cos(phi), 0.0))
    if best is None:
        return wrap_rad(-math.copysign(_HALF_PI, y) - e), None
    return best[1], best[2]


class PaperPursuit(Controller):
    """The orchard sprayer's pure pursuit on its fixed turn radius.

    Source: Xiong B. et al., "Navigation Control System for Orchard Spraying
    Machine Based on Beidou Navigation Satellite System", Trans. CSAM 2017,
    48(2): 45-50 (docs/paper-orchard-navigation.md, "Navigation controller"): from C and
    psi the centre O of the arc is known; with the fixed radius 0.5 m the goal
    point P on AB follows, hence dpsi. Our reading of that sentence is
    :func:`paper_heading_change`; before a corner of the plan the next segment
    is the line AB (:func:`_reference_line`). Tracked vehicles only: the law
    presumes steering by pivoting on one radius.
    """

    name = "paper-pursuit"
    kinds = frozenset({VehicleKind.TRACKED})
    params_type = PaperPursuitParams

    @classmethod
    def default_params(cls, vehicle: VehicleModel) -> PaperPursuitParams:
        return PaperPursuitParams(turn_radius_m=vehicle.turn_radius_m)

    def update(self, inp: TrackingInput, now: float) -> SteerOutput:
        p: PaperPursuitParams = self.params
        line = _reference_line(inp.path, inp.projection, p.turn_radius_m)
        along, lateral, rel = _to_line_frame(inp.east_m, inp.north_m, inp.angle_rad, line)
        dpsi, goal = paper_heading_change(lateral, rel, p.turn_radius_m)
        limit = math.radians(p.max_heading_change_deg)
        dpsi = min(max(dpsi, -limit), limit)
        curvature = 0.0 if dpsi == 0.0 else math.copysign(1.0 / p.turn_radius_m, dpsi)
        world_goal = None
        if goal is not None:
            # paper_heading_change puts C at x = 0; P is goal[0] further along AB.
            x = along + goal[0]
            world_goal = (line.east_m + x * math.cos(line.angle_rad), line.north_m + x * math.sin(line.angle_rad))
        return self._finish(dpsi, p.rate, curvature, None, world_goal)


# -- pure pursuit ---------------------------------------------------------------------


@dataclass(frozen=True)
class PurePursuitParams:
    """Ld = clamp(gain * v + base, min, max)."""

    lookahead_gain_s: float = 1.0
    lookahead_base_m: float = 2.0
    lookahead_min_m: float = 2.0
    lookahead_max_m: float = 10.0
    rate: RateLimits = field(default_factory=lambda: RateLimits.for_kind(VehicleKind.WHEELED))

    def lookahead_m(self, speed_mps: float) -> float:
        raw = self.lookahead_gain_s * abs(speed_mps) + self.lookahead_base_m
        return min(max(raw, self.lookahead_min_m), self.lookahead_max_m)


class PurePursuit(Controller):
    """Pure pursuit with a speed-scheduled look-ahead.

    Sources: Coulter R. C., "Implementation of the Pure Pursuit Path Tracking
    Algorithm", CMU-RI-TR-92-01, 1992 (kappa = 2 sin(alpha) / l); the
    look-ahead Ld = clamp(k v + Ld0, min, max) as in AgOpenGPS's goal point and
    nav2's Regulated Pure Pursuit (Macenski et al. 2023). The goal G lies on the
    path sqrt(Ld^2 - xte^2) beyond the projection, i.e. at distance Ld from the
    vehicle on a straight line, and is found along the path from the current
    segment, never on a neighbouring row. alpha = bearing of G relative to the
    heading (+ left), l = |CG| (= Ld on a straight line).

    Wheeled: delta = atan(L kappa). Tracked: the heading change is alpha (turn to
    face the goal point), which the heading loop then holds.
    """

    name = "pure-pursuit"
    params_type = PurePursuitParams

    @classmethod
    def default_params(cls, vehicle: VehicleModel) -> PurePursuitParams:
        if vehicle.kind is VehicleKind.TRACKED:
            return PurePursuitParams(1.0, 1.0, 1.0, 4.0, RateLimits.for_kind(VehicleKind.TRACKED))
        return PurePursuitParams()

    def update(self, inp: TrackingInput, now: float) -> SteerOutput:
        p: PurePursuitParams = self.params
        ld = p.lookahead_m(inp.speed_mps)
        along = math.sqrt(max(ld * ld - inp.xte_m * inp.xte_m, 0.0))
        gx, gy = inp.lookahead_point(along)
        dx, dy = gx - inp.east_m, gy - inp.north_m
        dist = math.hypot(dx, dy)
        alpha = 0.0 if dist < 1e-9 else wrap_rad(math.atan2(dy, dx) - inp.angle_rad)
        curvature = 0.0 if dist < 1e-9 else 2.0 * math.sin(alpha) / dist
        angle = alpha if self._tracked else self._angle_for_curvature(curvature)
        return self._finish(angle, p.rate, curvature, ld, (gx, gy))


# -- Stanley ----------------------------------------------------------------------------


@dataclass(frozen=True)
class StanleyParams:
    """delta = -(psi_e + atan(k e / (k_soft + v))), e at the front axle."""

    gain_1ps: float = 2.5
    softening_mps: float = 1.0
    front_offset_m: float = 2.8  # control point -> front axle (the wheelbase)
    rate: RateLimits = field(default_factory=lambda: RateLimits.for_kind(VehicleKind.WHEELED))


class Stanley(Controller):
    """Stanley's steering law.

    Source: Hoffmann G. M., Tomlin C. J., Montemerlo M., Thrun S., "Autonomous
    Automobile Trajectory Tracking for Off-Road Driving: Controller Design,
    Experimental Validation and Racing", American Control Conference 2007:
    delta = psi + arctan(k e / (k_soft + v)), psi the path heading relative to
    the vehicle and e the front axle's cross-track error, signed to steer back.
    In rowpilot's signs (xte and heading error + left, steering + left) that is
    delta = -(psi_e + atan(k xte_front / (k_soft + v))). The paper's yaw-rate
    and steering damping terms are left out (the ECU closes the wheel loop).

    Tracked: the same angle as the heading change, measured at the control
    point (front_offset_m = 0).
    """

    name = "stanley"
    params_type = StanleyParams

    @classmethod
    def default_params(cls, vehicle: VehicleModel) -> StanleyParams:
        if vehicle.kind is VehicleKind.TRACKED:
            return StanleyParams(2.5, 0.5, 0.0, RateLimits.for_kind(VehicleKind.TRACKED))
        return StanleyParams(front_offset_m=vehicle.wheelbase_m)

    def update(self, inp: TrackingInput, now: float) -> SteerOutput:
        p: StanleyParams = self.params
        theta = inp.angle_rad
        fx = inp.east_m + p.front_offset_m * math.cos(theta)
        fy = inp.north_m + p.front_offset_m * math.sin(theta)
        front = inp.path.project(fx, fy, inp.projection.segment_index) if p.front_offset_m else inp.projection
        heading_error = math.radians(front.heading_error_deg(inp.heading_deg))
        v = abs(inp.speed_mps)
        angle = -(heading_error + math.atan(p.gain_1ps * front.xte_m / (p.softening_mps + v)))
        curvature = None if self._tracked else math.tan(angle) / self.vehicle.wheelbase_m
        return self._finish(angle, p.rate, curvature, None, (front.east_m, front.north_m))


# -- rowpilot -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RowpilotParams:
    """Gains and the known latencies; every number meant to be tuned from logs.

    The closed loop in distance travelled s is e'' + (2 zeta / lam) e' + e / lam^2 = 0
    with lam = max(lam_min, v * lam_time): a distance constant that grows with
    speed keeps the lateral response at about lam_time seconds.
    """

    latency_s: float = 0.15  # beyond the fix age: receiver output (< 25 ms) + actuator response
    distance_min_m: float = 2.0
    distance_time_s: float = 0.8  # wheeled; 1.2 before the lockstep fit (lockstep: 8 km/h passes 0.06 -> 0.05 m)
    damping: float = 0.9
    preview_s: float = 0.5  # curvature feed-forward taken this far ahead (the steering's travel time)
    corner_radius_factor: float = 1.2  # corners are rounded at this times the vehicle's turn radius
    integral_distance_m: float = 25.0  # the integral's distance constant; 0 = no integral
    integral_limit_m: float = 0.3  # largest lateral bias the integral may cancel
    integral_zone_m: float = 0.3  # integrate only while |xte| is below
    integral_heading_zone_deg: float = 3.0  # ... and |heading error| (near steady tracking)
    heading_loop_time_s: float = 0.15  # tracked: the heading loop's lag, 2 zeta / wn (curvature lead)
    min_cos_heading: float = 0.25
    rate: RateLimits = field(default_factory=lambda: RateLimits.for_kind(VehicleKind.WHEELED))


def corner_fillet(path: Path, proj: PathProjection, radius_m: float) -> ArcSegment | None:
    """The arc that rounds the corner next to the projection, or None.

    A join of two straight segments with a heading jump (the tracked plan's
    pivots, a waypoint polyline's vertices) cannot be followed exactly by a
    vehicle of finite turn radius. Within d = R tan(|corner| / 2) of the corner,
    on either side of it, the reference is the arc of radius R tangent to both
    lines (d limited to half the shorter segment, R shrunk to match).
    """
    i = proj.segment_index
    segments = path.segments
    if i > 0:  # the corner just passed (the navigator switches at the bisector)
        arc = _fillet(segments[i - 1], segments[i], radius_m, proj.local_s_m)
        if arc is not None:
            return arc
    if i + 1 < len(segments):
        return _fillet(segments[i], segments[i + 1], radius_m, proj.distance_to_segment_end_m)
    return None


def _fillet(first: PathSegment, second: PathSegment, radius_m: float, distance_m: float) -> ArcSegment | None:
    """The rounding arc of the join first -> second if ``distance_m`` from it is within reach."""
    if not (isinstance(first, Segment) and isinstance(second, Segment)):
        return None
    corner = wrap_rad(second.angle_at(0.0) - first.angle_at(0.0))
    if abs(corner) < math.radians(1.0) or abs(corner) > math.radians(170.0):
        return None
    half_tan = math.tan(abs(corner) / 2.0)
    reach = min(radius_m * half_tan, 0.5 * first.length_m, 0.5 * second.length_m)
    if not 0.0 <= distance_m <= reach + 1e-9:
        return None
    start = first.point_at(first.length_m - reach)
    return ArcSegment.from_start(start[0], start[1], first.heading_deg, reach / half_tan, math.degrees(corner),
                                 first.kind, first.row)


class RowpilotController(Controller):
    """Rowpilot's law: exact linearisation of the kinematic model, with latency
    prediction, curvature feed-forward, rounded corners and an integral.

    1. Latency: the fix is ``fix_age_s`` old and the actuator answers
       ``latency_s`` later, so the pose is predicted forward by their sum with
       the current speed and yaw rate (mid-point arc).
    2. The predicted pose is projected onto the path; near a corner between two
       straight segments onto the arc rounding it (:func:`corner_fillet`, radius
       ``corner_radius_factor`` times the vehicle's turn radius, which leaves
       the feedback some curvature in hand).
    3. Path-frame kinematics, s the distance travelled, e lateral (+ left), h the
       heading error, c the path curvature: de/ds = sin h,
       dh/ds = kappa - c cos h / (1 - c e). Taking z = sin h as the second state,
       dz/ds = cos h (kappa - c cos h / (1 - c e)); asking
       dz/ds = -(2 zeta / lam) z - (e + I / L_i) / lam^2 gives
       kappa = c cos h / (1 - c e) - ((2 zeta / lam) sin h + (e + I / L_i) / lam^2) / cos h.
       The first term is the curvature feed-forward, with c taken ``preview_s``
       ahead so that the steering is on its way when the curvature changes.
       This follows the exact linearisation used for RTK-guided tractors by
       Thuilot B., Cariou C., Martinet P., Berducat M., "Automatic Guidance of a
       Farm Tractor Relying on a Single CP-DGPS", Autonomous Robots 13 (2002) 53-71.
    4. Integral I = integral of e ds (side slope, crab): only on row segments,
       while |e| < integral_zone_m, |h| < integral_heading_zone_deg and the
       command is not saturated (conditional integration, the anti-windup:
       nothing is learnt while converging from an offset), clamped to
       |I / L_i| <= integral_limit_m. It is kept as a world-frame vector along
       the path's left normal, so a downhill drift learnt on one row is applied
       with the right sign on the next row driven the other way.
    5. Output: wheeled delta = atan(L kappa). Tracked: a cascade on the heading
       (:meth:`_tracked_heading_change`): the steering service holds the heading
       each request names, inside its PID's dead band, so the request is the
       change to the line-of-sight heading error, dpsi = -atan(e / lam) - h plus
       the lead c v T_h on curves (docs/navigation.md, "rowpilot" 6; the earlier
       turn-rate request fell inside the dead band and limit-cycled +-15 cm).
    """

    name = "rowpilot"
    params_type = RowpilotParams

    def __init__(self, vehicle: VehicleModel, params: RowpilotParams | None = None) -> None:
        super().__init__(vehicle, params)
        self._integral_vec = (0.0, 0.0)
        self._last_now: float | None = None

    @classmethod
    def default_params(cls, vehicle: VehicleModel) -> RowpilotParams:
        if vehicle.kind is VehicleKind.TRACKED:
            # Tuned in the lockstep simulator (docs/navigation.md, "rowpilot, tracked"): a
            # short line-of-sight distance (0.4 m, 0.4 s) because the heading loop, not
            # the chassis, sets the bandwidth; 0.05 s of latency beyond the fix age.
            return RowpilotParams(
                latency_s=0.05, distance_min_m=0.4, distance_time_s=0.4, preview_s=0.0,
                rate=RateLimits.for_kind(VehicleKind.TRACKED),
            )
        return RowpilotParams()

    def reset(self) -> None:
        super().reset()
        self._integral_vec = (0.0, 0.0)
        self._last_now = None

    def predict(self, inp: TrackingInput) -> tuple[float, float, float]:
        """(east, north, math angle) after fix age + latency at the current speed and yaw rate."""
        p: RowpilotParams = self.params
        tau = min(max(inp.fix_age_s + p.latency_s, 0.0), 1.0)
        omega = math.radians(inp.yaw_rate_dps)
        mid = inp.angle_rad + 0.5 * omega * tau
        dist = inp.speed_mps * tau
        return (inp.east_m + dist * math.cos(mid), inp.north_m + dist * math.sin(mid), inp.angle_rad + omega * tau)

    def update(self, inp: TrackingInput, now: float) -> SteerOutput:
        p: RowpilotParams = self.params
        dt = 0.0 if self._last_now is None else min(max(now - self._last_now, 0.0), 0.5)
        self._last_now = now
        v = abs(inp.speed_mps)
        px, py, pa = self.predict(inp)
        proj = inp.path.project(px, py, inp.projection.segment_index)
        fillet = corner_fillet(inp.path, proj, p.corner_radius_factor * self.vehicle.turn_radius_m)
        if fillet is not None:
            s_local, e = fillet.local_projection(px, py)
            path_angle = fillet.angle_at(s_local)
            c = fillet.curvature_1pm
        else:
            e, path_angle = proj.xte_m, proj.path_angle_rad
            c = inp.path.curvature_at(proj.s_m + v * p.preview_s) if p.preview_s > 0.0 else proj.curvature_1pm
        h = wrap_rad(pa - path_angle)
        # The integral lives along the path's left normal (world frame).
        nx, ny = -math.sin(path_angle), math.cos(path_angle)
        on_row = proj.kind is SegmentKind.ROW and fillet is None
        integral = self._integral_vec[0] * nx + self._integral_vec[1] * ny if on_row else 0.0

        lam = max(p.distance_min_m, v * p.distance_time_s)
        bias = integral / p.integral_distance_m if p.integral_distance_m > 0.0 else 0.0
        limit = self.vehicle.max_curvature_1pm
        if self._tracked:
            dpsi, kappa = self._tracked_heading_change(e + bias, h, c, v, lam)
            saturated = abs(dpsi) >= math.radians(self.vehicle.max_angle_deg)
        else:
            cos_h = max(math.cos(h), p.min_cos_heading)
            feed_forward = c * math.cos(h) / max(1.0 - c * e, 0.1)
            kappa = feed_forward - ((2.0 * p.damping / lam) * math.sin(h) + (e + bias) / lam**2) / cos_h
            saturated = abs(kappa) > limit
            kappa = min(max(kappa, -limit), limit)

        steady = abs(e) < p.integral_zone_m and abs(h) < math.radians(p.integral_heading_zone_deg)
        if on_row and p.integral_distance_m > 0.0 and not saturated and steady:
            cap = p.integral_limit_m * p.integral_distance_m
            integral = min(max(integral + e * v * dt, -cap), cap)
            self._integral_vec = (integral * nx, integral * ny)

        angle = dpsi if self._tracked else self._angle_for_curvature(kappa)
        return self._finish(angle, p.rate, kappa, lam, (px, py))

    def _tracked_heading_change(self, e_m: float, h_rad: float, c_1pm: float, v_mps: float,
                                lam_m: float) -> tuple[float, float]:
        """Tracked: (heading change, the curvature it asks for).

        The steering service re-bases every request on the heading it measures
        then (psi_target = psi + dpsi) and its PID holds that heading, with a
        dead band: a request is a heading to hold, not a turn rate. So the law is
        a cascade on the heading error: the desired heading error is the
        line-of-sight one, h_d = -atan(e / lam) (de/ds = sin h -> e decays as
        exp(-s / lam) once the heading loop holds h_d), and dpsi = h_d - h. On a
        curved reference (the corner fillet) the path turns by c v T_h while the
        heading loop (lag T_h) catches up: that is added as a lead.
        """
        p: RowpilotParams = self.params
        desired = -math.atan2(e_m, lam_m)
        lead = c_1pm * v_mps * p.heading_loop_time_s
        dpsi = wrap_rad(desired - h_rad + lead)
        kappa = dpsi / max(v_mps * p.heading_loop_time_s, 1e-3)  # turned by dpsi within T_h
        limit = self.vehicle.max_curvature_1pm
        return dpsi, min(max(kappa, -limit), limit)

    @property
    def integral_m2(self) -> tuple[float, float]:
        """The integral as a world-frame (east, north) vector, m^2 (for logs and tests)."""
        return self._integral_vec


# -- registry -----------------------------------------------------------------------------

CONTROLLERS: Mapping[str, type[Controller]] = MappingProxyType(
    {
        PaperPursuit.name: PaperPursuit,
        PurePursuit.name: PurePursuit,
        Stanley.name: Stanley,
        RowpilotController.name: RowpilotController,
    }
)


def make_controller(
    name: str,
    vehicle_kind: VehicleKind,
    vehicle: VehicleModel | None = None,
    params: Any = None,
) -> Controller:
    """Build the controller registered as ``name`` for a vehicle.

    ``vehicle`` defaults to :meth:`VehicleModel.default` for the kind; ``params``
    to the controller's defaults for that vehicle.
    """
    cls = CONTROLLERS.get(name)
    if cls is None:
        raise ControllerError(f"unknown controller {name!r} (known: {', '.join(sorted(CONTROLLERS))})")
    kind = VehicleKind(vehicle_kind)
    vehicle = vehicle if vehicle is not None else VehicleModel.default(kind)
    if vehicle.kind is not kind:
        raise ControllerError(f"vehicle model is {vehicle.kind.value}, asked for {kind.value}")
    return cls(vehicle, params)

