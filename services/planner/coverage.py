"""The coverage planner (pure: shapely geometry in, navigator path out).

From a :class:`~rowpilot.services.planner.boundary.Field` and a vehicle:

1. **Headlands.** ``n`` passes of the working width w inside the boundary and
   around every obstacle; n is at least what the turns need (their depth beyond
   the swath ends plus a margin), and grows by one if a turn would still leave
   the field. Pass k follows the boundary at (k + 1/2) w; for a wheeled vehicle
   its convex corners are rounded to the turn radius (a morphological opening).
2. **Swaths** parallel to a heading, inside the headlands: the field inside the
   headlands is cut into strips of width w; each strip piece is one swath,
   spanning the piece's extent (so the strips cover the inner area whole, and a
   swath never crosses an obstacle: an obstacle's headland is at least w wide,
   so it splits every strip it touches). The heading is given (AB) or searched
   (every ``angle_step_deg`` and every boundary edge's direction, refined around
   the best) for the fewest swaths (``objective="turns"``) or the shortest
   non-working distance (``objective="non-working"``, the full route of the best
   candidates).
3. **Cells.** Strip pieces are grouped by a boustrophedon decomposition: a piece
   continues its neighbour's cell only when each is the other's only neighbour
   (shared edge) across the strip line; otherwise (a hole, a concave bay) a new
   cell begins. Swaths in one cell are parallel and adjacent: they are driven
   in one pattern without leaving the cell.
4. **Route.** Per cell, serpentine or a skip pattern (skip s: swaths 0, s, 2s, ...
   then back through the next residue, ...), the one with the shortest turns
   (``pattern="auto"``): with w < 2 r, a skip of 2 replaces the omega turns by
   U-turns. Cells in nearest-first order, each entered from the end that is
   nearest; transits between cells are Dubins paths when they stay in the
   field, otherwise they follow a visibility graph of the field's drivable
   area. Headland passes are driven first or last.

The result is a :class:`CoveragePlan`: the navigator path (rows = swaths and
headland passes, numbered in driving order; turns and transits between),
geometry for the exports and the metrics.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import shapely
import shapely.ops
from shapely import affinity
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.curves import arc_chain
from rowpilot.services.navigator.paths import Path, PathSegment, Segment, SegmentKind
from rowpilot.services.planner.boundary import Field, _parts
from rowpilot.services.planner.turns import (Builder, TurnKind, _quarter_reach, dubins, omega_depth, swath_turn,
                                            turn_kind_for, turn_length)
from rowpilot.services.runtime.errors import ServiceError

__all__ = ["CoverageError", "CoveragePlan", "PlannerParams", "Swath", "VehicleSpec", "baseline_params",
           "plan_coverage"]

Pattern = Literal["auto", "serpentine", "skip"]
RING_SPACING_M = 0.5  # wheeled headland passes: arc-chain step
TRANSIT_RADIUS_FACTOR = 1.5  # wheeled transits: first tried on 1.5 x the minimum radius
_GRID = 1e-3  # overlay precision of the coverage metrics (GEOS drops slivers of touching strips without it)
Objective = Literal["turns", "non-working"]


class CoverageError(ServiceError):
    """A field and vehicle for which no coverage plan can be made (names why)."""


@dataclass(frozen=True)
class VehicleSpec:
    """What the planner needs of the vehicle (docs/planning.md)."""

    kind: VehicleKind
    working_width_m: float
    min_turn_radius_m: float
    pivot_offset_m: float = 2.0  # tracked: lead-out beyond the swath end before a pivot
    # Wheeled: a straight where an omega turn reverses its curvature (the wheels swing lock to
    # lock there: 1.1 rad at the ECU's 0.576 rad/s is 1.9 s, 4 m at 8 km/h; without it the
    # tractor runs 0.5 m wide and trips the safe distance in the lockstep simulator).
    reversal_gap_m: float = 0.0
    # Wheeled: U-turn arcs entered and left with curvature in steps over this length (a clothoid
    # approximated by arcs), so the wheels are not asked to jump from straight to full lock.
    turn_ramp_m: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", VehicleKind(self.kind))
        for name in ("working_width_m", "min_turn_radius_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise CoverageError(f"vehicle: {name} = {v!r} must be a positive number")
        for name in ("pivot_offset_m", "reversal_gap_m", "turn_ramp_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 50.0):
                raise CoverageError(f"vehicle: {name} = {v!r} must be in [0, 50] m")

    @classmethod
    def default(cls, kind: VehicleKind) -> VehicleSpec:
        """Tracked orchard sprayer: 5 m rows, pivots on R = 0.5 m; wheeled: 6 m boom, r = 4.5 m."""
        if VehicleKind(kind) is VehicleKind.TRACKED:
            return cls(VehicleKind.TRACKED, 5.0, 0.5, 2.0)
        return cls(VehicleKind.WHEELED, 6.0, 4.5, reversal_gap_m=3.0)

    @property
    def tracked(self) -> bool:
        return self.kind is VehicleKind.TRACKED


@dataclass(frozen=True)
class PlannerParams:
    headland_passes: int = 1  # at least; more when the turns need them
    swath_heading_deg: float | None = None  # None: searched
    objective: Objective = "non-working"
    pattern: Pattern = "auto"
    skip: int | None = None  # with pattern "skip": the skip; None: the best
    headland_order: Literal["first", "last"] = "first"
    angle_step_deg: float = 5.0
    candidates: int = 4  # "non-working": full routes of this many best angles
    speed_kmh: float = 8.0
    turn_speed_kmh: float | None = None  # default: speed_kmh
    baseline: bool = False  # swaths along the longest edge, serpentine, no skips

    def __post_init__(self) -> None:
        if isinstance(self.headland_passes, bool) or not isinstance(self.headland_passes, int) \
                or not 0 <= self.headland_passes <= 20:
            raise CoverageError(f"headland_passes = {self.headland_passes!r} must be an integer in 0..20")
        if self.swath_heading_deg is not None and not math.isfinite(self.swath_heading_deg):
            raise CoverageError("swath_heading_deg must be a finite number")
        if self.objective not in ("turns", "non-working"):
            raise CoverageError(f"objective {self.objective!r} must be 'turns' or 'non-working'")
        if self.pattern not in ("auto", "serpentine", "skip"):
            raise CoverageError(f"pattern {self.pattern!r} must be 'auto', 'serpentine' or 'skip'")
        if self.skip is not None and not (isinstance(self.skip, int) and 1 <= self.skip <= 20):
            raise CoverageError(f"skip = {self.skip!r} must be an integer in 1..20")
        if self.headland_order not in ("first", "last"):
            raise CoverageError(f"headland_order {self.headland_order!r} must be 'first' or 'last'")
        if not (0.1 <= self.angle_step_deg <= 90.0):
            raise CoverageError(f"angle_step_deg = {self.angle_step_deg} must be in [0.1, 90]")
        if not (0.1 <= self.speed_kmh <= 40.0):
            raise CoverageError(f"speed_kmh = {self.speed_kmh} must be in [0.1, 40]")


def baseline_params(params: PlannerParams) -> PlannerParams:
    """The comparison plan: swaths along the longest boundary edge, plain serpentine."""
    from dataclasses import replace

    return replace(params, baseline=True, swath_heading_deg=None, pattern="serpentine", skip=None)


@dataclass(frozen=True)
class Swath:
    """One working pass: a line in local metres, its strip index and cell."""

    start: tuple[float, float]
    end: tuple[float, float]
    strip: int
    cell: int

    @property
    def length_m(self) -> float:
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])


@dataclass
class CoveragePlan:
    field: Field
    vehicle: VehicleSpec
    params: PlannerParams
    path: Path
    swath_heading_deg: float
    headland_passes: int
    headland_width_m: float
    inner: Polygon | MultiPolygon  # the area inside the headlands
    headland_lines: list[LineString]  # pass centrelines (closed rings), in driving order
    swaths: list[Swath]  # in driving order
    cells: int
    pattern: str  # per the cells: "serpentine", "skip-2", ... (the most used)
    metrics: dict = field(default_factory=dict)


# -- geometry helpers ---------------------------------------------------------------------------


def _ring_lines(geom) -> list[LineString]:
    out = []
    for poly in _parts(geom):
        out.append(LineString(poly.exterior.coords))
        out += [LineString(r.coords) for r in poly.interiors]
    return out


def _longest_edge_angle(area) -> float:
    best = (0.0, 0.0)
    for poly in _parts(area):
        c = list(poly.exterior.coords)
        for (x0, y0), (x1, y1) in zip(c, c[1:]):
            length = math.hypot(x1 - x0, y1 - y0)
            if length > best[0]:
                best = (length, math.atan2(y1 - y0, x1 - x0))
    return best[1] % math.pi


def _edge_angles(area, min_length_m: float) -> list[float]:
    out = []
    for poly in _parts(area):
        c = list(poly.simplify(0.5).exterior.coords)
        for (x0, y0), (x1, y1) in zip(c, c[1:]):
            if math.hypot(x1 - x0, y1 - y0) >= min_length_m:
                out.append(math.atan2(y1 - y0, x1 - x0) % math.pi)
    return out


@dataclass
class _Strips:
    angle: float  # swath direction, math rad in [0, pi)
    pieces: list[list[tuple[float, float, Polygon]]]  # per strip: (xmin, xmax, piece) in the rotated frame
    y: list[float]  # strip centre y (rotated frame)

    @property
    def count(self) -> int:
        return sum(len(p) for p in self.pieces)


def _strips(inner, angle: float, width: float) -> _Strips:
    rot = affinity.rotate(inner, -angle, origin=(0.0, 0.0), use_radians=True)
    xmin, ymin, xmax, ymax = rot.bounds
    n = max(1, math.ceil((ymax - ymin) / width - 1e-9))
    y0 = ymin + ((ymax - ymin) - n * width) / 2.0
    boxes = [box(xmin - 1.0, y0 + j * width, xmax + 1.0, y0 + (j + 1) * width) for j in range(n)]
    shapely.prepare(rot)
    cut = shapely.intersection(np.array(boxes, dtype=object), rot)
    pieces, ys = [], []
    for j, g in enumerate(cut):
        parts = sorted(((p.bounds[0], p.bounds[2], p) for p in _parts(g) if p.area > 1e-3 * width),
                       key=lambda t: t[0])
        pieces.append(parts)
        ys.append(y0 + (j + 0.5) * width)
    return _Strips(angle, pieces, ys)


def _strip_count(inner, angle: float, width: float) -> int:
    """Swath count at ``angle`` (centrelines cut by the inner area: a fast estimate)."""
    rot = affinity.rotate(inner.simplify(0.25), -angle, origin=(0.0, 0.0), use_radians=True)
    xmin, ymin, xmax, ymax = rot.bounds
    n = max(1, math.ceil((ymax - ymin) / width - 1e-9))
    y0 = ymin + ((ymax - ymin) - n * width) / 2.0
    lines = shapely.linestrings([[(xmin - 1, y0 + (j + .5) * width), (xmax + 1, y0 + (j + .5) * width)]
                                 for j in range(n)])
    cut = shapely.intersection(lines, rot)
    return int(np.sum(shapely.get_num_geometries(cut)))


def _cells(strips: _Strips) -> list[list[tuple[int, int]]]:
    """Boustrophedon cells: lists of (strip, piece index), one piece per strip, adjacent strips."""
    cells: list[list[tuple[int, int]]] = []
    owner: dict[tuple[int, int], int] = {}
    prev: list[tuple[float, float, Polygon]] = []
    for j, cur in enumerate(strips.pieces):
        links_up: dict[int, list[int]] = {i: [] for i in range(len(prev))}
        links_down: dict[int, list[int]] = {k: [] for k in range(len(cur))}
        for i, (a0, a1, pa) in enumerate(prev):
            for k, (b0, b1, pb) in enumerate(cur):
                if b0 > a1 or a0 > b1:
                    continue
                if pa.intersection(pb).length > 1e-3:
                    links_up[i].append(k)
                    links_down[k].append(i)
        for k in range(len(cur)):
            down = links_down[k]
            if len(down) == 1 and links_up[down[0]] == [k] and (j - 1, down[0]) in owner:
                c = owner[(j - 1, down[0])]
            else:
                c = len(cells)
                cells.append([])
            cells[c].append((j, k))
            owner[(j, k)] = c
        prev = cur
    return cells


def _unrotate(x: float, y: float, angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return (x * c - y * s, x * s + y * c)


def _skip_order(n: int, s: int) -> list[int]:
    """Skip pattern over n adjacent swaths: 0, s, 2s, ..., then the next residue back, ..."""
    order: list[int] = []
    for r in range(s):
        group = list(range(r, n, s))
        order += group if r % 2 == 0 else group[::-1]
    return order


# -- transits -----------------------------------------------------------------------------------


class _Transits:
    """Paths between poses that stay in the drivable area (the field less half a width)."""

    def __init__(self, area, vehicle: VehicleSpec, headland_m: float) -> None:
        self.vehicle = vehicle
        clearance = min(vehicle.working_width_m / 2.0, headland_m / 2.0)
        self.area = area
        self.drivable = area.buffer(-clearance)
        if self.drivable.is_empty:
            self.drivable = area
        self.check = self.drivable.buffer(0.05)
        shapely.prepare(self.check)
        shapely.prepare(area)
        self._nodes: list[tuple[float, float]] | None = None
        self.rings: dict = {}  # headland passes already built (the same for every swath angle)
        self._adj: dict[int, list[tuple[int, float]]] = {}

    def inside(self, segments: list[PathSegment], geom=None) -> bool:
        pts = _sample(segments, 1.0)
        if not len(pts):
            return True
        return bool(np.all(shapely.contains_xy(geom if geom is not None else self.area, pts[:, 0], pts[:, 1])))

    def lead_room(self, point: tuple[float, float], angle: float) -> float:
        """Pivot lead-out beyond a swath end: the vehicle's offset, less where the boundary is nearer
        (keeping a turn radius and 0.5 m; never below the turn radius)."""
        v = self.vehicle
        far = v.pivot_offset_m + v.min_turn_radius_m + 0.5
        ray = LineString([point, (point[0] + far * math.cos(angle), point[1] + far * math.sin(angle))])
        hit = ray.intersection(self.area.boundary)
        if hit.is_empty:
            return v.pivot_offset_m
        room = Point(point).distance(hit) - v.min_turn_radius_m - 0.5
        return max(v.min_turn_radius_m, min(v.pivot_offset_m, room))

    def _graph(self) -> None:
        simple = self.drivable.simplify(1.0)
        nodes = []
        for line in _ring_lines(simple):
            nodes += list(line.coords)[:-1]
        self._nodes = nodes
        n = len(nodes)
        if n < 2:
            return
        i_idx, j_idx = np.triu_indices(n, 1)
        coords = np.array(nodes)
        segs = shapely.linestrings(np.stack([coords[i_idx], coords[j_idx]], axis=1))
        ok = shapely.covered_by(segs, self.check)
        for i, j in zip(i_idx[ok], j_idx[ok]):
            d = math.dist(nodes[i], nodes[j])
            self._adj.setdefault(int(i), []).append((int(j), d))
            self._adj.setdefault(int(j), []).append((int(i), d))

    def waypoints(self, p: tuple[float, float], q: tuple[float, float]) -> list[tuple[float, float]]:
        """Shortest polyline p -> q inside the drivable area (visibility graph, Dijkstra)."""
        if shapely.covered_by(LineString([p, q]), self.check):
            return [p, q]
        if self._nodes is None:
            self._graph()
        nodes = self._nodes or []
        n = len(nodes)
        if n == 0:
            return [p, q]
        coords = np.array(nodes)
        ends = {}
        for label, pt in (("p", p), ("q", q)):
            segs = shapely.linestrings(np.stack([np.repeat([pt], n, axis=0), coords], axis=1))
            ok = shapely.covered_by(segs, self.check)
            if not ok.any():  # the point itself is outside the drivable area: take the nearest node
                ok = np.zeros(n, dtype=bool)
                ok[int(np.argmin(np.hypot(coords[:, 0] - pt[0], coords[:, 1] - pt[1])))] = True
            ends[label] = [(int(i), math.dist(pt, nodes[i])) for i in np.flatnonzero(ok)]
        dist = {i: d for i, d in ends["p"]}
        prev: dict[int, int | None] = {i: None for i, _ in ends["p"]}
        heap = [(d, i) for i, d in ends["p"]]
        heapq.heapify(heap)
        goal = {i: d for i, d in ends["q"]}
        best, best_node = math.inf, None
        while heap:
            d, i = heapq.heappop(heap)
            if d > dist.get(i, math.inf) or d >= best:
                continue
            if i in goal and d + goal[i] < best:
                best, best_node = d + goal[i], i
            for j, w in self._adj.get(i, []):
                if d + w < dist.get(j, math.inf):
                    dist[j], prev[j] = d + w, i
                    heapq.heappush(heap, (d + w, j))
        if best_node is None:
            return [p, q]
        chain = []
        node: int | None = best_node
        while node is not None:
            chain.append(nodes[node])
            node = prev[node]
        return [p, *reversed(chain), q]

    def set_vias(self, rings: list[list[LineString]], spacing_m: float = 4.0) -> None:
        """Poses along the headland passes (both directions) that transits may pass through."""
        pts = []
        for pass_rings in rings:
            for ring in pass_rings:
                n = max(4, int(ring.length / spacing_m))
                for i in range(n):
                    a, b = ring.interpolate(i * ring.length / n), ring.interpolate(i * ring.length / n + 0.5)
                    ang = math.atan2(b.y - a.y, b.x - a.x)
                    pts += [(a.x, a.y, ang), (a.x, a.y, ang + math.pi)]
        self._vias = np.array(pts) if pts else np.zeros((0, 3))

    @property
    def radii(self) -> tuple[float, ...]:
        """Transit turn radii, tried in order: wheeled 1.5 r then r (a Dubins path reverses its
        curvature at once; the margin lets the wheels catch up at speed), tracked 1 m (2 R),
        arcs its heading loop follows."""
        r = self.vehicle.min_turn_radius_m
        return (max(1.0, 2.0 * r),) if self.vehicle.tracked else (TRANSIT_RADIUS_FACTOR * r, r)

    def path(self, start: tuple[float, float, float], goal: tuple[float, float, float]) -> list[PathSegment]:
        """Pose to pose: a Dubins path if it stays in the field; else two Dubins paths through
        a pose on a headland pass; else through the visibility graph of the drivable area."""
        for r in self.radii:
            found = self._dubins_path(start, goal, r)
            if found is not None:
                return found
        return self._graph_path(start, goal, self.radii[-1])

    def _dubins_path(self, start, goal, r: float) -> list[PathSegment] | None:
        direct = dubins(start, goal, r)
        if self.inside(direct):
            return direct
        vias = getattr(self, "_vias", None)
        if vias is not None and len(vias):
            detour = (np.hypot(vias[:, 0] - start[0], vias[:, 1] - start[1])
                      + np.hypot(vias[:, 0] - goal[0], vias[:, 1] - goal[1]))
            best = None
            for k in np.argsort(detour)[:24]:
                via = (float(vias[k][0]), float(vias[k][1]), float(vias[k][2]))
                if best is not None and detour[k] >= best[0]:
                    break
                a = dubins(start, via, r)
                la = sum(x.length_m for x in a)
                if best is not None and la >= best[0] or not self.inside(a):
                    continue
                b = dubins(via, goal, r)
                total = la + sum(x.length_m for x in b)
                if (best is None or total < best[0]) and self.inside(b):
                    best = (total, a + b)
            if best is not None:
                return best[1]
        return None

    def _graph_path(self, start, goal, r: float) -> list[PathSegment]:
        pts = self.waypoints(start[:2], goal[:2])
        segs: list[PathSegment] = []
        pose = start
        for k in range(1, len(pts)):
            if k == len(pts) - 1:
                nxt = goal
            else:
                a_in = math.atan2(pts[k][1] - pts[k - 1][1], pts[k][0] - pts[k - 1][0])
                a_out = math.atan2(pts[k + 1][1] - pts[k][1], pts[k + 1][0] - pts[k][0])
                nxt = (pts[k][0], pts[k][1], a_in + math.remainder(a_out - a_in, 2 * math.pi) / 2.0)
            if math.hypot(nxt[0] - pose[0], nxt[1] - pose[1]) < 1e-3:
                continue
            leg = dubins(pose, nxt, r)
            if not self.inside(leg):
                # A corner instead (the controller rounds it inside the drivable area).
                leg = [Segment(pose[0], pose[1], nxt[0], nxt[1], SegmentKind.HEADLAND, None)]
                nxt = (nxt[0], nxt[1], math.atan2(nxt[1] - pose[1], nxt[0] - pose[0]))
            segs += leg
            pose = nxt
        return segs


def _sample(segments: list[PathSegment], step: float) -> np.ndarray:
    """Points every ``step`` (or closer) along the segments, ends included (vectorised)."""
    if not segments:
        return np.zeros((0, 2))
    arcs = np.array([not isinstance(s, Segment) for s in segments])
    length = np.array([s.length_m for s in segments])
    counts = np.maximum(1, np.ceil(length / step).astype(int)) + 1
    seg_of = np.repeat(np.arange(len(segments)), counts)
    first = np.cumsum(counts) - counts
    frac = (np.arange(int(counts.sum())) - np.repeat(first, counts)) / np.repeat(counts - 1, counts)
    # Per segment: lines (x0, y0, x1, y1); arcs (cx, cy, r, start angle, sweep).
    p = np.zeros((len(segments), 5))
    for i, s in enumerate(segments):
        if isinstance(s, Segment):
            p[i, :4] = (s.start_east_m, s.start_north_m, s.end_east_m, s.end_north_m)
        else:
            p[i] = (s.centre_east_m, s.centre_north_m, s.radius_m, s.start_angle_rad, s.sweep_rad)
    q = p[seg_of]
    is_arc = arcs[seg_of]
    x = np.where(is_arc, q[:, 0] + q[:, 2] * np.cos(q[:, 3] + frac * q[:, 4]), q[:, 0] + frac * (q[:, 2] - q[:, 0]))
    y = np.where(is_arc, q[:, 1] + q[:, 2] * np.sin(q[:, 3] + frac * q[:, 4]), q[:, 1] + frac * (q[:, 3] - q[:, 1]))
    return np.column_stack([x, y])


# -- the route ----------------------------------------------------------------------------------


@dataclass
class _Route:
    segments: list[PathSegment] = field(default_factory=list)
    swaths: list[Swath] = field(default_factory=list)
    headland_lines: list[LineString] = field(default_factory=list)
    working_m: float = 0.0
    turn_m: float = 0.0  # swath-to-swath turns, with their end extensions
    transit_m: float = 0.0
    turns: dict[str, int] = field(default_factory=dict)
    patterns: list[str] = field(default_factory=list)
    next_row: int = 0

    @property
    def pose(self) -> tuple[float, float, float] | None:
        if not self.segments:
            return None
        s = self.segments[-1]
        return (*s.end, s.angle_at(s.length_m))

    @property
    def non_working_m(self) -> float:
        return self.turn_m + self.transit_m


def _cell_swaths(strips: _Strips, cell: list[tuple[int, int]], width: float) -> list[tuple[tuple, tuple]]:
    """The cell's swaths (a, b) in local metres, a -> b along the swath angle, in strip order."""
    out = []
    for j, k in cell:
        x0, x1, _ = strips.pieces[j][k]
        y = strips.y[j]
        if x1 - x0 < 1e-3:
            continue
        out.append((_unrotate(x0, y, strips.angle), _unrotate(x1, y, strips.angle)))
    return out


