"""Each safety limit is named once (protocol.safety) and the rest is derived from it."""

from __future__ import annotations

import pytest

from rowpilot.protocol import safety
from rowpilot.protocol.messages import VehicleKind
from rowpilot.protocol.steering_can import ECU_TIMEOUT_S
from rowpilot.protocol.steering_gate import CommandSelector, GrantKeeper
from rowpilot.protocol.steering_serial import COMMS_TIMEOUT_S
from rowpilot.services.runtime.config import default_vehicle_config, vehicle_config_from_dict
from rowpilot.services.runtime.errors import ConfigError


def test_the_link_timeout_is_one_number_everywhere():
    assert ECU_TIMEOUT_S is safety.STEERING_LINK_TIMEOUT_S
    assert COMMS_TIMEOUT_S is safety.STEERING_LINK_TIMEOUT_S
    assert safety.GRANT_MAX_AGE_S == safety.STEERING_LINK_TIMEOUT_S
    assert safety.COMMAND_TIMEOUT_MAX_S == safety.STEERING_LINK_TIMEOUT_S
    cfg = default_vehicle_config("t1", VehicleKind.WHEELED)
    assert cfg.supervisor.grant_ttl_s == safety.GRANT_MAX_AGE_S
    assert cfg.supervisor.status_timeout_s == safety.STEERING_LINK_TIMEOUT_S


def test_nothing_may_hold_auto_longer_than_the_device_would():
    with pytest.raises(ValueError):
        GrantKeeper(bytes(32), "t1", lambda: 1, max_age_s=safety.GRANT_MAX_AGE_S + 0.001)
    with pytest.raises(ValueError):
        CommandSelector(VehicleKind.WHEELED, timeout_s=safety.COMMAND_TIMEOUT_MAX_S + 0.001)
    base = {"vehicle": {"id": "t1", "kind": "wheeled"}}
    for section, key in (("supervisor", "grant_ttl_s"), ("can", "command_timeout_s"),
                         ("serial_steering", "command_timeout_s")):
        with pytest.raises(ConfigError, match=f"{section}.{key}"):
            vehicle_config_from_dict({**base, section: {key: safety.STEERING_LINK_TIMEOUT_S + 0.01}}, "v.toml")


@pytest.mark.parametrize(("since", "now", "grace", "within"), [
    (None, 5.0, 2.0, False),  # no condition: nothing to tolerate
    (1.0, 1.0, 0.0, False),  # a zero grace tolerates nothing
    (1.0, 2.999, 2.0, True),
    (1.0, 3.0, 2.0, False),  # at exactly the grace the rule trips
])
def test_the_one_grace_boundary(since, now, grace, within):
    assert safety.within_grace(since, now, grace) is within
