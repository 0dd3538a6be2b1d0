"""``rowpilot bench curve [--json]``: tracking an AB curve and its offset passes (lockstep).

The AB curve: 30 m straight, a half circle of 25 m radius, 30 m straight back
(a U-shaped contour line), as a polyline through ``rowpilot plan --ab-curve``'s
guidance (smoothed, arc chain); its offset passes one working width (6 m)
either side (radius 19 m and 31 m) and the turns between them form one mission.
The wheeled tractor drives it at 8 km/h with the rowpilot controller in the
lockstep simulator (the shipped navigator, steering and supervisor cores, the
ECU firmware and plant, all sensor noise), ``--seeds`` seeds. Figures: the true
control point's largest and mean |xte| on the curved part of each pass (the
first 10 m of every pass left out: the line acquisition after a turn), and on
the 25 m AB curve alone (one pass, from 5 m behind its start). Goal (issue):
25 m radius at 8 km/h, max true |xte| <= 0.08 m.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.planner.coverage import VehicleSpec
from rowpilot.services.planner.guidance import plan_ab_curve
from rowpilot.sim.coverage import as_field_plan
from rowpilot.sim.lockstep import LockstepSettings, run_lockstep

GOAL_M = 0.08
RADIUS_M = 25.0
SETTLE_M = 10.0


def u_curve(radius_m: float = RADIUS_M, straight_m: float = 30.0) -> list[tuple[float, float]]:
    pts = [(0.0, 0.5 * i) for i in range(int(straight_m / 0.5))]
    n = max(8, int(math.pi * radius_m / 0.5))
    pts += [(radius_m - radius_m * math.cos(math.pi * i / n), straight_m + radius_m * math.sin(math.pi * i / n))
            for i in range(n + 1)]
    pts += [(2.0 * radius_m, straight_m - 0.5 * i) for i in range(1, int(straight_m / 0.5) + 1)]
    return pts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--speed-kmh", type=float, default=8.0)
    parser.add_argument("--no-offsets", action="store_true", help="only the AB curve, not its offset passes")


def curve_figures(path, result) -> dict:
    """Per row: max and mean true |xte| where the path curves, beyond the first 10 m of the row."""
    tr = result.trace
    s = np.array(tr.s_m)
    xte = np.abs(np.array(tr.true_xte_m))
    rows: dict[int, dict] = {}
    for seg_index, seg in enumerate(path.segments):
        if seg.row is None or seg.kind.value != "row":
            continue
        rows.setdefault(seg.row, {"start": path.segment_start_m(seg_index), "end": 0.0, "curved": []})
        r = rows[seg.row]
        r["end"] = path.segment_start_m(seg_index) + seg.length_m
        if abs(seg.curvature_1pm) > 1e-3:
            r["curved"].append((path.segment_start_m(seg_index), path.segment_start_m(seg_index) + seg.length_m))
    out = {}
    for row, r in rows.items():
        lo = r["start"] + SETTLE_M
        mask = np.zeros(len(s), dtype=bool)
        for a, b in r["curved"]:
            mask |= (s >= max(a, lo)) & (s < b)
        radius = [1.0 / abs(path.curvature_at((a + b) / 2.0)) for a, b in r["curved"]]
        out[row] = {"radius_m": round(float(np.median(radius)), 1) if radius else None,
                    "max_abs_xte_m": round(float(xte[mask].max()), 4) if mask.any() else None,
                    "mean_abs_xte_m": round(float(xte[mask].mean()), 4) if mask.any() else None,
                    "samples": int(mask.sum())}
    return out


async def run(args: argparse.Namespace) -> dict:
    vehicle = VehicleSpec.default(VehicleKind.WHEELED)
    origin = LocalFrame(52.0, 5.0, 0.0)
    single = plan_ab_curve(u_curve(), origin, vehicle, 0, 0)
    runs = []
    t0 = time.process_time()
    for name, plan in [("ab-curve", single)] + ([] if args.no_offsets else
                                               [("with-offsets", plan_ab_curve(u_curve(), origin, vehicle, 1, 1))]):
        for seed in range(1, args.seeds + 1):
            res = run_lockstep(as_field_plan(plan.path, VehicleKind.WHEELED),
                               LockstepSettings(kind=VehicleKind.WHEELED, speed_kmh=args.speed_kmh, seed=seed,
                                                start_behind_m=5.0, trace=True))
            figures = curve_figures(plan.path, res)
            runs.append({"mission": name, "seed": seed, "completed": res.completed, "trips": len(res.trips),
                         "rows": [{"row": k, **v} for k, v in sorted(figures.items())]})
    ab = [row for r in runs if r["mission"] == "ab-curve" for row in r["rows"]]
    worst = max(x["max_abs_xte_m"] for x in ab if x["max_abs_xte_m"] is not None)
    doc = {"speed_kmh": args.speed_kmh, "radius_m": RADIUS_M, "runs": runs,
           "ab_curve_max_abs_xte_m": worst,
           "ab_curve_mean_abs_xte_m": round(float(np.mean([x["mean_abs_xte_m"] for x in ab])), 4),
           "goal_m": GOAL_M, "goal_met": worst <= GOAL_M and all(r["completed"] for r in runs),
           "cpu_s": round(time.process_time() - t0, 1), "stamp": time.time()}
    offsets = [row for r in runs if r["mission"] == "with-offsets" for row in r["rows"]]
    if offsets:
        by_radius: dict[float, list] = {}
        for x in offsets:
            by_radius.setdefault(x["radius_m"], []).append(x)
        doc["offset_passes"] = [{"radius_m": rad, "max_abs_xte_m": max(x["max_abs_xte_m"] for x in xs),
                                 "mean_abs_xte_m": round(float(np.mean([x["mean_abs_xte_m"] for x in xs])), 4)}
                                for rad, xs in sorted(by_radius.items())]
    return doc


def print_table(doc: dict) -> None:
    print(f"AB curve, radius {doc['radius_m']} m, {doc['speed_kmh']} km/h, wheeled, rowpilot controller "
          f"({len([r for r in doc['runs'] if r['mission'] == 'ab-curve'])} seeds): "
          f"max true |xte| {doc['ab_curve_max_abs_xte_m']:.3f} m, mean {doc['ab_curve_mean_abs_xte_m']:.4f} m "
          f"(goal <= {doc['goal_m']} m: {'met' if doc['goal_met'] else 'NOT met'})")
    for p in doc.get("offset_passes", []):
        print(f"  offset pass, radius {p['radius_m']} m: max {p['max_abs_xte_m']:.3f} m, mean {p['mean_abs_xte_m']:.4f} m")
    print(f"  {doc['cpu_s']} s CPU")