def _turn_kind(vehicle: VehicleSpec, lateral: float) -> TurnKind:
    return turn_kind_for(lateral, vehicle.min_turn_radius_m, vehicle.tracked)


def _order_cost(lines, order, first_forward: bool, vehicle: VehicleSpec) -> float:
    """Length of the turns of driving ``lines`` in ``order`` (exact: the turn builder's)."""
    total = 0.0
    forward = first_forward
    for i, j in zip(order, order[1:]):
        a, b = lines[i]
        end, ang = (b, _ang(a, b)) if forward else (a, _ang(b, a))
        na, nb = lines[j]
        start = nb if forward else na  # the next is driven the other way
        total += _turn_len(end, ang, start, vehicle)
        forward = not forward
    return total


def _ang(a, b) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _turn_len(end, ang, start, vehicle: VehicleSpec) -> float:
    ux, uy = math.cos(ang), math.sin(ang)
    dx, dy = start[0] - end[0], start[1] - end[1]
    lateral = ux * dy - uy * dx
    along = dx * ux + dy * uy
    kind = _turn_kind(vehicle, lateral)
    if vehicle.tracked:  # the pivot link runs straight between the two lead-out points
        return 2.0 * vehicle.pivot_offset_m + math.hypot(lateral, along)
    return abs(along) + turn_length(lateral, vehicle.min_turn_radius_m, kind, vehicle.pivot_offset_m,
                                    vehicle.reversal_gap_m)


