"""``rowpilot bench tracking [--json] [--plot FILE.png] [--quick]``: every controller
in the lockstep simulator (sim/lockstep.py).

* Tracked sprayer: every controller (services.navigator.controllers.CONTROLLERS)
  over the paper's 3-row orchard plan (rows 5 m apart, 70 m long, pivot turns) at
  1, 2, 3 and 4 km/h, 5 seeds each, as the paper ran it (docs/paper-orchard-navigation.md,
  "Path plan and site").
* Wheeled tractor: every controller but paper-pursuit (tracked only) over a
  3-pass field plan (80 m passes 10 m apart, U-turns) at 4, 8 and 12 km/h, 5 seeds;
  plus a line acquisition from 1 m left of the first pass at 8 km/h.

Per (vehicle, controller, speed), figures in metres: ``max_abs_xte_m``,
``mean_abs_xte_m``, ``mean_xte_m`` and ``std_xte_m`` of the measured error (GNSS
antenna to the row line, as the paper measured), ``true_max_abs_xte_m`` and
``true_mean_abs_xte_m`` of the true control point, ``true_settled_max_abs_xte_m``
(without each row's first ``settle_m``: the line acquisition after a turn),
``rows`` (per row, pooled over the runs: max, min, mean, std of the signed
measured error, as the paper's table, and the true max |xte|), and ``turns_ok``
(every headland turn ended on the next row, inside the headland and the turn
corridor). ``--quick`` runs one seed at fewer speeds (for tests).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import time
from dataclasses import dataclass

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.controllers import CONTROLLERS, PaperPursuit
from rowpilot.services.navigator.core import RowStats
from rowpilot.sim.lockstep import LockstepSettings, RunResult, field_plan, orchard_plan, run_lockstep

TRACKED_SPEEDS_KMH = (1.0, 2.0, 3.0, 4.0)
WHEELED_SPEEDS_KMH = (4.0, 8.0, 12.0)
SEEDS = 5
WHEELED_SETTLE_M = 10.0  # a pass's first 10 m: the line acquisition after the U-turn
TRACKED_CORRIDOR_M = 0.5  # turn corridor: half a metre either side of the pivot plan
WHEELED_CORRIDOR_M = 1.0
ACQUISITION_OFFSET_M = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="one seed, 2 and 4 km/h tracked, 8 km/h wheeled")
    parser.add_argument("--plot", metavar="FILE.png", help="draw path, driven track and error over distance")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--seeds", type=int, default=SEEDS, help="runs per speed (default 5)")


@dataclass(frozen=True)
class Job:
    vehicle: VehicleKind
    controller: str
    speed_kmh: float
    seed: int
    start_left_m: float = 0.0
    passes: int = 3
    trace: bool = False


def _settings(job: Job) -> LockstepSettings:
    wheeled = job.vehicle is VehicleKind.WHEELED
    return LockstepSettings(kind=job.vehicle, controller=job.controller, speed_kmh=job.speed_kmh, seed=job.seed,
                            start_left_m=job.start_left_m, start_behind_m=5.0 if wheeled else 1.0,
                            settle_m=WHEELED_SETTLE_M if wheeled else 0.0,
                            turn_corridor_m=WHEELED_CORRIDOR_M if wheeled else TRACKED_CORRIDOR_M, trace=job.trace,
                            # The supervisor's core grants auto as on the vehicle; an acquisition
                            # from outside its safe distance runs under a standing grant.
                            supervisor=job.start_left_m == 0.0)


def run_job(job: Job) -> RunResult:
    plan = field_plan(job.passes, 80.0, 10.0) if job.vehicle is VehicleKind.WHEELED else orchard_plan()
    return run_lockstep(plan, _settings(job))


def jobs(quick: bool, seeds: int) -> list[Job]:
    tracked_speeds = (2.0, 4.0) if quick else TRACKED_SPEEDS_KMH
    wheeled_speeds = (8.0,) if quick else WHEELED_SPEEDS_KMH
    n = 1 if quick else seeds
    out = [Job(VehicleKind.TRACKED, c, v, s) for c in CONTROLLERS for v in tracked_speeds for s in range(1, n + 1)]
    wheeled = [c for c in CONTROLLERS if c != PaperPursuit.name]
    out += [Job(VehicleKind.WHEELED, c, v, s) for c in wheeled for v in wheeled_speeds for s in range(1, n + 1)]
    return out


def _merge(stats: list[RowStats]) -> RowStats:
    """Pool Welford statistics (Chan et al.'s parallel formula)."""
    total = RowStats()
    for s in stats:
        if not s.count:
            continue
        if not total.count:
            total = s
            continue
        n = total.count + s.count
        delta = s.mean_m - total.mean_m
        total = RowStats(count=n, mean_m=total.mean_m + delta * s.count / n,
                         m2_m2=total.m2_m2 + s.m2_m2 + delta * delta * total.count * s.count / n,
                         max_m=max(total.max_m, s.max_m), min_m=min(total.min_m, s.min_m))
    return total


def _r(value: float, nd: int = 4) -> float | None:
    return None if not math.isfinite(value) else round(value, nd)


def summarise(group: list[RunResult]) -> dict:
    first = group[0].settings
    rows = sorted({r.row for res in group for r in res.rows})
    row_docs = []
    for row in rows:
        parts = [r for res in group for r in res.rows if r.row == row]
        m = _merge([p.measured for p in parts])
        row_docs.append({"row": row, "max_m": _r(m.max_m), "min_m": _r(m.min_m), "mean_m": _r(m.mean_m),
                         "std_m": _r(m.std_m), "true_max_abs_m": _r(max(p.truth.max_abs_m for p in parts))})
    measured = _merge([r.measured for res in group for r in res.rows])
    n_meas = sum(r.measured.count for res in group for r in res.rows)
    n_true = sum(r.truth.count for res in group for r in res.rows)
    mean_abs = sum(r.measured_mean_abs_m * r.measured.count for res in group for r in res.rows if r.measured.count)
    true_abs = sum(r.truth_mean_abs_m * r.truth.count for res in group for r in res.rows if r.truth.count)
    return {
        "vehicle": first.kind.value,
        "controller": first.controller,
        "speed_kmh": first.speed_kmh,
        "runs": len(group),
        "completed": sum(res.completed for res in group),
        # Trips of the supervisor's core (a controller that leaves the safe distance is stopped).
        "trips": sum(len(res.trips) for res in group),
        "max_abs_xte_m": _r(measured.max_abs_m),
        "mean_abs_xte_m": _r(mean_abs / n_meas if n_meas else math.nan),
        "mean_xte_m": _r(measured.mean_m),
        "std_xte_m": _r(measured.std_m),
        "true_max_abs_xte_m": _r(max(res.true_max_abs_xte_m() for res in group)),
        "true_mean_abs_xte_m": _r(true_abs / n_true if n_true else math.nan),
        "true_settled_max_abs_xte_m": _r(max(r.settled_truth.max_abs_m for res in group for r in res.rows)),
        "turn_max_abs_xte_m": _r(max((t.max_abs_xte_m for res in group for t in res.turns), default=math.nan), 3),
        "turns_ok": all(res.turns_ok and res.completed for res in group),
        "rows": row_docs,
    }


def acquisition(result: RunResult) -> dict:
    """From 1 m left of the first pass: overshoot beyond the line, distance to 0.05 m."""
    tr = result.trace
    assert tr is not None
    on = [(s, x) for s, x, row in zip(tr.s_m, tr.true_xte_m, tr.on_row) if row and s < 70.0]
    crossed = [x for s, x in on if x < 0.0]
    settled = next((s for i, (s, _) in enumerate(on) if all(abs(x) <= 0.05 for _, x in on[i:])), math.nan)
    return {"controller": result.settings.controller, "speed_kmh": result.settings.speed_kmh,
            "offset_m": ACQUISITION_OFFSET_M, "overshoot_m": _r(-min(crossed) if crossed else 0.0),
            "within_5cm_after_m": _r(settled, 2)}


async def run(args: argparse.Namespace) -> dict:
    wall0 = time.perf_counter()
    all_jobs = jobs(args.quick, args.seeds)
    wheeled = sorted({j.controller for j in all_jobs if j.vehicle is VehicleKind.WHEELED})
    acq = [Job(VehicleKind.WHEELED, c, 8.0, 1, start_left_m=ACQUISITION_OFFSET_M, passes=1, trace=True)
           for c in wheeled]
    plot_job = Job(VehicleKind.TRACKED, "rowpilot", 2.0, 1, trace=True) if args.plot else None
    work = all_jobs + acq + ([plot_job] if plot_job else [])
    with multiprocessing.get_context("fork").Pool(max(1, args.jobs)) as pool:
        results = pool.map(run_job, work, chunksize=1)
    by_key: dict[tuple, list[RunResult]] = {}
    for job, res in zip(all_jobs, results):
        by_key.setdefault((job.vehicle.value, job.controller, job.speed_kmh), []).append(res)
    doc = {
        "results": [summarise(group) for group in by_key.values()],
        "acquisition": [acquisition(res) for res in results[len(all_jobs):len(all_jobs) + len(acq)]],
        "runs": len(work),
        "cpu_s": round(sum(r.cpu_time_s for r in results), 1),
        "wall_s": round(time.perf_counter() - wall0, 1),
        "jobs": args.jobs,
    }
    if plot_job is not None:
        plot(results[-1], args.plot)
        doc["plot"] = args.plot
    return doc


def print_table(doc: dict) -> None:
    """The paper's table: per speed and row, max / min / mean / std of the measured error."""
    for res in doc["results"]:
        print(f"{res['vehicle']} {res['controller']} {res['speed_kmh']:g} km/h, {res['runs']} runs: "
              f"max|xte| {res['max_abs_xte_m']} m, mean|xte| {res['mean_abs_xte_m']} m "
              f"(true {res['true_max_abs_xte_m']} / {res['true_mean_abs_xte_m']} m), turns ok: {res['turns_ok']}")
        for row in res["rows"]:
            print(f"    row {row['row']}: max {row['max_m']:+.3f} min {row['min_m']:+.3f} "
                  f"mean {row['mean_m']:+.3f} std {row['std_m']:.3f}  (true max|xte| {row['true_max_abs_m']:.3f})")
    for acq in doc["acquisition"]:
        print(f"wheeled {acq['controller']} acquisition from {acq['offset_m']} m at {acq['speed_kmh']:g} km/h: "
              f"overshoot {acq['overshoot_m']} m, within 5 cm after {acq['within_5cm_after_m']} m")
    print(f"{doc['runs']} runs, {doc['cpu_s']} s CPU, {doc['wall_s']} s wall on {doc['jobs']} processes")


def plot(result: RunResult, filename: str) -> None:
    """Path, driven track and the error over distance (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.trace
    assert tr is not None
    plan = orchard_plan()
    fig, (ax_map, ax_err) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1, 2]})
    for seg in plan.path.segments:
        n = 20
        pts = [seg.point_at(seg.length_m * i / n) for i in range(n + 1)]
        ax_map.plot([p[0] for p in pts], [p[1] for p in pts], color="0.6", lw=1)
    ax_map.plot(tr.east_m, tr.north_m, color="tab:blue", lw=0.8, label="driven (true control point)")
    ax_map.set_aspect("equal")
    ax_map.set_xlabel("east (m)")
    ax_map.set_ylabel("north (m)")
    ax_map.legend(loc="lower right", fontsize=8)
    s = result.settings
    ax_map.set_title(f"{s.kind.value}, {s.controller}, {s.speed_kmh:g} km/h")
    rows_s = [x for x, on in zip(tr.s_m, tr.on_row) if on]
    ax_err.plot(rows_s, [x for x, on in zip(tr.measured_xte_m, tr.on_row) if on], ".", ms=1.5,
                label="measured (antenna)")
    ax_err.plot(rows_s, [x for x, on in zip(tr.true_xte_m, tr.on_row) if on], ".", ms=1.5, label="true")
    ax_err.axhline(0.3, color="tab:red", lw=0.8)
    ax_err.axhline(-0.3, color="tab:red", lw=0.8)
    ax_err.set_xlabel("distance along the plan (m), rows only")
    ax_err.set_ylabel("lateral error (m), + left")
    ax_err.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(filename, dpi=110)
    plt.close(fig)
