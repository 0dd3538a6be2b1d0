"""Turn and transit shapes for coverage routes, as navigator path segments.

* Between two swaths driven in opposite directions (a headland turn), from the
  end pose of one to the start pose of the next, lateral distance d:

  - tracked (pivot): lead-out ``pivot_offset_m`` beyond the farther swath end,
    a ~90 deg pivot, the headland link, a ~90 deg pivot, the lead-in (the
    orchard paper's turn, docs/navigation.md "Plan shapes");
  - wheeled, d >= 2 r: U-turn (quarter arc, straight d - 2 r, quarter arc);
  - wheeled, d < 2 r: omega (turn away by beta, loop 180 + 2 beta, turn away by
    beta; cos beta = (d + 2 r) / (4 r)).

  Swath ends need not be level (an oblique field edge): the nearer end is
  extended straight (non-working) so that the turn starts level with the farther.
  ``smooth_m`` > 0 (wheeled) replaces each arc's curvature step by a ramp: the
  arc is split into a chain of arcs whose curvature grows in steps over
  ``smooth_m`` of travel at each end (a clothoid approximated by constant-curvature
  pieces, so the navigator's feed-forward sees a staircase, not a jump).
* Transits (from one cell, ring or swath to a pose anywhere): the shortest
  Dubins path (Dubins 1957: LSL, RSR, LSR, RSL, RLR, LRL) of radius r.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass

from rowpilot.services.navigator.paths import ArcSegment, PathSegment, Segment, SegmentKind
from rowpilot.protocol.angles import heading_to_math_rad, math_rad_to_heading_deg

__all__ = ["Builder", "TurnKind", "dubins", "swath_turn", "turn_length"]

TWO_PI = 2.0 * math.pi
_EPS = 1e-6


class TurnKind(str, enum.Enum):
    PIVOT = "pivot"
    U_TURN = "u-turn"
    OMEGA = "omega"


@dataclass
class Builder:
    """Appends segments from a moving pose (math angle, rad CCW from east)."""

    x: float
    y: float
    a: float
    segments: list[PathSegment]

    @classmethod
    def at(cls, x: float, y: float, a: float) -> Builder:
        return cls(x, y, a, [])

    def line(self, length: float, kind: SegmentKind = SegmentKind.HEADLAND, row: int | None = None) -> None:
        if length < 1e-4:
            return
        x, y = self.x + length * math.cos(self.a), self.y + length * math.sin(self.a)
        self.segments.append(Segment(self.x, self.y, x, y, kind, row))
        self.x, self.y = x, y

    def line_to(self, x: float, y: float, kind: SegmentKind = SegmentKind.HEADLAND, row: int | None = None) -> None:
        if math.hypot(x - self.x, y - self.y) < 1e-4:
            self.x, self.y = x, y
            return
        self.segments.append(Segment(self.x, self.y, x, y, kind, row))
        self.a = math.atan2(y - self.y, x - self.x)
        self.x, self.y = x, y

    def arc(self, radius: float, turn: float, kind: SegmentKind = SegmentKind.TURN, smooth_m: float = 0.0) -> None:
        """Turn by ``turn`` rad (+ left) on ``radius``; ``smooth_m``: curvature ramps at both ends."""
        if abs(turn) < 1e-9:
            return
        for r, t in _ramped(radius, turn, smooth_m):
            seg = ArcSegment.from_start(self.x, self.y, math_rad_to_heading_deg(self.a), r, math.degrees(t), kind)
            self.segments.append(seg)
            self.x, self.y = seg.end
            self.a += t

    def snap(self, x: float, y: float, a: float | None = None) -> None:
        """Arrive exactly (the turn's geometry lands on the target up to rounding)."""
        self.x, self.y = x, y
        if a is not None:
            self.a = a


def _ramped(radius: float, turn: float, smooth_m: float, steps: int = 4) -> list[tuple[float, float]]:
    """(radius, turn) pieces: the curvature steps up over ``smooth_m`` and down again.

    The pieces keep the total turn; the ramp pieces are wider (radius r * steps / k,
    k = 1..steps-1), so the chain is never tighter than ``radius``. The chain's end
    point differs from the single arc's; callers use it where that is acceptable
    (the turn's end is re-joined by a straight or a snap of a few cm).
    """
    length = radius * abs(turn)
    if smooth_m <= 0.0 or length < 2.5 * smooth_m:
        return [(radius, turn)]
    sign = 1.0 if turn > 0 else -1.0
    piece = smooth_m / steps
    ramp: list[tuple[float, float]] = []
    used = 0.0
    for k in range(1, steps):
        r = radius * steps / k
        ramp.append((r, sign * piece / r))
        used += piece / r
    middle = abs(turn) - 2.0 * used
    if middle <= 1e-6:
        return [(radius, turn)]
    return ramp + [(radius, sign * middle)] + list(reversed(ramp))


def _quarter_reach(radius: float, smooth_m: float) -> float:
    """How far sideways a (ramped) quarter turn of ``radius`` reaches."""
    b = Builder.at(0.0, 0.0, 0.0)
    b.arc(radius, math.pi / 2.0, SegmentKind.TURN, smooth_m)
    return abs(b.y)


def _mod(x: float) -> float:
    return x % TWO_PI


def _dubins_words(alpha: float, beta: float, d: float) -> list[tuple[str, tuple[float, float, float]]]:
    """Normalised Dubins words (Shkel and Lumelsky 2001): (letters, (t, p, q))."""
    sa, sb, ca, cb = math.sin(alpha), math.sin(beta), math.cos(alpha), math.cos(beta)
    cab = math.cos(alpha - beta)
    out = []
    p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)
    if p2 >= 0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        out.append(("LSL", (_mod(-alpha + tmp), math.sqrt(p2), _mod(beta - tmp))))
    p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)
    if p2 >= 0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        out.append(("RSR", (_mod(alpha - tmp), math.sqrt(p2), _mod(-beta + tmp))))
    p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        out.append(("LSR", (_mod(-alpha + tmp), p, _mod(-_mod(beta) + tmp))))
    p2 = -2 + d * d + 2 * cab - 2 * d * (sa + sb)
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        out.append(("RSL", (_mod(alpha - tmp), p, _mod(beta - tmp))))
    tmp = (6.0 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8.0
    if abs(tmp) <= 1.0:
        p = _mod(TWO_PI - math.acos(tmp))
        t = _mod(alpha - math.atan2(ca - cb, d - sa + sb) + p / 2.0)
        out.append(("RLR", (t, p, _mod(alpha - beta - t + p))))
    tmp = (6.0 - d * d + 2 * cab + 2 * d * (-sa + sb)) / 8.0
    if abs(tmp) <= 1.0:
        p = _mod(TWO_PI - math.acos(tmp))
        t = _mod(-alpha - math.atan2(ca - cb, d + sa - sb) + p / 2.0)
        out.append(("LRL", (t, p, _mod(_mod(beta) - alpha - t + p))))
    return out


def _simulate(x: float, y: float, a: float, r: float, word: str, lengths: tuple[float, float, float]):
    for letter, ln in zip(word, lengths):
        if letter == "S":
            x, y = x + ln * r * math.cos(a), y + ln * r * math.sin(a)
        else:
            s = 1.0 if letter == "L" else -1.0
            cx, cy = x - s * r * math.sin(a), y + s * r * math.cos(a)
            a2 = a + s * ln
            x, y = cx + s * r * math.sin(a2), cy - s * r * math.cos(a2)
            a = a2
    return x, y, a


def dubins(start: tuple[float, float, float], goal: tuple[float, float, float], radius: float,
           kind: SegmentKind = SegmentKind.HEADLAND) -> list[PathSegment]:
    """Shortest forward path of curvature <= 1/radius between two poses (math angles).

    Each candidate word is checked by driving it: only words that arrive within
    1 mm / 0.01 deg of the goal are kept (so a sign slip cannot produce a wrong path).
    """
    x0, y0, a0 = start
    x1, y1, a1 = goal
    dx, dy = x1 - x0, y1 - y0
    dist = math.hypot(dx, dy)
    phi = math.atan2(dy, dx) if dist > _EPS else 0.0
    d = dist / radius
    best = None
    for word, lengths in _dubins_words(_mod(a0 - phi), _mod(a1 - phi), d):
        # A full circle is no turn (equal poses give t or q = 2 pi up to rounding).
        lengths = tuple(0.0 if c != "S" and ln > TWO_PI - 1e-9 else ln for c, ln in zip(word, lengths))
        ex, ey, ea = _simulate(x0, y0, a0, radius, word, lengths)
        if math.hypot(ex - x1, ey - y1) > 1e-3 or abs(math.remainder(ea - a1, TWO_PI)) > 1e-4:
            continue
        total = sum(lengths) * radius
        if best is None or total < best[0]:
            best = (total, word, lengths)
    b = Builder.at(x0, y0, a0)
    if best is None:  # pragma: no cover - some word always exists between two poses
        b.line_to(x1, y1, kind)
        return b.segments
    _, word, lengths = best
    for letter, ln in zip(word, lengths):
        if letter == "S":
            b.line(ln * radius, kind)
        elif ln > 1e-6:
            b.arc(radius, ln if letter == "L" else -ln, kind)
    return b.segments


def swath_turn(end: tuple[float, float], end_angle: float, start: tuple[float, float], kind: TurnKind,
               radius: float, pivot_offset_m: float = 2.0, smooth_m: float = 0.0,
               pivot_offsets: tuple[float, float] | None = None,
               reversal_gap_m: float = 0.0) -> list[PathSegment]:
    """Segments from the end of a swath (pose) to the start of the next, driven the other way.

    Pivot turns link the two lead-out points directly (along the headland, as the
    orchard paper's link runs along its headland), so ends that are not level need
    no extension; ``pivot_offsets`` (lead-out, lead-in) override ``pivot_offset_m``
    where the headland is shallower. ``reversal_gap_m``: a straight where an omega
    turn reverses its curvature (the wheels swing from lock to lock there; without
    it a wheeled vehicle at speed runs wide), :func:`omega_beta` keeps the turn
    landing on the next swath.
    """
    ux, uy = math.cos(end_angle), math.sin(end_angle)
    dx, dy = start[0] - end[0], start[1] - end[1]
    along = dx * ux + dy * uy
    lateral = ux * dy - uy * dx  # + when the next swath lies to the left
    side = 1.0 if lateral > 0.0 else -1.0
    w = abs(lateral)
    b = Builder.at(end[0], end[1], end_angle)
    if kind is TurnKind.PIVOT:
        out_m, in_m = pivot_offsets if pivot_offsets is not None else (pivot_offset_m, pivot_offset_m)
        b.line(out_m, SegmentKind.HEADLAND)
        b.line_to(start[0] + ux * in_m, start[1] + uy * in_m, SegmentKind.HEADLAND)
        b.line_to(*start, SegmentKind.HEADLAND)
        return b.segments
    b.line(max(along, 0.0), SegmentKind.HEADLAND)  # level with the farther end
    lead_in = max(-along, 0.0)
    t2 = (start[0] + ux * lead_in, start[1] + uy * lead_in)  # where the turn must arrive
    half = math.pi / 2.0
    if kind is TurnKind.PIVOT:
        b.line(pivot_offset_m, SegmentKind.HEADLAND)
        b.line_to(t2[0] + ux * pivot_offset_m, t2[1] + uy * pivot_offset_m, SegmentKind.HEADLAND)
        b.line_to(*t2, SegmentKind.HEADLAND)
    elif kind is TurnKind.U_TURN:
        # Ramped quarters (curvature in steps over smooth_m) reach a little further sideways
        # than r: the straight between them is shortened by as much, so the turn still lands.
        reach = _quarter_reach(radius, smooth_m)
        if w - 2.0 * reach < 0.0:
            smooth_m, reach = 0.0, radius
        b.arc(radius, side * half, SegmentKind.TURN, smooth_m)
        b.line(w - 2.0 * reach, SegmentKind.HEADLAND)
        b.arc(radius, side * half, SegmentKind.TURN, smooth_m)
    else:
        beta = omega_beta(w, radius, reversal_gap_m)
        b.arc(radius, -side * beta, SegmentKind.TURN, smooth_m)
        b.line(reversal_gap_m, SegmentKind.TURN)
        b.arc(radius, side * (math.pi + 2.0 * beta), SegmentKind.TURN, smooth_m)
        b.line(reversal_gap_m, SegmentKind.TURN)
        b.arc(radius, -side * beta, SegmentKind.TURN, smooth_m)
    if kind is not TurnKind.PIVOT:
        # Re-join the computed geometry and the lead-in exactly (ramped arcs end a few cm off).
        if math.hypot(b.x - t2[0], b.y - t2[1]) > 0.05:
            b.segments += dubins((b.x, b.y, b.a), (t2[0], t2[1], end_angle + math.pi), radius)
        b.snap(*t2, end_angle + math.pi)
    if lead_in > 1e-4:
        b.line_to(*start, SegmentKind.HEADLAND)
    return b.segments


def _omega_end(r: float, g: float, beta: float) -> tuple[float, float]:
    """(lateral, along) of an omega's end from a start at the origin heading +y, the next swath to
    the right: away (left) by beta, the gap, the loop right by 180 + 2 beta, the gap, left by beta."""
    x, y, _ = _simulate(0.0, 0.0, math.pi / 2.0, r, "LSRSL", (beta, g / r, math.pi + 2.0 * beta, g / r, beta))
    return x, y


@functools.lru_cache(maxsize=4096)
def omega_beta(lateral_m: float, radius_m: float, gap_m: float = 0.0) -> float:
    """The outward angle of an omega turn to a swath ``lateral_m`` away (< 2 r), with straights of
    ``gap_m`` at both curvature reversals: cos(beta) = (w + 2 r) / (4 r) without gaps, else by bisection."""
    w, r = abs(lateral_m), radius_m
    if gap_m <= 0.0:
        return math.acos(min(1.0, (w + 2.0 * r) / (4.0 * r)))
    lo, hi = 0.0, math.pi / 2.0  # the end's lateral offset shrinks as beta grows
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _omega_end(r, gap_m, mid)[0] > w:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def omega_depth(lateral_m: float, radius_m: float, gap_m: float = 0.0) -> float:
    """How far beyond the swath end an omega turn reaches."""
    beta = omega_beta(lateral_m, radius_m, gap_m)
    b = Builder.at(0.0, 0.0, math.pi / 2.0)
    b.arc(radius_m, beta)
    b.line(gap_m)
    # The loop's farthest point: its centre plus r along the swath direction.
    cx = b.x + radius_m * math.sin(b.a) * 1.0
    cy = b.y - radius_m * math.cos(b.a)
    return cy + radius_m


def turn_kind_for(lateral_m: float, radius_m: float, tracked: bool) -> TurnKind:
    if tracked:
        return TurnKind.PIVOT
    return TurnKind.U_TURN if abs(lateral_m) >= 2.0 * radius_m - 1e-9 else TurnKind.OMEGA


def turn_length(lateral_m: float, radius_m: float, kind: TurnKind, pivot_offset_m: float = 2.0,
                reversal_gap_m: float = 0.0) -> float:
    """Length of a level turn (no end extension) between swaths ``lateral_m`` apart."""
    w, r = abs(lateral_m), radius_m
    if kind is TurnKind.PIVOT:
        return 2.0 * pivot_offset_m + w
    if kind is TurnKind.U_TURN:
        return math.pi * r + (w - 2.0 * r)
    beta = omega_beta(w, r, reversal_gap_m)
    return r * (math.pi + 4.0 * beta) + 2.0 * reversal_gap_m


def heading_of(angle_rad: float) -> float:
    return math_rad_to_heading_deg(angle_rad)


def angle_of(heading_deg: float) -> float:
    return heading_to_math_rad(heading_deg)