def _patterns(n: int, params: PlannerParams, vehicle: VehicleSpec) -> list[tuple[str, list[int]]]:
    serp = ("serpentine", list(range(n)))
    if params.pattern == "serpentine" or n < 3:
        return [serp]
    if params.pattern == "skip" and params.skip:
        return [(f"skip-{params.skip}", _skip_order(n, params.skip))]
    s_max = max(2, math.ceil(2.0 * vehicle.min_turn_radius_m / vehicle.working_width_m) + 1)
    skips = [(f"skip-{s}", _skip_order(n, s)) for s in range(2, min(s_max, n - 1) + 1)]
    return skips if params.pattern == "skip" else [serp, *skips]


def _cell_options(lines, params: PlannerParams, vehicle: VehicleSpec) -> list[tuple]:
    """Ways to drive a cell: (entry point, exit point, turn length, pattern name, order, first forward)."""
    out = []
    for name, order in _patterns(len(lines), params, vehicle):
        for rev in (False, True):
            o = order[::-1] if rev else order
            for fwd in (True, False):
                a, b = lines[o[0]]
                entry = a if fwd else b
                last_fwd = fwd if len(o) % 2 == 1 else not fwd
                la, lb = lines[o[-1]]
                exit_ = lb if last_fwd else la
                out.append((entry, exit_, _order_cost(lines, o, fwd, vehicle), name, o, fwd))
    return out


