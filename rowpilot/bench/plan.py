"""``rowpilot bench plan [--json]``: the coverage planner on the benchmark shapes.

Shapes (services/planner/shapes.py): rectangle, L-shape, trapezoid, a field with
a pond, a field with two power poles, a long curved contour field, a made-up
irregular field, and a real field boundary (services/planner/fields/
nl-field-188.geojson, see the README there for its source and licence); both
vehicles (wheeled: 6 m, r = 4.5 m; tracked: 5 m, pivots). Per run: planning
time, covered fraction of the area inside the headlands, overlap, non-working
length and turn count, and the same for the baseline (swaths along the longest
boundary edge, plain serpentine, no skips, cells nearest-first) on the same
headlands (when one needs more passes than the other, both get that many), with
the non-working reduction. Then the planning time of a 100 ha field with a pond and
four power poles (best of 3; CPU time of this process, and wall time).

Goals (docs/planning.md): covered fraction >= 99 % on every shape, no route
point outside, every turn within the minimum radius; non-working length at least
15 % below the baseline on the irregular shapes; 100 ha in under 2 s.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.planner.boundary import field_from_local, load_boundary
from rowpilot.services.planner.coverage import PlannerParams, VehicleSpec, baseline_params, plan_coverage
from rowpilot.services.planner.shapes import SHAPES, hundred_ha

REAL_FIELD = Path(__file__).resolve().parents[2] / "services" / "planner" / "fields" / "nl-field-188.geojson"
ORIGIN = LocalFrame(52.0, 5.0, 0.0)
IRREGULAR = ("l-shape", "trapezoid", "pond", "power-poles", "curved-contour", "irregular", "real-nl-field-188")
GOAL_COVERED = 0.99
GOAL_REDUCTION = 0.15
GOAL_100HA_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shape", action="append", help="only these shapes (repeatable)")
    parser.add_argument("--vehicle-kind", choices=[k.value for k in VehicleKind], help="only this vehicle")
    parser.add_argument("--no-100ha", action="store_true", help="skip the 100 ha timing")


def _fields():
    from rowpilot.services.planner import boundary

    for name, make in SHAPES.items():
        yield name, field_from_local(make(), ORIGIN, name)
    try:
        real = load_boundary(_real_field())
    except boundary.BoundaryError:
        return
    yield "real-nl-field-188", real


def _real_field() -> Path:
    from importlib import resources

    try:
        return Path(str(resources.files("rowpilot.services.planner") / "fields" / "nl-field-188.geojson"))
    except (ModuleNotFoundError, TypeError):  # pragma: no cover
        return REAL_FIELD


def _row(plan, base, seconds: float) -> dict:
    m, b = plan.metrics, base.metrics
    reduction = 1.0 - m["non_working_length_m"] / b["non_working_length_m"] if b["non_working_length_m"] else 0.0
    return {
        "planning_time_s": round(seconds, 3),
        "area_ha": round(m["area_m2"] / 1e4, 2),
        "swath_heading_deg": m["swath_heading_deg"],
        "pattern": m["pattern"],
        "cells": m["cells"],
        "headland_passes": m["headland_passes"],
        "covered_fraction": m["covered_fraction"],
        "overlap_fraction": m["overlap_fraction"],
        "working_length_m": m["working_length_m"],
        "non_working_length_m": m["non_working_length_m"],
        "turns": m["turns"],
        "turns_by_kind": m["turns_by_kind"],
        "route_points_outside": m["route_points_outside"],
        "turns_within_min_radius": m["turns_within_min_radius"],
        "baseline": {
            "swath_heading_deg": b["swath_heading_deg"],
            "covered_fraction": b["covered_fraction"],
            "overlap_fraction": b["overlap_fraction"],
            "non_working_length_m": b["non_working_length_m"],
            "turns": b["turns"],
            "route_points_outside": b["route_points_outside"],
        },
        "non_working_reduction": round(reduction, 4),
    }


async def run(args: argparse.Namespace) -> dict:
    kinds = [VehicleKind(args.vehicle_kind)] if args.vehicle_kind else [VehicleKind.WHEELED, VehicleKind.TRACKED]
    runs = []
    for name, fld in _fields():
        if args.shape and name not in args.shape:
            continue
        for kind in kinds:
            vehicle = VehicleSpec.default(kind)
            t0 = time.perf_counter()
            plan = plan_coverage(fld, vehicle, PlannerParams())
            seconds = time.perf_counter() - t0
            base = plan_coverage(fld, vehicle, baseline_params(PlannerParams()))
            if base.headland_passes != plan.headland_passes:
                # Compare on the same headlands (the same area inside them).
                same = PlannerParams(headland_passes=max(base.headland_passes, plan.headland_passes))
                t0 = time.perf_counter()
                plan = plan_coverage(fld, vehicle, same)
                seconds = time.perf_counter() - t0
                base = plan_coverage(fld, vehicle, baseline_params(same))
            runs.append({"shape": name, "vehicle": kind.value, **_row(plan, base, seconds)})
    doc: dict = {"runs": runs}
    if runs:
        doc["min_covered_fraction"] = min(r["covered_fraction"] for r in runs)
        doc["route_points_outside"] = sum(r["route_points_outside"] for r in runs)
        doc["all_turns_within_min_radius"] = all(r["turns_within_min_radius"] for r in runs)
        irregular = [r for r in runs if r["shape"] in IRREGULAR]
        if irregular:
            doc["irregular_min_reduction"] = min(r["non_working_reduction"] for r in irregular)
            doc["irregular_mean_reduction"] = round(sum(r["non_working_reduction"] for r in irregular)
                                                    / len(irregular), 4)
            doc["irregular_below_goal"] = [f"{r['shape']}/{r['vehicle']}" for r in irregular
                                           if r["non_working_reduction"] < GOAL_REDUCTION]
    if not args.no_100ha:
        fld = field_from_local(hundred_ha(), ORIGIN, "100ha")
        times, cpus = [], []
        plan = None
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            plan = plan_coverage(fld, VehicleSpec.default(VehicleKind.WHEELED), PlannerParams())
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        assert plan is not None
        # The goal is judged on CPU time (one core): wall time counts whatever else the machine runs.
        doc["hundred_ha"] = {"planning_cpu_s": round(min(cpus), 3), "planning_time_s": round(min(times), 3),
                             "times_s": [round(t, 3) for t in times],
                             "swaths": plan.metrics["swaths"], "cells": plan.metrics["cells"],
                             "covered_fraction": plan.metrics["covered_fraction"],
                             "route_points_outside": plan.metrics["route_points_outside"],
                             "goal_s": GOAL_100HA_S, "goal_met": min(cpus) < GOAL_100HA_S}
    doc["goals"] = {"covered_fraction": GOAL_COVERED, "non_working_reduction_irregular": GOAL_REDUCTION,
                    "hundred_ha_s": GOAL_100HA_S}
    doc["stamp"] = time.time()
    return doc


def print_table(doc: dict) -> None:
    print(f"{'shape':18s} {'vehicle':8s} {'time s':>6s} {'heading':>7s} {'pattern':10s} {'covered':>8s} "
          f"{'overlap':>7s} {'non-working m':>13s} {'baseline m':>10s} {'reduction':>9s} {'turns':>5s} {'base':>5s}")
    for r in doc["runs"]:
        b = r["baseline"]
        print(f"{r['shape']:18s} {r['vehicle']:8s} {r['planning_time_s']:6.2f} {r['swath_heading_deg']:7.1f} "
              f"{r['pattern']:10s} {100 * r['covered_fraction']:7.2f}% {100 * r['overlap_fraction']:6.2f}% "
              f"{r['non_working_length_m']:13.1f} {b['non_working_length_m']:10.1f} "
              f"{100 * r['non_working_reduction']:8.1f}% {r['turns']:5d} {b['turns']:5d}")
    if "hundred_ha" in doc:
        h = doc["hundred_ha"]
        print(f"100 ha with a pond and 4 poles: {h['planning_cpu_s']} s CPU, {h['planning_time_s']} s wall "
              f"({h['swaths']} swaths, {h['cells']} cells; "
              f"goal < {h['goal_s']} s: {'met' if h['goal_met'] else 'NOT met'})")
    if "irregular_min_reduction" in doc:
        print(f"irregular shapes: non-working reduction min {100 * doc['irregular_min_reduction']:.1f} %, "
              f"mean {100 * doc['irregular_mean_reduction']:.1f} %; below the 15 % goal: "
              f"{', '.join(doc['irregular_below_goal']) or 'none'}")
