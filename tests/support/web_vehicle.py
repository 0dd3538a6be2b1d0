"""A synthetic vehicle on Zenoh for the web tests: the keys a real one publishes,
at their rates, from one thread, and a supervisor/engage queryable whose answer
the test sets. Deterministic and fast: the page's figures follow what it
publishes, and ``nav/state`` carries the wall-clock stamp of its own put, so the
page's lag is published state -> drawn.

The vehicle drives north along row 0 of a two-row plan at ``speed_mps``,
weaving ``amplitude_m`` about the line (so the cross-track error changes).
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal


def zenoh_client(endpoint: str):
    import zenoh

    doc = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
           "timestamping": {"enabled": True}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))


@dataclass
class FakeVehicle:
    endpoint: str
    vehicle: str = "v1"
    kind: m.VehicleKind = m.VehicleKind.WHEELED
    speed_mps: float = 1.5
    amplitude_m: float = 0.12
    row_length_m: float = 60.0
    # What supervisor/engage answers: None accepts, else this refusal reason.
    refuse_with: str | None = None
    services: tuple[str, ...] = ("gnss", "navigator", "steering", "bridge-can", "supervisor")
    mode: m.Mode = m.Mode.MANUAL
    requests: list[m.EngageRequest] = field(default_factory=list)
    nudges: list[m.NudgeRequest] = field(default_factory=list)
    line_shift_m: float = 0.0
    latched: bool = False

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session = None
        self.keys = KeySpace(self.vehicle)
        self.published = 0

    # -- lifecycle --

    def start(self) -> "FakeVehicle":
        self._session = zenoh_client(self.endpoint)
        s = self._session
        self._tokens = [s.liveliness().declare_token(self.keys.health(name)) for name in self.services]
        self._queryable = s.declare_queryable(self.keys.key(Signal.SUPERVISOR_ENGAGE), self._on_query)
        self._nudge_queryable = s.declare_queryable(self.keys.key(Signal.SUPERVISOR_NUDGE), self._on_nudge)
        self._pubs = {sig: s.declare_publisher(self.keys.key(sig)) for sig in (
            Signal.GNSS_FIX, Signal.NAV_STATE, Signal.NAV_PLAN, Signal.SUPERVISOR_MODE, Signal.STEER_COMMAND,
            Signal.STEER_STATUS, Signal.NAV_STEER_REQUEST, Signal.SUPERVISOR_ALARM, Signal.GNSS_HEADING)}
        self._thread = threading.Thread(target=self._run, name="fake-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        if self._session is not None:
            try:
                self._session.close()
            except Exception:  # noqa: BLE001 - the router may be gone already
                pass
            self._session = None

    # -- the supervisor's answer --

    def _on_query(self, query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = m.decode(payload, m.EngageRequest)
        except Exception:  # noqa: BLE001
            query.reply(query.key_expr, m.encode(m.EngageReply(accepted=False, reason="bad request", mode=self.mode)))
            return
        self.requests.append(req)
        if req.mode is m.Mode.MANUAL:
            self.mode = m.Mode.MANUAL
            self.latched = False
            reply = m.EngageReply(accepted=True, reason="disengaged by request", mode=self.mode)
        elif self.refuse_with is not None:
            reply = m.EngageReply(accepted=False, reason=f"refused: {self.refuse_with}", mode=self.mode)
        else:
            self.mode = m.Mode.AUTO
            reply = m.EngageReply(accepted=True, reason=f"engaged by {req.requester}", mode=self.mode)
        query.reply(query.key_expr, m.encode(reply))

    def _on_nudge(self, query) -> None:
        """supervisor/nudge: every shift accepted (the real limits are the supervisor's)."""
        try:
            req = m.decode(query.payload.to_bytes() if query.payload is not None else b"", m.NudgeRequest)
        except Exception:  # noqa: BLE001
            query.reply(query.key_expr, m.encode(m.NudgeReply(accepted=False, reason="bad request")))
            return
        self.nudges.append(req)
        self.line_shift_m = 0.0 if req.action is m.NudgeAction.RETURN else self.line_shift_m + req.offset_m
        query.reply(query.key_expr, m.encode(m.NudgeReply(accepted=True, reason=f"line shifted {req.offset_m:+.3f} m",
                                                          total_m=self.line_shift_m)))

    # -- publishing --

    def plan(self) -> m.NavPlan:
        L = self.row_length_m
        return m.NavPlan(stamp=time.time(), mission_id="web-test-2rows", origin_lat_deg=39.9, origin_lon_deg=116.3,
                         segments=[
            m.PlanSegment(kind="row", row=0, points=[(0.0, 0.0), (0.0, L)]),
            m.PlanSegment(kind="turn", row=None, points=[(0.0, L), (1.5, L + 3.0), (3.0, L + 4.0), (4.5, L + 3.0),
                                                         (6.0, L)]),
            m.PlanSegment(kind="row", row=1, points=[(6.0, L), (6.0, 0.0)]),
        ])

    def pose(self, t: float) -> tuple[float, float, float, float]:
        """(east, north, heading, xte) at ``t`` seconds."""
        north = (self.speed_mps * t) % self.row_length_m
        omega = 2.0 * math.pi / 6.0
        east = -self.amplitude_m * math.sin(omega * t)  # xte > 0: left of the line (west of a northbound row)
        de = -self.amplitude_m * omega * math.cos(omega * t)
        heading = math.degrees(math.atan2(de, self.speed_mps)) % 360.0
        return east, north, heading, -east

    def _put(self, sig: Signal, msg) -> None:
        self._pubs[sig].put(m.encode(msg))
        self.published += 1

    def _run(self) -> None:
        t0 = time.monotonic()
        tick = 0
        self._put(Signal.NAV_PLAN, self.plan())
        while not self._stop.is_set():
            t = time.monotonic() - t0
            east, north, heading, xte = self.pose(t)
            now = time.time()
            if tick % 5 == 0:  # 10 Hz: fix and nav
                self._put(Signal.GNSS_FIX, m.GnssFix(
                    stamp=now, lat_deg=39.9 + north / 111_000.0, lon_deg=116.3 + east / 85_000.0, alt_m=50.0,
                    quality=4, sats=17, hdop=0.8, east_m=east, north_m=north, up_m=0.0, speed_mps=self.speed_mps,
                    course_deg=heading, diff_age_s=1.0, sigma_east_m=0.01, sigma_north_m=0.012, sigma_up_m=0.02))
                self._put(Signal.GNSS_HEADING, m.GnssHeading(stamp=now, heading_deg=heading, quality=4,
                                                             baseline_m=1.2, source="HDT"))
                self._put(Signal.NAV_STEER_REQUEST, m.SteerRequest(stamp=now, angle_deg=-20.0 * xte,
                                                                   rate_radps=0.4))
                self._put(Signal.NAV_STATE, m.NavState(
                    stamp=time.time(), xte_m=xte, heading_error_deg=((heading + 180.0) % 360.0) - 180.0,
                    segment=0, progress=north / (2 * self.row_length_m), done=False, segment_kind="row", row=0,
                    distance_to_turn_m=self.row_length_m - north, speed_mps=self.speed_mps, controller="rowpilot"))
            # 50 Hz: mode, command, status.
            grant = now + 0.2 if self.mode is m.Mode.AUTO else None
            self._put(Signal.SUPERVISOR_MODE, m.SupervisorMode(
                stamp=now, mode=self.mode, reason="engaged" if self.mode is m.Mode.AUTO else "waiting for engage",
                grant_until=grant, seq=3))
            target = -20.0 * xte
            self._put(Signal.STEER_COMMAND, m.SteerCommand(stamp=now, kind=self.kind, mode=self.mode,
                                                           target_angle_deg=target, seq=tick))
            self._put(Signal.STEER_STATUS, m.SteerStatus(stamp=now, mode=self.mode,
                                                         wheel_angle_deg=target * 0.9, torque_mv=50.0,
                                                         counter=tick % 256))
            if tick % 250 == 0:
                self._put(Signal.NAV_PLAN, self.plan())
            if tick % 50 == 0 and self.latched:
                self._put(Signal.SUPERVISOR_ALARM, m.SupervisorAlarm(
                    stamp=now, code="GNSS_NOT_RTK_FIXED", severity=m.Severity.CRITICAL,
                    message="fix quality 5 beyond the float grace", active=False, latched=True))
            tick += 1
            self._stop.wait(max(0.0, t0 + tick * 0.02 - time.monotonic()))
