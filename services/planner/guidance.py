"""Curved guidance: an AB curve (a recorded drive or a polyline) and its offset passes.

* **The AB curve** is read with the navigator's path loaders (a CSV of waypoints
  or a GeoJSON LineString, lat/lon in the vehicle's local frame; a drive
  recorded by ``rowpilot record`` exported as CSV works) and smoothed: resampled
  every 0.5 m and averaged over ``smooth_m`` (GNSS noise and the operator's
  wobble do not become curvature).
* **Offset passes** at k working widths either side: shapely's offset curve (the
  one-sided buffer boundary, so the loops an offset forms on the inside of a
  bend tighter than the offset are removed: the pass has a kink there instead),
  then smoothed again over ``smooth_m`` (the kink rounded), and clipped to the
  field inside the headlands when a boundary is given (the longest piece kept).
* **Route**: passes driven alternately, in serpentine or skip order (as the
  coverage planner's cells), joined by the vehicle's turns; each pass is an arc
  chain in the mission (services/navigator/curves.py), so the controllers'
  curvature feed-forward follows it.
"""

from __future__ import annotations

import math
from pathlib import Path as FilePath

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.services.navigator.curves import arc_chain, resample
from rowpilot.services.navigator.paths import Path, PathError, PathSegment, SegmentKind, load_path
from rowpilot.services.planner.boundary import Field
from rowpilot.services.planner.coverage import (CoverageError, CoveragePlan, PlannerParams, Swath, VehicleSpec, _Route,
                                                _metrics, _patterns, _sample, _turn_need_m, _turn_kind)
from rowpilot.services.planner.turns import swath_turn

__all__ = ["load_ab_curve", "offset_passes", "plan_ab_curve", "smooth"]

STEP_M = 0.5


def load_ab_curve(file: str | FilePath, frame: LocalFrame | None) -> list[tuple[float, float]]:
    """The AB curve's points in local metres (CSV or GeoJSON line; lat/lon need ``frame``)."""
    try:
        path = load_path(file, frame)
    except PathError as err:
        raise CoverageError(f"AB curve: {err}") from err
    pts = [path.segments[0].start] + [s.end for s in path.segments]
    if path.length_m < 2.0:
        raise CoverageError(f"AB curve {file}: {path.length_m:.2f} m long, at least 2 m needed")
    return pts


def smooth(points: list[tuple[float, float]], window_m: float) -> list[tuple[float, float]]:
    """Resampled every 0.5 m and averaged over ``window_m`` (ends kept in place)."""
    pts = np.array(resample(points, STEP_M))
    half = int(round(window_m / STEP_M / 2.0))
    if half < 1 or len(pts) < 2 * half + 3:
        return [tuple(p) for p in pts]
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    padded = np.vstack([np.repeat(pts[:1], half, axis=0) * 0 + (2 * pts[0] - pts[half:0:-1]),
                        pts, 2 * pts[-1] - pts[-2:-half - 2:-1]])  # point-reflected ends keep the end tangents
    out = np.column_stack([np.convolve(padded[:, i], kernel, mode="valid") for i in (0, 1)])
    return [tuple(p) for p in out]


def offset_passes(points: list[tuple[float, float]], width_m: float, left: int, right: int,
                  smooth_m: float) -> list[tuple[int, list[tuple[float, float]]]]:
    """(offset index, points) from the rightmost pass to the leftmost; index 0 is the AB curve."""
    base = LineString(smooth(points, smooth_m))
    out = []
    for k in range(-right, left + 1):
        line = base if k == 0 else base.offset_curve(k * width_m, quad_segs=16, join_style="round")
        if isinstance(line, MultiLineString):
            line = max(line.geoms, key=lambda g: g.length)
        if line.is_empty or line.length < 2.0:
            continue
        pts = list(line.coords)
        out.append((k, smooth(pts, smooth_m) if k != 0 else pts))
    return out


def _end_pose(pts, forward: bool) -> tuple[float, float, float]:
    a, b = (pts[-2], pts[-1]) if forward else (pts[1], pts[0])
    return (b[0], b[1], math.atan2(b[1] - a[1], b[0] - a[0]))


def _turns_length(passes, order, forward: bool, vehicle: VehicleSpec) -> float:
    """The turns' length when the passes are driven in ``order`` (the first one ``forward``)."""
    total = 0.0
    for i, j in zip(order, order[1:]):
        end = _end_pose(passes[i][1], forward)
        nxt = passes[j][1]
        start = nxt[-1] if forward else nxt[0]  # the next pass is driven the other way
        lateral = math.cos(end[2]) * (start[1] - end[1]) - math.sin(end[2]) * (start[0] - end[0])
        turn = swath_turn(end[:2], end[2], start, _turn_kind(vehicle, lateral), vehicle.min_turn_radius_m,
                          vehicle.pivot_offset_m, reversal_gap_m=vehicle.reversal_gap_m)
        total += sum(x.length_m for x in turn)
        forward = not forward
    return total