def _viterbi(seq: list[int], opts: dict[int, list[tuple]], start) -> tuple[float, list[int]]:
    """Best option per cell for a fixed cell order: (estimated non-working length, option indices)."""
    cost = np.array([(0.0 if start is None else math.dist(start, o[0])) + o[2] for o in opts[seq[0]]])
    back: list[np.ndarray] = []
    for prev_c, c in zip(seq, seq[1:]):
        exits = np.array([o[1] for o in opts[prev_c]])
        entries = np.array([o[0] for o in opts[c]])
        internal = np.array([o[2] for o in opts[c]])
        d = np.hypot(exits[:, None, 0] - entries[None, :, 0], exits[:, None, 1] - entries[None, :, 1])
        total = cost[:, None] + d
        arg = np.argmin(total, axis=0)
        back.append(arg)
        cost = total[arg, np.arange(len(entries))] + internal
    k = int(np.argmin(cost))
    picks = [k]
    for arg in reversed(back):
        k = int(arg[k])
        picks.append(k)
    return float(np.min(cost)), picks[::-1]


def _order_cells(opts: dict[int, list[tuple]], start) -> list[tuple[int, int]]:
    """(cell, option) in driving order: every order for up to 6 cells, else nearest-first and 2-opt."""
    import itertools

    cells = list(opts)
    if len(cells) <= 6:
        best = None
        for perm in itertools.permutations(cells):
            cost, picks = _viterbi(list(perm), opts, start)
            if best is None or cost < best[0]:
                best = (cost, list(perm), picks)
        assert best is not None
        return list(zip(best[1], best[2]))
    # Nearest-first, then 2-opt on the order (each order scored with its best options).
    seq, here, left = [], start, set(cells)
    while left:
        c = min(left, key=lambda c: min(math.dist(here, o[0]) for o in opts[c]) if here is not None else 0.0)
        seq.append(c)
        left.discard(c)
        here = min(opts[c], key=lambda o: math.dist(here, o[0]) + o[2] if here is not None else o[2])[1]
    cost, picks = _viterbi(seq, opts, start)
    for _ in range(3 if len(seq) <= 10 else 1):
        improved = False
        for i in range(len(seq) - 1):
            for j in range(i + 2, len(seq) + 1):
                cand = seq[:i] + seq[i:j][::-1] + seq[j:]
                c2, p2 = _viterbi(cand, opts, start)
                if c2 < cost - 1e-6:
                    seq, cost, picks, improved = cand, c2, p2, True
        if not improved:
            break
    return list(zip(seq, picks))


