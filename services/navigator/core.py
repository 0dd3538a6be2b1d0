"""The navigator's pure core: readiness, segment tracking, events, row statistics.

:class:`Navigator` takes one control-point fix at a time (the shell turns the
antenna position into the control point with :func:`control_point_from_antenna`)
and returns a :class:`NavOutput`: the steer request (or None, with the reason in
``NavState.reason``), the nav/state message and mission events. No clocks are
read here: ``now`` is an argument.

Rules (docs/design.md, "Safety rules"; docs/navigation.md):

* A request is produced only from an RTK-fixed fix (GGA quality 4) that is at
  most ``max_fix_age_s`` old; otherwise ``ready`` is False and ``reason`` says why.
  Such fixes still fill nav/state (for the monitor) but never move the segment
  index and never enter the row statistics.
* The segment index only moves forward (:meth:`Path.project`), and each step is
  reported as row_finished / turn_started / turn_finished / row_started.
* Row statistics follow the paper (docs/paper-orchard-navigation.md, "Results"): max, min,
  mean and standard deviation of the signed lateral error of the GNSS position
  from the row line, per row; a second set is fed with ground truth (simulator).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Final

from rowpilot.protocol.safety import within_grace
from rowpilot.protocol.messages import (
    CompassAttitude,
    GgaFixQuality,
    GnssFix,
    GnssHeading,
    NavEvent,
    LineShift,
    NavEventKind,
    NavState,
    SteerRequest,
    VehicleKind,
)
from rowpilot.services.navigator.controllers import Controller, TrackingInput
from rowpilot.services.navigator.nudge import Nudge, apply_nudge, translate_path
from rowpilot.protocol.angles import heading_to_math_rad, wrap_deg
from rowpilot.services.navigator.paths import Path, PathError, PathProjection, SegmentKind
from rowpilot.services.runtime.config import AntennaConfig, VehicleConfig

__all__ = [
    "NavFix",
    "NavOutput",
    "Navigator",
    "NavigatorNode",
    "NavigatorParams",
    "ATTITUDE_MAX_AGE_S",
    "HEADING_MAX_AGE_S",
    "RowStats",
    "control_point_from_antenna",
]


# -- lever arm ---------------------------------------------------------------------------


def control_point_from_antenna(
    east_m: float,
    north_m: float,
    heading_deg: float,
    roll_deg: float,
    pitch_deg: float,
    antenna: AntennaConfig,
) -> tuple[float, float]:
    """The control point's (east, north) from the antenna's, with terrain compensation.

    ``antenna`` gives the antenna relative to the control point in the body
    frame: ``forward_m``, ``left_m`` and ``height_m`` above it. Roll is
    positive right side down, pitch positive nose up (sim/world.py,
    terrain_attitude). Rotating the body vector (forward, left, height) by roll
    then pitch: on a slope rolled right the antenna sits h sin(roll) to the
    right of the control point, and pitched nose up h sin(pitch) behind it; both
    are removed here (for h = 1.5 m, 5 deg of roll is 13 cm, half the orchard's
    0.3 m safety margin).
    """
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    fwd, left, up = antenna.forward_m, antenna.left_m, antenna.height_m
    # Roll about the forward axis: right side down moves the top to the right.
    left_r = left * math.cos(roll) - up * math.sin(roll)
    up_r = left * math.sin(roll) + up * math.cos(roll)
    # Pitch about the left axis: nose up moves the top backwards.
    fwd_p = fwd * math.cos(pitch) - up_r * math.sin(pitch)
    theta = heading_to_math_rad(heading_deg)
    # Level offsets (forward, left) into east/north: forward = (cos, sin), left = (-sin, cos).
    off_e = fwd_p * math.cos(theta) - left_r * math.sin(theta)
    off_n = fwd_p * math.sin(theta) + left_r * math.cos(theta)
    return east_m - off_e, north_m - off_n


# -- statistics ----------------------------------------------------------------------------


@dataclass(frozen=True)
class RowStats:
    """Online statistics of a signed lateral error (Welford's algorithm); a value."""

    count: int = 0
    mean_m: float = 0.0
    m2_m2: float = 0.0  # sum of squared deviations from the mean
    max_m: float = -math.inf
    min_m: float = math.inf

    def add(self, value_m: float) -> RowStats:
        count = self.count + 1
        delta = value_m - self.mean_m
        mean = self.mean_m + delta / count
        return RowStats(
            count=count,
            mean_m=mean,
            m2_m2=self.m2_m2 + delta * (value_m - mean),
            max_m=max(self.max_m, value_m),
            min_m=min(self.min_m, value_m),
        )

    @property
    def std_m(self) -> float:
        """Sample standard deviation (n - 1); 0 below two samples."""
        return math.sqrt(self.m2_m2 / (self.count - 1)) if self.count > 1 else 0.0

    @property
    def max_abs_m(self) -> float:
        return max(abs(self.max_m), abs(self.min_m)) if self.count else 0.0

    def summary(self) -> str:
        if not self.count:
            return "no samples"
        return (
            f"n={self.count} mean={self.mean_m:+.3f} m std={self.std_m:.3f} m "
            f"max={self.max_m:+.3f} m min={self.min_m:+.3f} m"
        )


# -- navigator -------------------------------------------------------------------------------


@dataclass(frozen=True)
class NavigatorParams:
    """Built by :meth:`from_config`; defaults and ranges are the config's
    (services/runtime/config.py NavigatorConfig), declared once there."""

    max_fix_age_s: float
    switch_window_m: float
    max_segment_advance: int
    # RTK float is tracked through for this long: the supervisor's
    # rtk_float_grace_s (one number for both); beyond it, or below float, the
    # navigator refuses.
    float_grace_s: float

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> NavigatorParams:
        nav = cfg.navigator
        return cls(
            max_fix_age_s=nav.max_fix_age_s,
            switch_window_m=nav.switch_window_m,
            max_segment_advance=nav.max_segment_advance,
            float_grace_s=cfg.supervisor.rtk_float_grace_s,
        )


@dataclass(frozen=True)
class NavFix:
    """One control-point fix. ``age_s``: age at the ``now`` passed to update.

    ``yaw_rate_dps`` (+ left) when known (gyro, dual antenna); otherwise the
    navigator differentiates successive headings. ``measured_east_m/north_m``:
    the position the row statistics use, as the paper measured it (the GNSS
    antenna); default the control point.
    """

    east_m: float
    north_m: float
    heading_deg: float
    speed_mps: float
    quality: int
    age_s: float
    yaw_rate_dps: float | None = None
    measured_east_m: float | None = None
    measured_north_m: float | None = None


@dataclass(frozen=True)
class NavOutput:
    steer_request: SteerRequest | None
    state: NavState
    events: list[NavEvent] = field(default_factory=list)


@dataclass(frozen=True)
class _Mission:
    mission_id: str
    path: Path


class Navigator:
    """Plan, current segment, controller; one :meth:`update` per fix."""

    def __init__(self, params: NavigatorParams, controller: Controller, vehicle_kind: VehicleKind) -> None:
        self.params = params
        self.controller = controller
        self.vehicle_kind = VehicleKind(vehicle_kind)
        self._mission: _Mission | None = None
        self._index = 0
        self._started = False
        self._done = False
        self._was_ready = False
        self._best_s_m = 0.0
        self._last_heading: tuple[float, float] | None = None  # (now, heading_deg)
        self._yaw_rate_dps = 0.0
        self._stats: dict[int, RowStats] = {}
        self._truth: dict[int, RowStats] = {}
        self._float_since: float | None = None  # start of the current run of RTK-float fixes
        self.nudge = Nudge()  # the translation of the mission's path (supervisor/line_shift), shown in nav/state

    # -- mission ------------------------------------------------------------------------

    def load(self, path: Path, mission_id: str, now: float, start_segment: int = 0) -> NavEvent:
        """Start a mission on ``start_segment``; returns the mission_loaded event."""
        if not 0 <= start_segment < len(path.segments):
            raise PathError(f"start segment {start_segment} outside 0..{len(path.segments) - 1}")
        self._mission = _Mission(mission_id, path)
        self._index = start_segment
        self._started = self._done = self._was_ready = False
        self._best_s_m = path.segment_start_m(start_segment)
        self._last_heading = None
        self._stats, self._truth = {}, {}
        self.controller.reset()
        return NavEvent(
            stamp=now,
            kind=NavEventKind.MISSION_LOADED,
            segment=start_segment,
            row=path.segments[start_segment].row,
            detail=f"{mission_id}: {len(path.segments)} segments, {path.length_m:.1f} m",
        )

    @property
    def path(self) -> Path | None:
        return None if self._mission is None else self._mission.path

    def shift(self, path: Path, nudge: Nudge) -> None:
        """Go on with ``path`` (the mission's, translated by ``nudge``: the same segments moved),
        keeping the segment index, the statistics and the controller's state."""
        if self._mission is None or len(path.segments) != len(self._mission.path.segments):
            raise PathError("a nudged path must have the mission's segments")
        self._mission = _Mission(self._mission.mission_id, path)
        self.nudge = nudge

    @property
    def segment_index(self) -> int:
        return self._index

    @property
    def done(self) -> bool:
        return self._done

    @property
    def yaw_rate_dps(self) -> float:
        """The yaw rate (+ left) given to the controller at the last accepted fix."""
        return self._yaw_rate_dps

    @property
    def row_stats(self) -> Mapping[int, RowStats]:
        """Per row: signed lateral error of the measured position (the paper's D)."""
        return MappingProxyType(self._stats)

    @property
    def truth_stats(self) -> Mapping[int, RowStats]:
        """Per row: signed lateral error of the ground truth (:meth:`record_truth`)."""
        return MappingProxyType(self._truth)

    def not_ready(self, now: float, reason: str) -> NavState:
        """nav/state for an input the shell could not turn into a fix (e.g. no heading)."""
        if self._was_ready:
            self.controller.reset()
        self._was_ready = False
        return self._idle_state(now, reason, self._index)

    def record_truth(self, east_m: float, north_m: float) -> None:
        """Feed a ground-truth position (simulator) into the current row's truth statistics."""
        self._accumulate(self._truth, east_m, north_m)

    # -- update --------------------------------------------------------------------------

    def update(self, fix: NavFix, now: float) -> NavOutput:
        if self._mission is None:
            return NavOutput(None, self._idle_state(now, "no mission loaded", 0), [])
        path = self._mission.path
        if self._done:
            if not _finite_pose(fix):
                return NavOutput(None, self._idle_state(now, "mission complete", self._index), [])
            held = path.project_on(self._index, fix.east_m, fix.north_m)
            return NavOutput(None, self._state(now, held, fix, False, "mission complete"), [])
        refusal = self._refusal(fix, now)
        if refusal:
            if self._was_ready:
                self.controller.reset()  # no stale integrals across a gap
            self._was_ready = False
            self._last_heading = None
            if not _finite_pose(fix):
                return NavOutput(None, self._idle_state(now, refusal, self._index), [])
            held = path.project_on(self._index, fix.east_m, fix.north_m)  # never switch on a refused fix
            return NavOutput(None, self._state(now, held, fix, False, refusal), [])

        proj = path.project(fix.east_m, fix.north_m, self._index, self.params.switch_window_m,
                            self.params.max_segment_advance)
        events = self._advance(proj, now)
        self._accumulate(self._stats, *self._measured(fix))
        if proj.last_segment and proj.past_end:
            self._done = True
            events += self._finish_events(now)
            return NavOutput(None, self._state(now, proj, fix, False, "mission complete"), events)

        tracking = TrackingInput(
            east_m=fix.east_m,
            north_m=fix.north_m,
            heading_deg=fix.heading_deg,
            speed_mps=fix.speed_mps,
            projection=proj,
            path=path,
            vehicle_kind=self.vehicle_kind,
            yaw_rate_dps=self._yaw_rate(fix, now),
            fix_age_s=max(fix.age_s, 0.0),
        )
        out = self.controller.update(tracking, now)
        self._was_ready = True
        request = SteerRequest(
            stamp=now,
            angle_deg=max(-180.0, min(180.0, out.angle_deg)),
            rate_radps=out.rate_radps,
            controller=self.controller.name,
            curvature_1pm=out.curvature_1pm,
        )
        return NavOutput(request, self._state(now, proj, fix, True, ""), events)

    # -- helpers -------------------------------------------------------------------------

    def _refusal(self, fix: NavFix, now: float) -> str:
        if not (_finite_pose(fix) and math.isfinite(fix.speed_mps) and math.isfinite(fix.age_s)):
            return "invalid fix (non-finite position, heading, speed or age)"
        if fix.quality == GgaFixQuality.RTK_FLOAT:
            if self._float_since is None:
                self._float_since = now
            if within_grace(self._float_since, now, self.params.float_grace_s) and self._was_ready:
                return ""  # within the float grace: keep tracking (the supervisor times it too)
        else:
            self._float_since = None
        if fix.quality != GgaFixQuality.RTK_FIXED:
            try:
                name = GgaFixQuality(fix.quality).name.lower().replace("_", " ")
            except ValueError:
                name = "unknown"
            return f"not RTK fixed (GGA quality {fix.quality}: {name})"
        if fix.age_s > self.params.max_fix_age_s:
            return f"stale fix ({fix.age_s:.3f} s old, limit {self.params.max_fix_age_s:.3f} s)"
        return ""

    def _measured(self, fix: NavFix) -> tuple[float, float]:
        if fix.measured_east_m is not None and fix.measured_north_m is not None:
            return fix.measured_east_m, fix.measured_north_m
        return fix.east_m, fix.north_m

    def _yaw_rate(self, fix: NavFix, now: float) -> float:
        """+ left, deg/s: the fix's, else the change of heading since the last fix."""
        previous, self._last_heading = self._last_heading, (now, fix.heading_deg)
        if fix.yaw_rate_dps is not None:
            rate = fix.yaw_rate_dps
        elif previous is None or not 0.0 < now - previous[0] <= 1.0:
            rate = 0.0
        else:
            # Compass headings grow clockwise: a left turn lowers them.
            rate = wrap_deg(previous[1] - fix.heading_deg) / (now - previous[0])
        self._yaw_rate_dps = rate
        return rate

    def _accumulate(self, table: dict[int, RowStats], east_m: float, north_m: float) -> None:
        if self._mission is None:
            return
        path = self._mission.path
        seg = path.segments[self._index]
        if seg.kind is not SegmentKind.ROW or seg.row is None:
            return
        proj = path.project_on(self._index, east_m, north_m)
        if proj.on_segment:
            table[seg.row] = table.get(seg.row, RowStats()).add(proj.xte_m)

    def _advance(self, proj: PathProjection, now: float) -> list[NavEvent]:
        assert self._mission is not None
        segments = self._mission.path.segments
        events: list[NavEvent] = []
        if not self._started:
            self._started = True
            first = segments[self._index]
            if first.kind is SegmentKind.ROW:
                events.append(NavEvent(stamp=now, kind=NavEventKind.ROW_STARTED, segment=self._index, row=first.row))
        while self._index < proj.segment_index:
            old, new = segments[self._index], segments[self._index + 1]
            self._index += 1
            old_row = old.kind is SegmentKind.ROW
            new_row = new.kind is SegmentKind.ROW
            if old_row and (not new_row or new.row != old.row):
                events.append(self._row_finished(now, self._index - 1, old.row))
            if old_row and not new_row:
                events.append(NavEvent(stamp=now, kind=NavEventKind.TURN_STARTED, segment=self._index, row=old.row))
            if not old_row and new_row:
                events.append(NavEvent(stamp=now, kind=NavEventKind.TURN_FINISHED, segment=self._index, row=new.row))
            if new_row and (not old_row or new.row != old.row):
                events.append(NavEvent(stamp=now, kind=NavEventKind.ROW_STARTED, segment=self._index, row=new.row))
        return events

    def _row_finished(self, now: float, segment: int, row: int | None) -> NavEvent:
        stats = self._stats.get(row) if row is not None else None
        return NavEvent(
            stamp=now,
            kind=NavEventKind.ROW_FINISHED,
            segment=segment,
            row=row,
            detail=(stats or RowStats()).summary(),
        )

    def _finish_events(self, now: float) -> list[NavEvent]:
        assert self._mission is not None
        last = self._mission.path.segments[self._index]
        events = []
        if last.kind is SegmentKind.ROW:
            events.append(self._row_finished(now, self._index, last.row))
        events.append(
            NavEvent(stamp=now, kind=NavEventKind.MISSION_COMPLETE, segment=self._index, row=last.row,
                     detail=self._mission.mission_id)
        )
        return events

    def _state(self, now: float, proj: PathProjection, fix: NavFix, ready: bool, reason: str) -> NavState:
        assert self._mission is not None
        if ready:
            self._best_s_m = max(self._best_s_m, proj.s_m)
        progress = 1.0 if self._done else min(max(self._best_s_m / proj.path_length_m, 0.0), 1.0)
        return NavState(
            stamp=now,
            xte_m=proj.xte_m,
            heading_error_deg=proj.heading_error_deg(fix.heading_deg),
            segment=proj.segment_index,
            progress=progress,
            done=self._done,
            ready=ready,
            reason=reason,
            segment_kind=proj.kind.value,
            row=proj.row,
            distance_to_turn_m=max(proj.distance_to_segment_end_m, 0.0) if proj.kind is SegmentKind.ROW else None,
            speed_mps=abs(fix.speed_mps) if math.isfinite(fix.speed_mps) else None,
            controller=self.controller.name,
            nudge_east_m=self.nudge.east_m,
            nudge_north_m=self.nudge.north_m,
        )

    def _idle_state(self, now: float, reason: str, segment: int) -> NavState:
        """nav/state when there is no usable position (or no mission)."""
        progress = 1.0 if self._done else 0.0
        if self._mission is not None and not self._done:
            progress = min(max(self._best_s_m / self._mission.path.length_m, 0.0), 1.0)
        return NavState(
            stamp=now, xte_m=0.0, heading_error_deg=0.0, segment=segment, progress=progress,
            done=self._done, ready=False, reason=reason, controller=self.controller.name,
            nudge_east_m=self.nudge.east_m, nudge_north_m=self.nudge.north_m,
        )


def _finite_pose(fix: NavFix) -> bool:
    return math.isfinite(fix.east_m) and math.isfinite(fix.north_m) and math.isfinite(fix.heading_deg)


# -- the service's inputs -------------------------------------------------------------------

HEADING_MAX_AGE_S: Final = 0.3
"""A dual-antenna gnss/heading is fresh for 3 periods of the 10 Hz receiver."""

ATTITUDE_MAX_AGE_S: Final = 0.25
"""A compass/attitude is fresh for 5 periods of the 20 Hz compass."""

APPROACH_BEFORE_M: Final = 10.0
APPROACH_MAX_XTE_M: Final = 2.5
"""A vehicle at most this far before the mission's first segment, and this near its line,
starts the mission there rather than resuming on another segment (NavigatorNode)."""


class NavigatorNode:
    """Everything ``rowpilot navigator`` decides, fed with the messages it receives.

    The service shell and the lockstep simulator both drive this (one source of
    truth). Per fix: the heading is the dual-antenna gnss/heading when fresh (and
    of a usable quality > 0), else the compass; roll and pitch from a fresh compass
    sample (else level); the antenna moves to the control point with the lever arm
    (:func:`control_point_from_antenna`); the first usable pose decides where the
    mission starts (a navigator restarted mid-field resumes on the segment the
    vehicle is on, :meth:`Path.acquire`); then :meth:`Navigator.update`.
    """

    def __init__(self, navigator: Navigator, path: Path, mission_id: str, antenna: AntennaConfig,
                 heading_max_age_s: float = HEADING_MAX_AGE_S,
                 attitude_max_age_s: float = ATTITUDE_MAX_AGE_S, nudge: Nudge = Nudge()) -> None:
        self.navigator = navigator
        self.plan_path = path  # as planned; ``path`` is it translated by the nudge
        self.nudge = nudge
        self.path = translate_path(path, nudge)
        self._last_point: tuple[float, float] | None = None
        self.mission_id = mission_id
        self.antenna = antenna
        self.heading_max_age_s = heading_max_age_s
        self.attitude_max_age_s = attitude_max_age_s
        self._heading: tuple[GnssHeading, float] | None = None
        self._attitude: tuple[CompassAttitude, float] | None = None
        self._resumed = False

    def start(self, now: float) -> NavEvent:
        """Load the mission on its first segment (the mission_loaded event)."""
        self._resumed = False
        event = self.navigator.load(self.path, self.mission_id, now)
        self.navigator.nudge = self.nudge
        return event

    def on_nudge(self, msg: LineShift, now: float) -> Nudge:
        """Apply an accepted nudge (supervisor/line_shift): the whole mission moves sideways of the active
        line where the vehicle is (or the line's start before the first fix); returns the new
        translation, for the shell to store with the mission."""
        index = self.navigator.segment_index
        seg = self.path.segments[index]
        local = 0.0
        if self._last_point is not None:
            local = min(max(self.path.project_on(index, *self._last_point).local_s_m, 0.0), seg.length_m)
        self.nudge = apply_nudge(self.nudge, msg, seg.angle_at(local))
        self.path = translate_path(self.plan_path, self.nudge)
        self.navigator.shift(self.path, self.nudge)
        return self.nudge

    def _approaching(self, index: int, east: float, north: float, heading_deg: float) -> bool:
        """The vehicle is on, or lined up just before, segment ``index`` (its mission start):
        then it starts there, even where a later segment passes closer (a closed headland
        pass ends where it began; a transit may cross the start)."""
        proj = self.path.project_on(index, east, north)
        return (abs(proj.xte_m) <= APPROACH_MAX_XTE_M and abs(proj.heading_error_deg(heading_deg)) <= 60.0
                and -APPROACH_BEFORE_M <= proj.local_s_m <= proj.segment_length_m)

    def on_heading(self, heading: GnssHeading, received: float) -> None:
        if heading.quality > 0:  # 0: the receiver says its heading is invalid
            self._heading = (heading, received)

    def on_attitude(self, attitude: CompassAttitude, received: float) -> None:
        self._attitude = (attitude, received)

    def on_fix(self, fix: GnssFix, received: float, now: float) -> NavOutput:
        """One gnss/fix, ``received`` when it arrived (its age is judged on this
        process's monotonic clock, never from the sender's wall-clock stamp)."""
        att = self._attitude
        att_fresh = att is not None and now - att[1] <= self.attitude_max_age_s
        if self._heading is not None and now - self._heading[1] <= self.heading_max_age_s:
            heading_deg = self._heading[0].heading_deg
        elif att_fresh:
            heading_deg = att[0].heading_deg  # type: ignore[index]
        else:
            return NavOutput(None, self.navigator.not_ready(now, "no fresh heading (gnss/heading or compass/attitude)"))
        if fix.east_m is None or fix.north_m is None:
            return NavOutput(None, self.navigator.not_ready(now, "fix without local coordinates (gnss origin not set yet)"))
        roll = att[0].roll_deg if att_fresh and att[0].roll_deg is not None else 0.0  # type: ignore[index]
        pitch = att[0].pitch_deg if att_fresh and att[0].pitch_deg is not None else 0.0  # type: ignore[index]
        east, north = control_point_from_antenna(fix.east_m, fix.north_m, heading_deg, roll, pitch, self.antenna)
        self._last_point = (east, north)
        events: list[NavEvent] = []
        if not self._resumed:
            self._resumed = True
            segment = self.path.acquire(east, north, heading_deg)
            if (segment is not None and segment != self.navigator.segment_index
                    and not self._approaching(self.navigator.segment_index, east, north, heading_deg)):
                events.append(self.navigator.load(self.path, self.mission_id, now, start_segment=segment))
        out = self.navigator.update(NavFix(east_m=east, north_m=north, heading_deg=heading_deg,
                                           speed_mps=fix.speed_mps or 0.0, quality=fix.quality,
                                           age_s=now - received, measured_east_m=fix.east_m,
                                           measured_north_m=fix.north_m), now)
        if events:
            out = NavOutput(out.steer_request, out.state, events + out.events)
        return out
