import pytest
from hypothesis import given, strategies as st

from rowpilot.protocol.errors import InvalidKeyError, ProtocolError
from rowpilot.protocol.keys import KeySpace, Signal, keyexpr_intersects, parse_key, validate_vehicle_id


def test_key_layout():
    ks = KeySpace("orchard1")
    assert ks.key(Signal.GNSS_FIX) == "rowpilot/orchard1/gnss/fix"
    assert ks.key(Signal.SUPERVISOR_ENGAGE) == "rowpilot/orchard1/supervisor/engage"
    assert ks.health("gnss") == "rowpilot/orchard1/health/gnss"
    assert ks.diagnostics("bridge-can") == "rowpilot/orchard1/diag/bridge-can"
    assert ks.everything() == "rowpilot/orchard1/**"


def test_every_design_key_exists():
    design = {"gnss/fix", "gnss/heading", "compass/attitude", "nav/state", "nav/steer_request",
              "steer/command", "steer/status", "supervisor/mode", "supervisor/alarm",
              "supervisor/engage", "sim/truth"}
    assert design <= {s.path for s in Signal}


@pytest.mark.parametrize("bad", ["", "a*b", "a$b", "a/b", "a?b", "a#b", "**", "x" * 65, "sp ace"])
def test_bad_vehicle_ids_refused(bad):
    with pytest.raises(InvalidKeyError):
        KeySpace(bad)


def test_invalid_key_error_is_a_protocol_error():
    with pytest.raises(ProtocolError):
        validate_vehicle_id("a*")


def test_parse_key_round_trip():
    p = parse_key("rowpilot/t-1/nav/state")
    assert (p.vehicle, p.domain, p.signal, p.known) == ("t-1", "nav", "state", Signal.NAV_STATE)
    assert parse_key("rowpilot/t1/health/gnss").known is None
    for bad in ["rowpilot/t1/gnss", "other/t1/gnss/fix", "rowpilot/t*/gnss/fix", "rowpilot/t1/gnss/fix/x"]:
        with pytest.raises(InvalidKeyError):
            parse_key(bad)


@given(st.text(max_size=80))
def test_vehicle_id_validation_never_crashes(text):
    try:
        assert validate_vehicle_id(text) == text
        assert not set(text) & set("*$/?#")
    except InvalidKeyError:
        pass


@pytest.mark.parametrize("expr,key,expected", [
    ("rowpilot/**", "rowpilot/t1/gnss/fix", True),
    ("rowpilot/*/gnss/fix", "rowpilot/t1/gnss/fix", True),
    ("rowpilot/t1/health/*", "rowpilot/t1/health/gnss", True),
    ("rowpilot/t1/health/*", "rowpilot/t2/health/gnss", False),
    ("rowpilot/*/gnss", "rowpilot/t1/gnss/fix", False),
    ("a/**/c", "a/c", True),
    ("a/**/c", "a/b/b/c", True),
    ("a/**/c", "a/b/d", False),
])
def test_keyexpr_intersects(expr, key, expected):
    assert keyexpr_intersects(expr, key) is expected
    assert keyexpr_intersects(key, expr) is expected