def _drive_cell(route: _Route, lines, cell_id: int, strips_idx: list[int], option: tuple,
                vehicle: VehicleSpec, transits: _Transits) -> None:
    """Append the cell driven as ``option`` (from :func:`_cell_options`)."""
    _, _, _, name, order, forward = option
    route.patterns.append(name)
    for n_i, i in enumerate(order):
        a, b = lines[i]
        s, e = (a, b) if forward else (b, a)
        ang = _ang(s, e)
        pose = route.pose
        if pose is not None:
            if n_i == 0:
                segs = transits.path(pose, (*s, ang))
                route.transit_m += sum(x.length_m for x in segs)
            else:
                lateral = math.cos(pose[2]) * (s[1] - pose[1]) - math.sin(pose[2]) * (s[0] - pose[0])
                kind = _turn_kind(vehicle, lateral)
                offsets = None
                if vehicle.tracked:
                    offsets = (transits.lead_room(pose[:2], pose[2]), transits.lead_room(s, ang + math.pi))
                segs = swath_turn(pose[:2], pose[2], s, kind, vehicle.min_turn_radius_m, vehicle.pivot_offset_m,
                                  smooth_m=vehicle.turn_ramp_m, pivot_offsets=offsets,
                                  reversal_gap_m=vehicle.reversal_gap_m)
                if not transits.inside(segs):
                    # Round an obstacle's side, or an edge too close: a transit (Dubins or visibility).
                    segs = transits.path(pose, (*s, ang))
                    for seg in segs:
                        object.__setattr__(seg, "kind", SegmentKind.TURN) if seg.kind is SegmentKind.HEADLAND else None
                    kind_name = "transit"
                else:
                    kind_name = kind.value
                route.turn_m += sum(x.length_m for x in segs)
                route.turns[kind_name] = route.turns.get(kind_name, 0) + 1
            route.segments += segs
        row = route.next_row
        route.next_row += 1
        route.segments.append(Segment(*s, *e, SegmentKind.ROW, row))
        route.swaths.append(Swath(s, e, strips_idx[i], cell_id))
        route.working_m += math.dist(s, e)
        forward = not forward


