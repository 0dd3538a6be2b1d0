"""Supervisor GNSS preconditions: satellites, HDOP and correction age
(services/supervisor/core.py check_gnss_geometry, check_corrections_fresh,
check_corrections_alarm), on the rig of tests/test_supervisor_core.py."""

from __future__ import annotations

import msgspec
import pytest

from rowpilot.protocol.messages import (
    CompassAttitude,
    GnssCorrections,
    GnssFix,
    GnssHeading,
    Mode,
    NavState,
    Severity,
    SteerStatus,
    VehicleKind,
)
from rowpilot.services.runtime.config import default_vehicle_config, vehicle_config_from_dict
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.supervisor.core import AlarmCode, Outputs, Supervisor, SupervisorParams

T0 = 1_700_000_000.0


def fix() -> GnssFix:
    return GnssFix(stamp=T0, lat_deg=30.0, lon_deg=114.0, alt_m=20.0, quality=4, sats=20, speed_mps=1.0)


class Rig:
    """A supervisor fed the streams of a healthy wheeled vehicle every 20 ms."""

    def __init__(self) -> None:
        params = SupervisorParams.from_config(default_vehicle_config("t1", VehicleKind.WHEELED))
        self.sup = Supervisor(params, T0)
        self.now = T0
        self.counter = 0
        self.fix = fix()
        for name in params.required_services:
            self.sup.on_liveliness(name, True, T0)

    @classmethod
    def create(cls) -> "Rig":
        return cls()

    def run(self, duration_s: float, step_s: float = 0.02) -> list[Outputs]:
        out: list[Outputs] = []
        end = self.now + duration_s
        while self.now < end - 1e-9:
            self.now += step_s
            s, now = self.sup, self.now
            self.counter = (self.counter + 1) % 16
            out += [s.on_fix(self.fix, now), s.on_heading(GnssHeading(stamp=now, heading_deg=90.0, quality=4), now),
                    s.on_attitude(CompassAttitude(stamp=now, heading_deg=90.0), now),
                    s.on_nav_state(NavState(stamp=now, xte_m=0.0, heading_error_deg=0.0, segment=0, progress=0.1,
                                            done=False, ready=True), now),
                    s.on_steer_request(now),
                    s.on_steer_status(SteerStatus(stamp=now, mode=s.mode, torque_mv=0.0, counter=self.counter,
                                                  link_ok=True), now),
                    s.tick(now)]
        return out


def engage(rig: Rig):
    return rig.sup.request(Mode.AUTO, rig.now, "test").reply


def codes(reply) -> str:
    return reply.reason


def test_engage_needs_enough_satellites_and_a_good_hdop() -> None:
    rig = Rig.create()
    rig.fix = msgspec.structs.replace(fix(), sats=4, hdop=3.1)
    rig.run(0.5)
    reply = engage(rig)
    assert not reply.accepted
    assert AlarmCode.GNSS_TOO_FEW_SATELLITES.value in reply.reason and "at least 5" in reply.reason
    assert AlarmCode.GNSS_HDOP_TOO_HIGH.value in reply.reason and "3.10 above 2.50" in reply.reason
    rig.fix = msgspec.structs.replace(fix(), sats=5, hdop=2.5)  # exactly the limits pass
    rig.run(0.1)
    assert engage(rig).accepted


def test_unreported_satellites_and_hdop_are_not_judged() -> None:
    rig = Rig.create()
    rig.fix = msgspec.structs.replace(fix(), sats=None, hdop=None)
    rig.run(0.5)
    assert engage(rig).accepted


def test_geometry_is_an_engage_precondition_not_a_trip() -> None:
    rig = Rig.create()
    rig.run(0.5)
    assert engage(rig).accepted
    rig.fix = msgspec.structs.replace(fix(), sats=4, hdop=4.0)
    rig.run(0.5)
    assert rig.sup.mode is Mode.AUTO


def test_engage_needs_fresh_corrections_from_the_receiver_age() -> None:
    rig = Rig.create()
    rig.fix = msgspec.structs.replace(fix(), diff_age_s=6.0)
    rig.run(0.5)
    reply = engage(rig)
    assert not reply.accepted and AlarmCode.CORRECTIONS_STALE.value in reply.reason
    rig.fix = msgspec.structs.replace(fix(), diff_age_s=1.0)
    rig.run(0.1)
    assert engage(rig).accepted


def test_corrections_service_age_counts_without_a_receiver_age() -> None:
    rig = Rig.create()
    rig.run(0.5)
    rig.sup.on_corrections(GnssCorrections(stamp=rig.now, source="ntrip", state="connecting"), rig.now)
    reply = engage(rig)
    assert not reply.accepted and "no corrections received" in reply.reason
    rig.sup.on_corrections(GnssCorrections(stamp=rig.now, source="ntrip", state="streaming", age_s=4.0), rig.now)
    rig.run(0.5)  # grown to 4.5 s: still under 5 s
    assert engage(rig).accepted


def test_old_corrections_raise_a_warning_in_any_mode_without_a_trip() -> None:
    rig = Rig.create()
    rig.run(0.5)
    assert engage(rig).accepted
    rig.sup.on_corrections(GnssCorrections(stamp=rig.now, source="ntrip", state="stalled", age_s=9.0), rig.now)
    out = rig.run(1.5)
    raised = [a for o in out for a in o.alarms if a.code == AlarmCode.CORRECTIONS_LOST.value]
    assert raised and raised[0].active and raised[0].severity is Severity.WARNING and not raised[0].latched
    assert rig.sup.mode is Mode.AUTO  # the receiver's fall from RTK fixed is what trips
    out = [rig.sup.on_corrections(GnssCorrections(stamp=rig.now, source="ntrip", state="streaming", age_s=0.2),
                                  rig.now)]
    cleared = [a for o in out for a in o.alarms if a.code == AlarmCode.CORRECTIONS_LOST.value]
    assert cleared and not cleared[-1].active
    assert all(a.code != AlarmCode.CORRECTIONS_LOST.value for a in rig.sup.alarms())


def test_a_source_that_has_just_started_is_given_the_alarm_age() -> None:
    rig = Rig.create()
    rig.sup.on_corrections(GnssCorrections(stamp=rig.now, source="ntrip", state="connecting"), rig.now)
    out = rig.run(9.0)
    assert not [a for o in out for a in o.alarms if a.code == AlarmCode.CORRECTIONS_LOST.value]
    rig.sup.on_corrections(GnssCorrections(stamp=rig.now, source="ntrip", state="connecting"), rig.now)
    out = rig.run(1.5)
    lost = [a for o in out for a in o.alarms if a.code == AlarmCode.CORRECTIONS_LOST.value]
    assert lost and "no corrections received" in lost[0].message


def test_config_limits() -> None:
    base = {"vehicle": {"id": "v", "kind": "wheeled"}}
    with pytest.raises(ConfigError, match="supervisor.engage_min_sats = 3 must be an integer in \\[4, 64\\]"):
        vehicle_config_from_dict({**base, "supervisor": {"engage_min_sats": 3}})
    with pytest.raises(ConfigError, match="engage_max_correction_age_s = 20.0 must be at most"):
        vehicle_config_from_dict({**base, "supervisor": {"engage_max_correction_age_s": 20.0}})
