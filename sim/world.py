"""Simulated worlds: orchard and open field layouts, terrain attitude, frame helpers.

Pure geometry, no I/O. Frame: local east/north metres (x east, y north). Headings
are degrees clockwise from north (the spec's psi); internal yaw is the
mathematical angle (rad, counter-clockwise from east).

Orchard (spec docs/paper-orchard-navigation.md, "Path plan and site"): tree
rows 5 m apart and 70 m long, lanes between them with about 2.5 m free between the
canopies, headlands at both ends. Trees stand along each row at about 3 m.

Terrain: a smooth random height field (a few Fourier modes with random
directions, wavelengths and phases, drawn from the caller's numpy Generator) plus
an optional constant side slope; `terrain_attitude` turns the local gradient into
the roll and pitch of a vehicle with a given heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "OpenField",
    "Orchard",
    "OrchardLayout",
    "Segment",
    "Terrain",
    "arc_pose_step",
    "heading_deg_from_yaw_rad",
    "yaw_rad_from_heading_deg",
]

Point = tuple[float, float]


# --------------------------------------------------------------------------- frames


def heading_deg_from_yaw_rad(yaw_rad: float) -> float:
    """Mathematical yaw (CCW from east) -> heading (deg clockwise from north, 0..360)."""
    return (90.0 - math.degrees(yaw_rad)) % 360.0


def yaw_rad_from_heading_deg(heading_deg: float) -> float:
    return math.radians(90.0 - heading_deg)


def arc_pose_step(
    x_m: float,
    y_m: float,
    yaw_rad: float,
    speed_mps: float,
    yaw_rate_radps: float,
    dt_s: float,
    lateral_mps: float = 0.0,
) -> tuple[float, float, float]:
    """Exact pose after dt at constant speed and yaw rate, plus a sideways slip (positive left).

    Exact arcs keep turn radii right whatever the step; a yaw change under 1e-9 rad
    uses the straight-line limit (avoids dividing by a tiny yaw rate).
    """
    yaw_change = yaw_rate_radps * dt_s
    new_yaw = yaw_rad + yaw_change
    mid = yaw_rad + 0.5 * yaw_change
    if abs(yaw_change) < 1e-9:
        dx = speed_mps * dt_s * math.cos(mid)
        dy = speed_mps * dt_s * math.sin(mid)
    else:
        radius = speed_mps / yaw_rate_radps
        dx = radius * (math.sin(new_yaw) - math.sin(yaw_rad))
        dy = -radius * (math.cos(new_yaw) - math.cos(yaw_rad))
    if lateral_mps != 0.0:
        dx -= lateral_mps * dt_s * math.sin(mid)
        dy += lateral_mps * dt_s * math.cos(mid)
    return x_m + dx, y_m + dy, new_yaw


@dataclass(frozen=True)
class Segment:
    """A straight path segment from start to end (east/north metres)."""

    start: Point
    end: Point

    @property
    def length_m(self) -> float:
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])

    @property
    def heading_deg(self) -> float:
        return heading_deg_from_yaw_rad(math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0]))


# --------------------------------------------------------------------------- orchard


@dataclass(frozen=True)
class OrchardLayout:
    row_spacing_m: float = 5.0  # spec: row spacing 5 m
    row_length_m: float = 70.0  # spec: row length 70 m
    tree_rows: int = 7  # assumed: 6 lanes, room for the spec's 3-consecutive-row runs and more
    tree_spacing_m: float = 3.0  # assumed: typical in-row spacing of a cherry orchard
    canopy_width_m: float = 2.5  # spec: free lane about 2.5 m of the 5 m spacing
    headland_width_m: float = 8.0  # assumed: room for the 0.5 m-radius pivot turns and the machine
    tree_jitter_m: float = 0.1  # assumed: planting position scatter (1 sigma)
    origin: Point = (0.0, 0.0)  # south end of the westmost tree row

    @property
    def free_lane_width_m(self) -> float:
        return self.row_spacing_m - self.canopy_width_m

    @property
    def canopy_radius_m(self) -> float:
        return 0.5 * self.canopy_width_m

    @property
    def lanes(self) -> int:
        return self.tree_rows - 1


@dataclass(frozen=True, eq=False)
class Orchard:
    """Tree rows running north; lane i lies between tree rows i and i + 1."""

    layout: OrchardLayout
    trees_xy: np.ndarray  # (N, 2) trunk positions, east/north

    @classmethod
    def generate(cls, layout: OrchardLayout, rng: np.random.Generator) -> Orchard:
        per_row = int(math.floor(layout.row_length_m / layout.tree_spacing_m)) + 1
        along = np.arange(per_row) * layout.tree_spacing_m
        rows = [
            np.column_stack((np.full(per_row, layout.origin[0] + i * layout.row_spacing_m), layout.origin[1] + along))
            for i in range(layout.tree_rows)
        ]
        trees = np.vstack(rows)
        if layout.tree_jitter_m > 0.0:
            trees = trees + rng.normal(0.0, layout.tree_jitter_m, size=trees.shape)
        return cls(layout=layout, trees_xy=trees)

    def tree_row_east_m(self, row: int) -> float:
        return self.layout.origin[0] + row * self.layout.row_spacing_m

    def lane_centre_east_m(self, lane: int) -> float:
        if not 0 <= lane < self.layout.lanes:
            raise ValueError(f"lane {lane} outside 0..{self.layout.lanes - 1}")
        return self.tree_row_east_m(lane) + 0.5 * self.layout.row_spacing_m

    def lane_centreline(self, lane: int, northbound: bool = True) -> Segment:
        """Lane centre line from headland edge to headland edge."""
        east = self.lane_centre_east_m(lane)
        south, north = self.layout.origin[1], self.layout.origin[1] + self.layout.row_length_m
        return Segment((east, south), (east, north)) if northbound else Segment((east, north), (east, south))

    def headland_centre_north_m(self, north_end: bool) -> float:
        """Centre line of the headland beyond the north or south end of the rows."""
        half = 0.5 * self.layout.headland_width_m
        if north_end:
            return self.layout.origin[1] + self.layout.row_length_m + half
        return self.layout.origin[1] - half

    def min_distance_to_trees(self, x_m: float, y_m: float) -> float:
        """Distance from a point to the nearest trunk (m)."""
        deltas = self.trees_xy - np.array((x_m, y_m))
        return float(np.sqrt(np.min(np.einsum("ij,ij->i", deltas, deltas))))

    def min_clearance_to_canopy(self, x_m: float, y_m: float) -> float:
        """Distance from a point to the nearest canopy edge (negative inside a canopy)."""
        return self.min_distance_to_trees(x_m, y_m) - self.layout.canopy_radius_m


# --------------------------------------------------------------------------- open field


@dataclass(frozen=True)
class OpenField:
    """Rectangular field with straight passes running north-south, side by side eastwards."""

    width_m: float = 60.0  # assumed: east-west extent
    length_m: float = 200.0  # assumed: north-south extent
    pass_spacing_m: float = 6.0  # assumed: typical sprayer/implement working width
    headland_width_m: float = 12.0  # assumed: tractor turning room at both ends
    origin: Point = (0.0, 0.0)  # south-west corner

    def pass_count(self) -> int:
        return int(math.floor(self.width_m / self.pass_spacing_m))

    def pass_lines(self) -> list[Segment]:
        """Passes between the headlands, alternating north- and southbound (serpentine order)."""
        south = self.origin[1] + self.headland_width_m
        north = self.origin[1] + self.length_m - self.headland_width_m
        lines = []
        for i in range(self.pass_count()):
            east = self.origin[0] + (i + 0.5) * self.pass_spacing_m
            lines.append(Segment((east, south), (east, north)) if i % 2 == 0 else Segment((east, north), (east, south)))
        return lines

    def contains(self, x_m: float, y_m: float) -> bool:
        return 0.0 <= x_m - self.origin[0] <= self.width_m and 0.0 <= y_m - self.origin[1] <= self.length_m


# --------------------------------------------------------------------------- terrain


def _empty() -> np.ndarray:
    return np.zeros(0)


@dataclass(frozen=True, eq=False)
class Terrain:
    """Height z(x, y) = sum_k a_k sin(k_k . p + phi_k) + g_side . p (m)."""

    wavevectors_rad_per_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2)
    amplitudes_m: np.ndarray = field(default_factory=_empty)  # (K,)
    phases_rad: np.ndarray = field(default_factory=_empty)  # (K,)
    side_slope_gradient: Point = (0.0, 0.0)  # constant dz/dx, dz/dy

    @classmethod
    def flat(cls) -> Terrain:
        return cls()

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        *,
        slope_amplitude_deg: float = 3.0,  # assumed: gentle orchard/field undulation, a few degrees
        modes: int = 6,
        wavelength_min_m: float = 20.0,  # assumed: undulations longer than the vehicle
        wavelength_max_m: float = 80.0,
        side_slope_deg: float = 0.0,
        side_slope_downhill_heading_deg: float = 90.0,
    ) -> Terrain:
        """Random smooth terrain whose undulation never exceeds `slope_amplitude_deg` of slope.

        Each mode k gets a share w_k (sum 1) of tan(slope amplitude) as its maximum
        slope a_k |k_k|, so the summed gradient is bounded by tan(amplitude).
        The side slope falls towards `side_slope_downhill_heading_deg`.
        """
        wavelengths = rng.uniform(wavelength_min_m, wavelength_max_m, size=modes)
        directions = rng.uniform(0.0, 2.0 * math.pi, size=modes)
        wavenumbers = 2.0 * math.pi / wavelengths
        wavevectors = np.column_stack((wavenumbers * np.cos(directions), wavenumbers * np.sin(directions)))
        shares = rng.uniform(0.5, 1.5, size=modes)
        shares = shares / shares.sum()
        amplitudes = math.tan(math.radians(slope_amplitude_deg)) * shares / wavenumbers
        phases = rng.uniform(0.0, 2.0 * math.pi, size=modes)
        downhill_yaw = yaw_rad_from_heading_deg(side_slope_downhill_heading_deg)
        grade = math.tan(math.radians(side_slope_deg))
        side = (-grade * math.cos(downhill_yaw), -grade * math.sin(downhill_yaw))
        return cls(wavevectors, amplitudes, phases, side)

    def height_m(self, x_m: float, y_m: float) -> float:
        arg = self.wavevectors_rad_per_m @ np.array((x_m, y_m)) + self.phases_rad
        gx, gy = self.side_slope_gradient
        return float(np.sum(self.amplitudes_m * np.sin(arg))) + gx * x_m + gy * y_m

    def gradient(self, x_m: float, y_m: float) -> Point:
        """(dz/dx, dz/dy) at a point (analytic)."""
        arg = self.wavevectors_rad_per_m @ np.array((x_m, y_m)) + self.phases_rad
        weights = self.amplitudes_m * np.cos(arg)
        gx, gy = self.side_slope_gradient
        grad = weights @ self.wavevectors_rad_per_m if weights.size else np.zeros(2)
        return float(grad[0]) + gx, float(grad[1]) + gy

    def terrain_attitude(self, x_m: float, y_m: float, heading_deg: float) -> tuple[float, float]:
        """(roll_deg, pitch_deg) of a vehicle standing on the surface with this heading.

        Pitch positive nose up; roll positive right side down. Exact for a plane:
        forward axis f = (cos yaw, sin yaw, g.f) normalised, surface normal n, right
        axis r = f x n; pitch = asin(f_z), roll = asin(-r_z / cos(pitch)).
        """
        gx, gy = self.gradient(x_m, y_m)
        yaw = yaw_rad_from_heading_deg(heading_deg)
        fx, fy = math.cos(yaw), math.sin(yaw)
        fz = gx * fx + gy * fy
        f_norm = math.sqrt(1.0 + fz * fz)
        fx, fy, fz = fx / f_norm, fy / f_norm, fz / f_norm
        n_norm = math.sqrt(gx * gx + gy * gy + 1.0)
        nx, ny, nz = -gx / n_norm, -gy / n_norm, 1.0 / n_norm
        rz = fx * ny - fy * nx  # z-component of f x n
        pitch = math.asin(max(-1.0, min(1.0, fz)))
        roll = math.asin(max(-1.0, min(1.0, -rz / math.cos(pitch))))
        return math.degrees(roll), math.degrees(pitch)
