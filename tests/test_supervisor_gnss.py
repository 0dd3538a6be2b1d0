"""Supervisor GNSS preconditions: satellites, HDOP and correction age
(services/supervisor/core.py check_gnss_geometry, check_corrections_fresh,
check_corrections_alarm), on the rig of tests/test_supervisor_core.py."""

from __future__ import annotations

import msgspec
import pytest

from rowpilot.protocol.messages import GnssCorrections, Mode, Severity
from rowpilot.services.runtime.config import vehicle_config_from_dict
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.supervisor.core import AlarmCode
from test_supervisor_core import Rig, fix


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


def test_config_limits() -> None:
    base = {"vehicle": {"id": "v", "kind": "wheeled"}}
    with pytest.raises(ConfigError, match="supervisor.engage_min_sats = 3 must be an integer in \\[4, 64\\]"):
        vehicle_config_from_dict({**base, "supervisor": {"engage_min_sats": 3}})
    with pytest.raises(ConfigError, match="engage_max_correction_age_s = 20.0 must be at most"):
        vehicle_config_from_dict({**base, "supervisor": {"engage_max_correction_age_s": 20.0}})
