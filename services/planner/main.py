"""``rowpilot plan``: a field boundary to a coverage mission (and GeoJSON, PNG, metrics).

    rowpilot plan FIELD.geojson|.kml|TASKDATA.XML|.shp --vehicle-kind wheeled --out plan/
        [--width 6] [--turn-radius 4.5] [--headland-passes 1] [--heading 12.5 | --objective turns]
        [--pattern auto|serpentine|skip] [--skip 2] [--headland last] [--speed-kmh 8] [--no-png]

Writes ``mission.json`` (the navigator's mission file), ``plan.geojson``,
``metrics.json`` and ``preview.png`` into ``--out`` and prints the metrics.
Exit 2 with one line naming the file and the feature for bad input.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path as FilePath

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime.errors import ConfigError, ServiceError

log = logging.getLogger(__name__)

EXIT_OK, EXIT_USAGE = 0, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("boundary", nargs="?", default=None,
                        help="field boundary: .geojson/.json, .kml, ISOXML TASKDATA.XML or .shp "
                             "(optional with --ab-curve: the passes are clipped to it)")
    parser.add_argument("--ab-curve", metavar="FILE",
                        help="curved guidance: an AB curve (CSV of waypoints or a GeoJSON line, e.g. a recorded "
                             "drive) and its offset passes instead of straight swaths")
    parser.add_argument("--passes-left", type=int, default=0, help="--ab-curve: offset passes left of the curve")
    parser.add_argument("--passes-right", type=int, default=0, help="--ab-curve: offset passes right of the curve")
    parser.add_argument("--smooth-m", type=float, default=4.0, help="--ab-curve: smoothing window (m)")
    parser.add_argument("--out", default="rowpilot-plan", help="output directory (default ./rowpilot-plan)")
    parser.add_argument("--vehicle-kind", choices=[k.value for k in VehicleKind], default=None,
                        help="vehicle kind (default: the config's, else wheeled)")
    parser.add_argument("--width", type=float, help="working width in m (default: wheeled 6, tracked 5)")
    parser.add_argument("--turn-radius", type=float,
                        help="minimum turn radius in m (default: the config's, else wheeled 4.5, tracked 0.5)")
    parser.add_argument("--headland-passes", type=int, default=1, help="at least this many headland passes")
    parser.add_argument("--heading", type=float, help="swath heading in degrees from north (AB); default searched")
    parser.add_argument("--objective", choices=["turns", "non-working"], default="non-working",
                        help="what the heading search minimises (default non-working distance)")
    parser.add_argument("--pattern", choices=["auto", "serpentine", "skip"], default="auto")
    parser.add_argument("--skip", type=int, help="with --pattern skip: swaths skipped (default the best)")
    parser.add_argument("--headland", choices=["first", "last"], default="first",
                        help="drive the headland passes first or last")
    parser.add_argument("--speed-kmh", type=float, default=8.0, help="speed for the time estimate")
    parser.add_argument("--origin", metavar="LAT,LON[,ALT]",
                        help="local frame origin: the vehicle's GNSS origin (default: --config's [gnss] origin, "
                             "else the first boundary vertex; the mission stores it)")
    parser.add_argument("--field-id", help="ISOXML: the PFD id or designator (default the first with a boundary)")
    parser.add_argument("--mission-id", help="mission id (default the field's name)")
    parser.add_argument("--baseline", action="store_true",
                        help="plan the comparison baseline (longest edge, plain serpentine) instead")
    parser.add_argument("--no-png", action="store_true", help="skip the PNG preview")


def run(args: argparse.Namespace) -> int:
    from rowpilot.services.runtime.service import setup_logging

    setup_logging(getattr(args, "log_level", "WARNING") or "WARNING")
    try:
        from rowpilot.services.planner.boundary import load_boundary
        from rowpilot.services.planner.coverage import PlannerParams, VehicleSpec, baseline_params, plan_coverage
        from rowpilot.services.planner.export import write_outputs
    except ImportError as err:
        print(f"plan: needs the plan extra (pip install 'rowpilot[plan]'): {err}", file=sys.stderr)
        return EXIT_USAGE
    try:
        vehicle = _vehicle(args, VehicleSpec)
        params = PlannerParams(headland_passes=args.headland_passes, swath_heading_deg=args.heading,
                               objective=args.objective, pattern=args.pattern, skip=args.skip,
                               headland_order=args.headland, speed_kmh=args.speed_kmh)
        if args.baseline:
            params = baseline_params(params)
        if args.ab_curve:
            plan = _curve_plan(args, vehicle, params, load_boundary)
        elif args.boundary is None:
            raise ConfigError("a boundary file (or --ab-curve FILE) is needed")
        else:
            field = load_boundary(args.boundary, args.field_id, _origin(args))
            plan = plan_coverage(field, vehicle, params)
        files = write_outputs(plan, args.out, args.mission_id or plan.field.name, png=not args.no_png)
    except ServiceError as err:
        print(f"plan: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps({"files": files, "metrics": plan.metrics}, indent=2))
    return EXIT_OK


def _curve_plan(args: argparse.Namespace, vehicle, params, load_boundary):
    from rowpilot.services.planner.guidance import load_ab_curve, plan_ab_curve

    for name in ("passes_left", "passes_right"):
        if not 0 <= getattr(args, name) <= 200:
            raise ConfigError(f"--{name.replace('_', '-')} = {getattr(args, name)} must be in 0..200")
    if not 0.0 <= args.smooth_m <= 100.0:
        raise ConfigError(f"--smooth-m = {args.smooth_m} must be in [0, 100] m")
    origin = _origin(args)
    field = load_boundary(args.boundary, args.field_id, origin) if args.boundary else None
    frame = origin or (field.origin if field is not None else None)
    points = load_ab_curve(args.ab_curve, frame)
    if frame is None:
        from rowpilot.protocol.geodesy import LocalFrame

        frame = LocalFrame(0.0, 0.0, 0.0)  # a curve in local metres: no geographic origin known
    return plan_ab_curve(points, frame, vehicle, args.passes_left, args.passes_right, params, field,
                         args.smooth_m, FilePath(args.ab_curve).stem)


def _origin(args: argparse.Namespace):
    import math

    from rowpilot.protocol.geodesy import LocalFrame

    if args.origin:
        try:
            parts = [float(p) for p in args.origin.split(",")]
            if len(parts) not in (2, 3):
                raise ValueError("expected LAT,LON or LAT,LON,ALT")
            return LocalFrame(parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)
        except ValueError as err:
            raise ConfigError(f"--origin {args.origin!r}: {err}") from err
    if getattr(args, "config", None):
        from rowpilot.services.runtime.config import load_vehicle_config

        g = load_vehicle_config(FilePath(args.config)).gnss
        if math.isfinite(g.origin_lat_deg) and math.isfinite(g.origin_lon_deg):
            return LocalFrame(g.origin_lat_deg, g.origin_lon_deg, g.origin_alt_m)
    return None


def _vehicle(args: argparse.Namespace, spec_type):
    """From the options, over the vehicle config's (when --config is given), over the defaults."""
    kind = VehicleKind(args.vehicle_kind) if args.vehicle_kind else None
    radius = None
    if getattr(args, "config", None):
        from rowpilot.services.runtime.config import load_vehicle_config

        cfg = load_vehicle_config(FilePath(args.config))
        kind = kind or cfg.kind
        if cfg.kind is VehicleKind.TRACKED:
            radius = cfg.tracked.track_distance_m / 2.0
        else:  # wheeled, or an ISOBUS tractor (a wheeled chassis)
            radius = cfg.wheeled.min_turn_radius_m
    base = spec_type.default(kind or VehicleKind.WHEELED)
    return spec_type(base.kind, args.width if args.width is not None else base.working_width_m,
                     args.turn_radius if args.turn_radius is not None else (radius or base.min_turn_radius_m),
                     base.pivot_offset_m, base.reversal_gap_m)