def plan_ab_curve(points: list[tuple[float, float]], origin: LocalFrame, vehicle: VehicleSpec,
                  left: int = 0, right: int = 0, params: PlannerParams | None = None,
                  field: Field | None = None, smooth_m: float = 4.0, name: str = "ab-curve") -> CoveragePlan:
    """The AB curve and its offset passes as a mission (a :class:`CoveragePlan` for the outputs)."""
    import time

    t0, c0 = time.perf_counter(), time.process_time()
    params = params or PlannerParams()
    w = vehicle.working_width_m
    passes = offset_passes(points, w, left, right, smooth_m)
    if field is not None:
        need = _turn_need_m(vehicle, params)
        inner = field.area.buffer(-max(need, w / 2.0))
        clipped = []
        for k, pts in passes:
            cut = LineString(pts).intersection(inner)
            parts = [g for g in getattr(cut, "geoms", [cut]) if isinstance(g, LineString) and g.length > 2.0]
            if parts:
                clipped.append((k, list(max(parts, key=lambda g: g.length).coords)))
        passes = clipped
    if not passes:
        raise CoverageError(f"{name}: no pass left (inside the field)")
    best = None
    for pattern, order in _patterns(len(passes), params, vehicle):
        for fwd in (True, False):
            cost = _turns_length(passes, order, fwd, vehicle)
            if best is None or cost < best[0]:
                best = (cost, pattern, order, fwd)
    assert best is not None
    _, pattern, order, forward = best
    route = _Route()
    for n, i in enumerate(order):
        k, pts = passes[i]
        pts = pts if forward else pts[::-1]
        segs: list[PathSegment] = arc_chain(pts, STEP_M, SegmentKind.ROW, n, smooth=3)
        pose = route.pose
        if pose is not None:
            start = segs[0].start
            lateral = math.cos(pose[2]) * (start[1] - pose[1]) - math.sin(pose[2]) * (start[0] - pose[0])
            kind = _turn_kind(vehicle, lateral)
            turn = swath_turn(pose[:2], pose[2], start, kind, vehicle.min_turn_radius_m, vehicle.pivot_offset_m,
                              reversal_gap_m=vehicle.reversal_gap_m)
            route.segments += turn
            route.turn_m += sum(x.length_m for x in turn)
            route.turns[kind.value] = route.turns.get(kind.value, 0) + 1
        route.segments += segs
        route.working_m += sum(x.length_m for x in segs)
        route.swaths.append(Swath(segs[0].start, segs[-1].end, k, 0))
        forward = not forward
    route.patterns.append(pattern)
    strips = [LineString(pts).buffer(w / 2.0, cap_style="flat") for _, pts in passes]
    covered = shapely.union_all(strips)
    area = field.area if field is not None else covered
    fld = field or Field(name=name, origin=origin, area=area, source=name)
    inner = field.area.buffer(-max(_turn_need_m(vehicle, params), w / 2.0)) if field is not None else covered
    plan = CoveragePlan(field=fld, vehicle=vehicle, params=params, path=Path(tuple(route.segments)),
                        swath_heading_deg=math.nan, headland_passes=0, headland_width_m=0.0,
                        inner=inner, headland_lines=[], swaths=route.swaths, cells=1, pattern=pattern)
    pts_all = _sample(list(plan.path.segments), 0.5)
    outside = 0 if field is None else int(np.sum(~shapely.contains_xy(field.area.buffer(0.01), pts_all[:, 0],
                                                                       pts_all[:, 1])))
    plan.metrics = _metrics(plan, route, outside, time.perf_counter() - t0, time.process_time() - c0)
    # Curved passes: the swaths' own strips are the covered area; report how tight the passes bend.
    radii = [s.radius_m for s in plan.path.segments if hasattr(s, "radius_m") and s.kind is SegmentKind.ROW]
    plan.metrics["covered_fraction"] = round(shapely.intersection(covered, inner, grid_size=1e-3).area
                                             / inner.area, 5) if inner.area > 0 else 0.0
    plan.metrics["swath_heading_deg"] = None
    plan.metrics["passes"] = [k for k, _ in passes]
    plan.metrics["pass_min_radius_m"] = round(min(radii), 2) if radii else None
    return plan
