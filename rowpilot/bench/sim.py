"""``rowpilot bench sim [--json]``: how fast the lockstep simulator runs.

The paper's full 3-row orchard run (rows 5 m apart, 70 m long, pivot turns;
228 m) at 2 km/h with the tracked sprayer, once per controller, and a wheeled
3-pass field run at 8 km/h. Speed is simulated time over this process's CPU time
(x real time on one core: other load on the machine does not count against it);
wall-clock figures are given too. Goal: the orchard run at least 200x
faster than real time.
"""

from __future__ import annotations

import argparse
import time

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.controllers import CONTROLLERS
from rowpilot.sim.lockstep import LockstepSettings, field_plan, orchard_plan, run_lockstep

GOAL_X = 200.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--no-wheeled", action="store_true", help="skip the (slower, 1 kHz ECU) wheeled run")


def _figures(result, label: str) -> dict:
    return {
        "run": label,
        "completed": result.completed,
        "distance_m": round(result.path_length_m, 1),
        "sim_s": round(result.sim_time_s, 1),
        "cpu_s": round(result.cpu_time_s, 3),
        "wall_s": round(result.wall_time_s, 3),
        "x_real_time_cpu": round(result.speedup, 1),
        "x_real_time_wall": round(result.sim_time_s / result.wall_time_s, 1),
    }


async def run(args: argparse.Namespace) -> dict:
    runs = []
    for name in CONTROLLERS:
        res = run_lockstep(orchard_plan(), LockstepSettings(controller=name, speed_kmh=2.0, seed=args.seed))
        runs.append(_figures(res, f"tracked orchard 3 rows, 2 km/h, {name}"))
    if not args.no_wheeled:
        res = run_lockstep(field_plan(3, 80.0, 10.0), LockstepSettings(kind=VehicleKind.WHEELED, controller="rowpilot",
                                                                        speed_kmh=8.0, seed=args.seed,
                                                                        start_behind_m=5.0))
        runs.append(_figures(res, "wheeled field 3 passes, 8 km/h, rowpilot (ECU at 1 kHz)"))
    orchard = [r for r in runs if r["run"].startswith("tracked")]
    slowest = min(r["x_real_time_cpu"] for r in orchard)
    return {"runs": runs, "orchard_slowest_x_real_time": slowest, "goal_x": GOAL_X,
            "goal_met": slowest >= GOAL_X, "stamp": time.time()}


def print_table(doc: dict) -> None:
    for r in doc["runs"]:
        print(f"{r['run']}: {r['distance_m']} m, {r['sim_s']} s simulated in {r['cpu_s']} s CPU "
              f"({r['x_real_time_cpu']}x real time; wall {r['wall_s']} s, {r['x_real_time_wall']}x)"
              f"{'' if r['completed'] else ' NOT COMPLETED'}")
    print(f"slowest orchard run {doc['orchard_slowest_x_real_time']}x real time "
          f"(goal {doc['goal_x']:g}x: {'met' if doc['goal_met'] else 'NOT met'})")
