"""What the cab display shows, from the monitor's vehicle model. Pure.

The web server keeps its fleet in :class:`rowpilot.services.monitor.state.Fleet`
(the same model as the terminal monitor) and, on every push, turns each vehicle's
:class:`VehicleSnapshot` into one JSON document (:func:`vehicle_state`), encoded
once and sent to every page that shows that vehicle. Per page only the small
:func:`controls` object differs (who is logged in, what was last asked).

Nothing here reads a clock: ``now`` is the server's monotonic time; the page's
lag figure compares the wall-clock ``stamp`` of the newest ``nav/state`` with
the time it was drawn (same machine, or clocks in sync).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any, Final

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import Signal
from rowpilot.services.monitor.state import EngageOutcome, Fleet, VehicleSnapshot, quality_name

# How much steering history a page can draw: 30 s at the push rate (10 Hz).
STEER_HISTORY_S: Final = 30.0

SUPERVISOR: Final = "supervisor"


@dataclass(frozen=True)
class Outline:
    """What the map draws for the vehicle, in metres (control point at the origin,
    x forward, y left)."""

    kind: str
    length_m: float
    width_m: float
    front_m: float  # control point -> front of the outline
    implement_width_m: float

    def as_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "length_m": self.length_m, "width_m": self.width_m, "front_m": self.front_m,
                "implement_width_m": self.implement_width_m}


def outline_for(kind: m.VehicleKind, *, wheelbase_m: float, kingpin_track_m: float, tracked_length_m: float,
                tracked_width_m: float, implement_width_m: float = 0.0) -> Outline:
    """The outline of a vehicle of ``kind`` from its config geometry. Wheeled: the
    control point is the rear axle (docs/navigation.md), the body reaches 0.8 m past
    the front axle and 0.6 m behind the rear one. Tracked: the control point is the
    centre. ``implement_width_m`` 0: as wide as the vehicle."""
    if kind is m.VehicleKind.WHEELED:
        width = kingpin_track_m + 0.4
        length = wheelbase_m + 1.4
        front = wheelbase_m + 0.8
    else:
        width, length, front = tracked_width_m, tracked_length_m, tracked_length_m / 2.0
    return Outline(kind.value, round(length, 3), round(width, 3), round(front, 3),
                   round(implement_width_m if implement_width_m > 0.0 else width, 3))


def _r(value: float | None, digits: int = 3) -> float | None:
    return None if value is None or not math.isfinite(value) else round(value, digits)


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def steering_pair(snap: VehicleSnapshot) -> tuple[str, float | None, float | None]:
    """(what, commanded, measured) for the steering plot.

    Wheeled: the wheel angle (``steer/command`` ``target_angle_deg``, the right
    front wheel's set-point, vs ``steer/status`` ``wheel_angle_deg``). Tracked
    (clutch steering, no wheel angle): the heading the steering service holds
    (``target_heading_deg``) vs the controller's measured heading (else the
    heading shown), both as signed angles in [-180, 180), which the page unwraps."""
    cmd, status = snap.steer_command, snap.steer_status
    if cmd is not None and cmd.kind is m.VehicleKind.TRACKED:
        target = cmd.target_heading_deg
        measured = status.heading_deg if status is not None else None
        if measured is None:
            heading = snap.heading()
            measured = heading[0] if heading else None
        return ("heading", None if target is None else _wrap180(target),
                None if measured is None else _wrap180(measured))
    commanded = cmd.target_angle_deg if cmd is not None else None
    measured_angle = status.wheel_angle_deg if status is not None else None
    return ("wheel angle", commanded, measured_angle)


class SteerHistory:
    """Commanded and measured steering of one vehicle, one sample per push, the last
    :data:`STEER_HISTORY_S` (times: the server's monotonic clock)."""

    def __init__(self, span_s: float = STEER_HISTORY_S) -> None:
        self.span_s = span_s
        self.samples: collections.deque[tuple[float, float | None, float | None]] = collections.deque()
        self.what = ""

    def add(self, t: float, what: str, commanded: float | None, measured: float | None) -> None:
        if commanded is None and measured is None:
            return
        if what != self.what:  # a different quantity: the old samples mean something else
            self.samples.clear()
            self.what = what
        self.samples.append((t, commanded, measured))
        while self.samples and t - self.samples[0][0] > self.span_s:
            self.samples.popleft()

    def as_json(self) -> dict[str, Any]:
        return {"what": self.what,
                "samples": [[round(t, 3), _r(c), _r(ms)] for t, c, ms in self.samples]}


def plan_json(plan: m.NavPlan | None) -> dict[str, Any] | None:
    """The plan as the map draws it (points rounded to the millimetre)."""
    if plan is None:
        return None
    return {"mission_id": plan.mission_id,
            "segments": [{"kind": s.kind, "row": s.row,
                          "points": [[round(e, 3), round(n, 3)] for e, n in s.points]} for s in plan.segments]}


def track_json(snap: VehicleSnapshot) -> list[list[float]]:
    return [[round(e, 3), round(n, 3)] for e, n in snap.track]


def vehicle_state(snap: VehicleSnapshot, now: float, outline: Outline | None = None) -> dict[str, Any]:
    """Everything one page shows of ``snap`` at ``now`` (the server's monotonic time)."""
    mode, fix, nav = snap.mode, snap.fix, snap.nav
    heading = snap.heading(now)
    cmd, status, request = snap.steer_command, snap.steer_status, snap.steer_request
    what, commanded, measured = steering_pair(snap)
    kind = cmd.kind.value if cmd is not None else (outline.kind if outline is not None else None)
    pose = None
    if fix is not None and fix.east_m is not None and fix.north_m is not None:
        pose = {"east_m": _r(fix.east_m), "north_m": _r(fix.north_m),
                "heading_deg": _r(heading[0], 2) if heading else _r(fix.course_deg, 2)}
    speed = nav.speed_mps if nav is not None and nav.speed_mps is not None else (
        fix.speed_mps if fix is not None else None)
    services = [{"name": v.name, "alive": v.alive,
                 "status": v.diag.status if v.diag is not None else None,
                 "uptime_s": _r(v.diag.uptime_s, 0) if v.diag is not None else None,
                 "diag_age_s": _r(v.diag_age_s, 1)} for v in snap.services(now)]
    alarms = sorted(snap.alarms.values(), key=lambda a: (not a.active, a.first_seen))
    return {
        "vehicle": snap.vehicle,
        "t": round(now, 3),
        "reachable": snap.reachable(now),
        "silence_s": _r(snap.silence_s(now), 1),
        "kind": kind,
        "outline": outline.as_json() if outline is not None else None,
        "mode": mode.mode.value if mode is not None else None,
        "mode_reason": mode.reason if mode is not None else None,
        "mode_age_s": _r(snap.age_s(Signal.SUPERVISOR_MODE, now), 2),
        "grant_ttl_s": _r(mode.grant_until - mode.stamp) if mode is not None and mode.grant_until else None,
        "supervisor_alive": snap.services_alive().get(SUPERVISOR, False),
        "alarms": [{"code": a.code, "severity": a.severity, "message": a.message, "state": a.state}
                   for a in alarms],
        "events": [{"source": e.source, "text": e.text, "age_s": _r(now - e.received, 1)}
                   for e in reversed(snap.events)],
        "nav": None if nav is None else {
            "xte_m": _r(nav.xte_m, 4), "heading_error_deg": _r(nav.heading_error_deg, 2),
            "segment": nav.segment, "segment_kind": nav.segment_kind, "row": nav.row,
            "progress": _r(nav.progress, 4), "done": nav.done, "ready": nav.ready, "reason": nav.reason,
            "distance_to_turn_m": _r(nav.distance_to_turn_m, 2), "controller": nav.controller,
            "nudge_m": _r(math.hypot(getattr(nav, "nudge_east_m", 0.0), getattr(nav, "nudge_north_m", 0.0)), 3),
            "age_s": _r(snap.age_s(Signal.NAV_STATE, now), 2), "stamp": nav.stamp},
        "speed_mps": _r(speed, 3),
        "pose": pose,
        "gnss": None if fix is None else {
            "quality": fix.quality, "quality_name": quality_name(fix.quality), "sats": fix.sats,
            "hdop": _r(fix.hdop, 2), "diff_age_s": _r(fix.diff_age_s, 1),
            "age_s": _r(snap.age_s(Signal.GNSS_FIX, now), 2),
            "sigma_east_m": _r(fix.sigma_east_m, 3), "sigma_north_m": _r(fix.sigma_north_m, 3),
            "lat_deg": _r(fix.lat_deg, 8), "lon_deg": _r(fix.lon_deg, 8)},
        "heading_source": heading[1] if heading else None,
        "steer": {
            "what": what, "commanded_deg": _r(commanded, 2), "measured_deg": _r(measured, 2),
            "requested_deg": _r(request.angle_deg, 2) if request is not None else None,
            "ecu_mode": status.mode.value if status is not None else None,
            "link_ok": status.link_ok if status is not None else None,
            "faults": list(status.faults) if status is not None else [],
            "torque_mv": _r(status.torque_mv, 0) if status is not None else None,
            "age_s": _r(snap.age_s(Signal.STEER_STATUS, now), 2)},
        "services": services,
        "decode_errors": sum(snap.decode_errors.values()),
    }


def fleet_json(fleet: Fleet, now: float) -> list[dict[str, Any]]:
    """The vehicle picker: every vehicle seen."""
    out = []
    for snap in fleet.seen():
        mode, nav = snap.mode, snap.nav
        out.append({"vehicle": snap.vehicle, "reachable": snap.reachable(now),
                    "mode": mode.mode.value if mode is not None else None,
                    "xte_m": _r(nav.xte_m, 3) if nav is not None else None,
                    "alarms": sum(1 for a in snap.alarms.values() if a.active)})
    return out


# -- who may press what --------------------------------------------------------------


@dataclass(frozen=True)
class Access:
    """One page's standing: whether logins exist at all, whether this page is logged
    in, whether the router seemed to refuse this server's engage queries, and what
    it last asked."""

    login_configured: bool
    logged_in: bool
    denied: bool = False
    pending: str | None = None  # the action in flight
    last: EngageOutcome | NudgeOutcome | None = None
    nudge_step_m: float = 0.05


@dataclass(frozen=True)
class NudgeOutcome:
    """What became of one nudge (supervisor/nudge query): a shift of the active
    line by ``offset_m`` (+ left of the direction of travel) or a return to the plan."""

    offset_m: float  # 0: return to the planned line
    replied: bool
    accepted: bool = False
    reason: str = ""
    total_m: float | None = None
    probably_denied: bool = False

    def text(self) -> str:
        what = "nudge: return to the plan" if self.offset_m == 0.0 else (
            f"nudge {abs(self.offset_m) * 100:.0f} cm {'left' if self.offset_m > 0 else 'right'}")
        if not self.replied:
            why = ("not permitted for this session (supervisor alive, query unanswered)"
                   if self.probably_denied else "no supervisor answered")
            return f"{what}: no reply: {why}"
        total = f" (line {self.total_m * 100:+.0f} cm from the plan)" if self.total_m is not None else ""
        return f"{what} {'accepted' if self.accepted else 'refused'}: {self.reason}{total}"


def nudge_outcome(offset_m: float, replies: list[bytes], supervisor_alive: bool) -> NudgeOutcome:
    """Interpret the replies of a supervisor/nudge query (the first valid one counts)."""
    for payload in replies:
        try:
            reply = m.decode(payload, m.NudgeReply, "supervisor/nudge")
        except MessageDecodeError:
            continue
        return NudgeOutcome(offset_m, True, reply.accepted, reply.reason, reply.total_m)
    if replies:
        return NudgeOutcome(offset_m, True, False, "unreadable reply")
    return NudgeOutcome(offset_m, False, probably_denied=supervisor_alive)


def controls(state: dict[str, Any] | None, access: Access) -> dict[str, Any]:
    """Which buttons are enabled, and why not. The supervisor decides every request
    (its refusal is shown as it replied); this only greys out what cannot be asked."""

    def off(reason: str) -> dict[str, Any]:
        return {"enabled": False, "reason": reason}

    common = ""
    if not access.login_configured:
        common = "control off: no login set for this vehicle ([web] password or token)"
    elif not access.logged_in:
        common = "log in to engage"
    elif state is None:
        common = "no vehicle seen yet"
    elif not state["reachable"]:
        common = "vehicle unreachable"
    elif not state["supervisor_alive"]:
        common = "no supervisor alive"
    elif access.denied:
        common = "not permitted for this network identity (the router drops this server's requests)"
    elif access.pending is not None:
        common = f"waiting for the supervisor ({access.pending})"
    out: dict[str, Any] = {"logged_in": access.logged_in, "login_configured": access.login_configured,
                           "last": _outcome_json(access.last), "pending": access.pending}
    if common:
        out.update(engage=off(common), disengage=off(common), ack=off(common), nudge=off(common))
    else:
        assert state is not None
        auto = state["mode"] == m.Mode.AUTO.value
        latched = any(a["state"] == "LATCHED" for a in state["alarms"])
        out["engage"] = off("in auto") if auto else {"enabled": True, "reason": ""}
        out["disengage"] = {"enabled": True, "reason": ""} if auto else off("in manual")
        if auto:
            out["ack"] = off("in auto: disengage first")
        elif not latched:
            out["ack"] = off("no latched alarm")
        else:
            out["ack"] = {"enabled": True, "reason": ""}
        # The supervisor's limits decide (a step, the total, less in auto): services/supervisor/nudge.py.
        out["nudge"] = {"enabled": True, "reason": ""}
    out["nudge_step_m"] = access.nudge_step_m
    return out


def _outcome_json(outcome: EngageOutcome | NudgeOutcome | None) -> dict[str, Any] | None:
    if outcome is None:
        return None
    if isinstance(outcome, NudgeOutcome):
        return {"requested": "nudge", "offset_m": outcome.offset_m, "replied": outcome.replied,
                "accepted": outcome.accepted, "reason": outcome.reason, "mode": None,
                "total_m": outcome.total_m, "text": outcome.text()}
    return {"requested": outcome.requested.value, "replied": outcome.replied, "accepted": outcome.accepted,
            "reason": outcome.reason, "mode": outcome.mode.value if outcome.mode is not None else None,
            "text": outcome.text()}


ACTIONS: Final[dict[str, m.Mode]] = {"engage": m.Mode.AUTO, "disengage": m.Mode.MANUAL, "ack": m.Mode.MANUAL}
"""Page actions and the supervisor/engage request each makes: acknowledging
latched alarms is a manual request (docs/design.md "Modes")."""

NUDGES: Final[dict[str, float]] = {"nudge-left": 1.0, "nudge-right": -1.0, "nudge-return": 0.0}
"""Page actions that are supervisor/nudge requests: a step (``[web] nudge_step_m``)
left (+) or right of the direction of travel, or back to the planned line (0)."""