def _headland_rings(area, vehicle: VehicleSpec, passes: int) -> list[list[LineString]]:
    """Per pass (outermost first): its centreline rings (the boundary's, then the obstacles')."""
    w, r = vehicle.working_width_m, vehicle.min_turn_radius_m
    out = []
    for k in range(passes):
        poly = area.buffer(-(k + 0.5) * w)
        if not vehicle.tracked and not poly.is_empty:
            poly = poly.buffer(-r).buffer(r, quad_segs=32) if not poly.buffer(-r).is_empty else poly
        rings = [ln.simplify(0.05) for ln in _ring_lines(poly) if ln.length > 2.0 * w]
        if rings:
            out.append(rings)
    return out


def _rotate_ring(ring: LineString, s_start: float) -> list[tuple[float, float]]:
    """The closed ring's points starting (and ending) at distance ``s_start`` along it (not closed)."""
    start = ring.interpolate(s_start)
    rest = shapely.ops.substring(ring, s_start, ring.length) if s_start < ring.length - 1e-6 else None
    head = shapely.ops.substring(ring, 0.0, s_start) if s_start > 1e-6 else None
    coords: list[tuple[float, float]] = []
    for part in (rest, head):
        if part is not None and part.length > 1e-6:
            coords += [c for c in part.coords if not coords or math.dist(c, coords[-1]) > 1e-4]
    return [(start.x, start.y)] + [c for c in coords if math.dist(c, (start.x, start.y)) > 1e-4]


def _drive_ring(route: _Route, ring: LineString, transits: _Transits) -> None:
    pose = route.pose
    key = (id(ring), None if pose is None else tuple(round(v, 6) for v in pose), route.next_row)
    cached = transits.rings.get(key)
    if cached is None:
        cached = transits.rings[key] = _ring_segments(route, ring, transits)
    lead_in, segs, line = cached
    route.next_row += 1
    route.transit_m += sum(x.length_m for x in lead_in)
    route.segments += lead_in
    route.segments += segs
    route.working_m += sum(x.length_m for x in segs)
    route.headland_lines.append(line)


