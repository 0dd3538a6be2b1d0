"""The demo's mission and vehicle config (pure): what ``rowpilot demo`` runs.

``field`` (``rowpilot demo --field FILE``): a coverage plan of a field boundary
(``rowpilot plan``, docs/planning.md; the shipped default is
services/planner/fields/demo-field.geojson, a 24 x 20 m field for about four
minutes at 2 km/h), planned in the demo's local frame. Otherwise, tracked
(default): the orchard sprayer of the orchard paper on a short section of its
orchard: ``rows`` rows of ``row_length_m`` 5 m apart with the paper's
pivot turns at the headland, at 2 km/h, so that two rows and a turn take under
three minutes. Wheeled: the tractor on a field plan with U-turns at 8 km/h.
The vehicle starts a little off the first row's line and behind its start, so
the run includes a line acquisition.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator.mission import Mission, mission_from_plan
from rowpilot.services.navigator.paths import Path as NavPath
from rowpilot.services.navigator.plans import PlanParams, Side, plan_field

ORIGIN = (39.9, 116.3, 50.0)  # local frame origin of the demo (shared by the sim and the gnss service)


@dataclass(frozen=True)
class DemoScenario:
    kind: VehicleKind
    rows: int
    row_length_m: float
    row_spacing_m: float
    speed_kmh: float
    start_offset_m: float = 0.15  # to the right of the first row's line
    start_behind_m: float = 1.0
    # The orchard's D0 = 0.3 m (free lane 2.5 m, vehicle 1.8 m wide); a field
    # tractor's corridor is set per implement (deploy/vehicles/tractor.toml: 0.5 m).
    safe_distance_m: float = 0.3
    field: str | None = None  # a boundary file: the mission is its coverage plan

    @classmethod
    def default(cls, kind: VehicleKind, rows: int | None = None, row_length_m: float | None = None,
                speed_kmh: float | None = None, field: str | None = None) -> "DemoScenario":
        if kind is VehicleKind.TRACKED:
            scenario = cls(kind, rows or 2, row_length_m or 20.0, 5.0, speed_kmh or 2.0)
        else:
            scenario = cls(kind, rows or 2, row_length_m or 50.0, 12.0, speed_kmh or 5.0, start_offset_m=0.3,
                           safe_distance_m=0.5)
        if field is None:
            return scenario
        scenario = replace(scenario, field=field, start_offset_m=0.1, start_behind_m=1.5)
        rows_in_plan = {s.row for s in scenario._field_mission.path.segments if s.row is not None}
        return replace(scenario, rows=len(rows_in_plan))

    @cached_property
    def _field_mission(self) -> Mission:
        """The coverage plan of ``field`` in the demo's frame (the plan extra: shapely)."""
        from rowpilot.services.planner.boundary import load_boundary
        from rowpilot.services.planner.coverage import VehicleSpec, plan_coverage

        assert self.field is not None
        fld = load_boundary(self.field, origin=LocalFrame(*ORIGIN))
        plan = plan_coverage(fld, VehicleSpec.default(self.kind))
        return Mission(f"demo-{self.kind.value}-{fld.name}", plan.path, LocalFrame(*ORIGIN), None)

    @property
    def summary(self) -> str:
        if self.field is not None:
            return f"field {Path(self.field).name}, {self.rows} passes and swaths, {self.path_length_m():.0f} m"
        return f"{self.rows} rows x {self.row_length_m:.0f} m"

    def plan_params(self) -> PlanParams:
        return PlanParams(a_east_m=0.0, a_north_m=0.0, b_east_m=0.0, b_north_m=self.row_length_m,
                          row_spacing_m=self.row_spacing_m, row_count=self.rows, side=Side.RIGHT,
                          vehicle_kind=self.kind,
                          headland_width_m=8.0 if self.kind is VehicleKind.TRACKED else 12.0,
                          # The steer-ready tractor's curvature limit is 0.2 1/m ([curvature]): its
                          # U-turns are 6 m (0.17 1/m), one row spacing across.
                          min_turn_radius_m=6.0 if self.kind is VehicleKind.ISOBUS else 4.5)

    def mission(self) -> Mission:
        if self.field is not None:
            return self._field_mission
        return mission_from_plan(plan_field(self.plan_params()), f"demo-{self.kind.value}-{self.rows}rows",
                                 LocalFrame(*ORIGIN))

    def start(self) -> tuple[float, float, float]:
        """Start pose of the control point: (east, north, heading): ``start_behind_m`` before the
        mission's first segment and ``start_offset_m`` to the right of its line."""
        if self.field is None:
            return (self.start_offset_m, -self.start_behind_m, 0.0)
        path: NavPath = self.mission().path
        first = path.segments[0]
        a = first.angle_at(0.0)
        x0, y0 = first.start
        b, r = self.start_behind_m, self.start_offset_m
        east = x0 - b * math.cos(a) + r * math.sin(a)
        north = y0 - b * math.sin(a) - r * math.cos(a)
        return (east, north, (90.0 - math.degrees(a)) % 360.0)

    def path_length_m(self) -> float:
        return self.mission().path.length_m


def vehicle_toml(scenario: DemoScenario, vehicle: str, endpoint: str, devices: dict[str, str],
                 event_log: str, mission_file: str) -> str:
    """The demo vehicle's config, pointing at the simulator's devices."""
    lat, lon, alt = ORIGIN
    common = f'''# Written by rowpilot demo.
[vehicle]
id = "{vehicle}"
kind = "{scenario.kind.value}"

[zenoh]
mode = "client"
connect = ["{endpoint}"]
lease_ms = 1000

[gnss]
port = "{devices["gnss"]}"
baud = 115200
origin_lat_deg = {lat}
origin_lon_deg = {lon}
origin_alt_m = {alt}

[compass]
port = "{devices["compass"]}"
baud = 38400
protocol = "tcm"

[antenna]
height_m = 1.4

[navigator]
mission = "{mission_file}"

[security]
grant_key_file = "{Path(event_log).with_name("grant.key")}"

[supervisor]
event_log = "{event_log}"
safe_distance_m = {scenario.safe_distance_m}
min_speed_mps = 0.1
max_speed_mps = {max(scenario.speed_kmh / 3.6 * 1.5, 1.0):.2f}
'''
    if scenario.kind is VehicleKind.TRACKED:
        return common + f'''
[serial_steering]
port = "{devices["steering"]}"
baud = 115200
'''
    if scenario.kind is VehicleKind.ISOBUS:
        # GMI comes every 100 ms: the supervisor's steer/status deadline is three of them.
        return common.replace("min_speed_mps = 0.1\n", "min_speed_mps = 0.1\nstatus_timeout_s = 0.35\n") + f'''
[wheeled]
min_turn_radius_m = 6.0

[isobus]
interface = "slcan"
channel = "{devices["isobus"]}"
bitrate = 250000

[curvature]
max_1pm = 0.2
rate_1pms = 0.15
'''
    return common + f'''
[can]
interface = "slcan"
channel = "{devices["ecu"]}"
bitrate = 500000
'''
