"""Coverage missions in the lockstep simulator: any navigator path as a :class:`FieldPlan`.

:func:`sim.lockstep.run_lockstep` takes a serpentine ``FieldPlan``; a coverage plan
(``rowpilot plan``: headland passes, swaths, turns, transits) is a path without
serpentine parameters. :func:`as_field_plan` wraps one: the "first row" of the
parameters is the path's first metre (the lockstep's turn-depth figure is
measured along it, so it means nothing here and the headland is set wide), and
the run's row, turn and decision records work on the path's own rows.
"""

from __future__ import annotations

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.paths import Path
from rowpilot.services.navigator.plans import FieldPlan, PlanParams, Side, TurnShape

__all__ = ["as_field_plan", "rows_in_order"]


def as_field_plan(path: Path, kind: VehicleKind, min_turn_radius_m: float = 4.5) -> FieldPlan:
    a = path.point_at(0.0)
    b = path.point_at(min(1.0, path.length_m))
    params = PlanParams(a_east_m=a[0], a_north_m=a[1], b_east_m=b[0], b_north_m=b[1], row_spacing_m=1.0,
                        row_count=1, side=Side.RIGHT, vehicle_kind=kind, headland_width_m=1000.0,
                        min_turn_radius_m=min_turn_radius_m)
    shape = TurnShape.PIVOT if VehicleKind(kind) is VehicleKind.TRACKED else TurnShape.U_TURN
    return FieldPlan(params, path, shape, 0.0)


def rows_in_order(decisions) -> list[int]:
    """The rows the navigator started, in the order it announced them."""
    return [d.row for d in decisions if d.source == "navigator" and d.what == "row_started"]