def _ring_segments(route: _Route, ring: LineString, transits: _Transits):
    """(lead-in transit, the pass's segments, its centreline) for the pass from the route's pose."""
    pose = route.pose
    coords = list(ring.coords)[:-1]
    if pose is None:
        # The mission starts in the middle of the ring's longest straight (not on a corner).
        pts = list(ring.coords)
        k = max(range(len(pts) - 1), key=lambda i: math.dist(pts[i], pts[i + 1]))
        s_mid = ring.project(Point((pts[k][0] + pts[k + 1][0]) / 2.0, (pts[k][1] + pts[k + 1][1]) / 2.0))
        coords = _rotate_ring(ring, s_mid)
    else:
        # Drive round in the direction of the current heading, entering a lane change ahead
        # (wheeled: 2 r + w along the ring from the nearest point, an S-curve in).
        s0 = ring.project(Point(pose[:2]))
        p0 = ring.interpolate(s0)
        p1 = ring.interpolate(min(s0 + 0.5, ring.length))
        if s0 + 0.5 > ring.length:
            p1, p0 = p0, ring.interpolate(s0 - 0.5)
        tangent = math.atan2(p1.y - p0.y, p1.x - p0.x)
        if abs(math.remainder(tangent - pose[2], 2 * math.pi)) > math.pi / 2.0:
            ring = LineString(list(ring.coords)[::-1])
            s0 = ring.project(Point(pose[:2]))
        v = transits.vehicle
        lead = 0.0 if v.tracked else 2.0 * v.min_turn_radius_m + v.working_width_m
        coords = _rotate_ring(ring, (s0 + lead) % ring.length)
    coords.append(coords[0])
    row = route.next_row
    if transits.vehicle.tracked:  # straight sides, pivots at the corners
        segs = [Segment(*p, *q, SegmentKind.ROW, row) for p, q in zip(coords, coords[1:]) if math.dist(p, q) > 1e-4]
    else:  # an arc chain: the rounded corners' curvature for the controllers' feed-forward
        segs = arc_chain(coords, RING_SPACING_M, SegmentKind.ROW, row, smooth=3)
    lead_in: list[PathSegment] = []
    if pose is not None:
        first = segs[0]
        lead_in = transits.path(pose, (*first.start, first.angle_at(0.0)))
    return lead_in, segs, LineString(coords)


# -- the planner --------------------------------------------------------------------------------


def _turn_need_m(vehicle: VehicleSpec, params: PlannerParams) -> float:
    """Depth beyond the swath ends that the plan's turns reach, plus a margin."""
    w, r = vehicle.working_width_m, vehicle.min_turn_radius_m
    if vehicle.tracked:
        return vehicle.pivot_offset_m + 0.5
    if w >= 2.0 * r:
        return _quarter_reach(r, vehicle.turn_ramp_m) + 0.5
    # Skip patterns keep one omega per cell (where one residue hands over to the next).
    return omega_depth(w, r, vehicle.reversal_gap_m) + 0.5


def _angles(inner, params: PlannerParams, vehicle: VehicleSpec) -> list[float]:
    """Candidate swath angles, best first (by swath count)."""
    if params.swath_heading_deg is not None:
        return [(math.radians(90.0 - params.swath_heading_deg)) % math.pi]
    if params.baseline:
        return [_longest_edge_angle(inner)]
    w = vehicle.working_width_m
    step = math.radians(params.angle_step_deg)
    grid = [k * step for k in range(max(1, round(math.pi / step)))]
    grid += _edge_angles(inner, 4.0 * w)
    scored = sorted((_strip_count(inner, a, w), a) for a in grid)
    # Refine around the best few at 1 degree.
    fine = set()
    for _, a in scored[:3]:
        for d in range(-4, 5):
            fine.add(round((a + math.radians(d)) % math.pi, 6))
    scored += [(_strip_count(inner, a, w), a) for a in fine]
    scored.sort()
    out: list[float] = []
    for _, a in scored:
        if all(abs(math.remainder(a - b, math.pi)) > math.radians(2.5) for b in out):
            out.append(a)
        if len(out) >= max(1, params.candidates):
            break
    # The longest edge's direction (the baseline's) is always a candidate.
    return [*out, _longest_edge_angle(inner)]


def _route(fld: Field, vehicle: VehicleSpec, params: PlannerParams, inner, strips: _Strips,
           rings: list[list[LineString]], transits: _Transits) -> tuple[_Route, int]:
    route = _Route()
    ring_list = [r for rs in rings for r in rs]
    if params.headland_order == "first":
        for ring in ring_list:
            _drive_ring(route, ring, transits)
    cells = _cells(strips)
    todo = {}
    for c, cell in enumerate(cells):
        lines = _cell_swaths(strips, cell, vehicle.working_width_m)
        if lines:
            todo[c] = (lines, [j for j, _ in cell])
    opts = {c: _cell_options(lines, params, vehicle) for c, (lines, _) in todo.items()}
    start = None if route.pose is None else route.pose[:2]
    if params.baseline:
        order = []  # the plain planner: nearest cell next, entered at its nearest end
        left = set(todo)
        here = start
        while left:
            def near(c):
                return 0.0 if here is None else min(math.dist(here, o[0]) for o in opts[c])
            c = min(sorted(left), key=near)
            k = min(range(len(opts[c])), key=lambda k: (0.0 if here is None else math.dist(here, opts[c][k][0])))
            order.append((c, k))
            here = opts[c][k][1]
            left.discard(c)
    else:
        order = _order_cells(opts, start) if opts else []
    for c, k in order:
        lines, idx = todo[c]
        _drive_cell(route, lines, c, idx, opts[c][k], vehicle, transits)
    if params.headland_order == "last":
        for ring in reversed(ring_list):
            _drive_ring(route, ring, transits)
    return route, len(cells)


def plan_coverage(fld: Field, vehicle: VehicleSpec, params: PlannerParams | None = None) -> CoveragePlan:
    """The coverage plan of ``fld`` for ``vehicle``; :class:`CoverageError` if none fits."""
    params = params or PlannerParams()
    t0, c0 = time.perf_counter(), time.process_time()
    w = vehicle.working_width_m
    need = _turn_need_m(vehicle, params)
    passes = max(params.headland_passes, math.ceil(need / w))
    last_err = ""
    for attempt in range(3):
        n = passes + attempt
        width = n * w
        inner = fld.area.buffer(-width)
        if inner.is_empty or inner.area < w * w:
            raise CoverageError(
                f"{fld.name}: nothing left inside {n} headland pass(es) of {w} m ({width:.1f} m): "
                f"the field is too small for this vehicle (turns need {need:.1f} m of headland)")
        transits = _Transits(fld.area, vehicle, width)
        rings = _headland_rings(fld.area, vehicle, n)
        transits.set_vias(rings)
        best = None
        check = fld.area.buffer(0.01)
        shapely.prepare(check)
        for angle in _angles(inner, params, vehicle):
            strips = _strips(inner, angle, w)
            route, ncells = _route(fld, vehicle, params, inner, strips, rings, transits)
            if not route.segments:
                continue
            # Swaths and headland passes lie inside by construction: the manoeuvres are checked here,
            # the whole route once for the chosen plan (below).
            pts = _sample([x for x in route.segments if x.kind is not SegmentKind.ROW], 0.5)
            outside = int(np.sum(~shapely.contains_xy(check, pts[:, 0], pts[:, 1])))
            # A plan that stays in the field beats any that does not; then the objective.
            key = (outside > 0, route.non_working_m if params.objective == "non-working"
                   else (len(route.swaths), route.non_working_m))
            if best is None or key < best[0]:
                best = (key, angle, strips, route, ncells, outside)
        if best is None:
            raise CoverageError(f"{fld.name}: no swath fits inside the headlands")
        _, angle, strips, route, ncells, outside = best
        pts = _sample(route.segments, 0.5)
        outside = int(np.sum(~shapely.contains_xy(check, pts[:, 0], pts[:, 1])))
        if outside == 0 or attempt == 2:
            break
        last_err = f"{outside} route points outside the field with {n} passes"
    plan = CoveragePlan(
        field=fld, vehicle=vehicle, params=params, path=Path(tuple(route.segments)),
        swath_heading_deg=(90.0 - math.degrees(angle)) % 180.0, headland_passes=n, headland_width_m=width,
        inner=inner, headland_lines=route.headland_lines, swaths=route.swaths, cells=ncells,
        pattern=max(set(route.patterns), key=route.patterns.count) if route.patterns else "none",
    )
    plan.metrics = _metrics(plan, route, outside, time.perf_counter() - t0, time.process_time() - c0)
    if last_err and outside:
        plan.metrics["warning"] = last_err
    return plan


def _metrics(plan: CoveragePlan, route: _Route, outside: int, seconds: float, cpu_s: float) -> dict:
    fld, v, w = plan.field, plan.vehicle, plan.vehicle.working_width_m
    rects = [LineString([s.start, s.end]).buffer(w / 2.0, cap_style="flat") for s in plan.swaths]
    covered = shapely.union_all(rects, grid_size=_GRID) if rects else Polygon()
    inner_area = plan.inner.area
    covered_inner = shapely.intersection(covered, plan.inner, grid_size=_GRID).area
    bands = [ln.buffer(w / 2.0) for ln in plan.headland_lines]
    everything = rects + bands
    union_all = (shapely.intersection(shapely.union_all(everything, grid_size=_GRID), fld.area, grid_size=_GRID)
                 if everything else Polygon())
    sum_areas = sum(g.intersection(fld.area).area for g in everything)
    # Turns and transits (the vehicle's manoeuvres) keep the minimum radius; headland passes
    # follow the boundary, whose concave corners may be tighter (the vehicle swings wide there,
    # away from the boundary): reported apart.
    radii = [s.radius_m for s in plan.path.segments if hasattr(s, "radius_m") and s.kind is not SegmentKind.ROW]
    pass_radii = [s.radius_m for s in plan.path.segments if hasattr(s, "radius_m") and s.kind is SegmentKind.ROW]
    speed = plan.params.speed_kmh / 3.6
    turn_speed = (plan.params.turn_speed_kmh or plan.params.speed_kmh) / 3.6
    turns = sum(route.turns.values())
    return {
        "field": fld.name,
        "vehicle": v.kind.value,
        "working_width_m": w,
        "min_turn_radius_m": v.min_turn_radius_m,
        "area_m2": round(fld.area.area, 1),
        "area_inside_headlands_m2": round(inner_area, 1),
        "headland_passes": plan.headland_passes,
        "headland_width_m": plan.headland_width_m,
        "swath_heading_deg": round(plan.swath_heading_deg, 2),
        "swaths": len(plan.swaths),
        "cells": plan.cells,
        "pattern": plan.pattern,
        "covered_fraction": round(covered_inner / inner_area, 5) if inner_area > 0 else 0.0,
        "covered_fraction_field": round(union_all.area / fld.area.area, 5),
        "overlap_fraction": round((sum_areas - union_all.area) / fld.area.area, 5),
        "working_length_m": round(route.working_m, 1),
        "non_working_length_m": round(route.non_working_m, 1),
        "turn_length_m": round(route.turn_m, 1),
        "transit_length_m": round(route.transit_m, 1),
        "turns": turns,
        "turns_by_kind": dict(sorted(route.turns.items())),
        "route_points_outside": outside,
        "smallest_turn_radius_m": round(min(radii), 3) if radii else None,
        "turns_within_min_radius": all(r >= v.min_turn_radius_m - 1e-6 for r in radii),
        "headland_pass_min_radius_m": round(min(pass_radii), 3) if pass_radii else None,
        "path_length_m": round(plan.path.length_m, 1),
        "estimated_time_s": round(route.working_m / speed + route.non_working_m / turn_speed, 1),
        "speed_kmh": plan.params.speed_kmh,
        "planning_time_s": round(seconds, 3),
        "planning_cpu_s": round(cpu_s, 3),
    }
