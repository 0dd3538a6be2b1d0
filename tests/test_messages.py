"""Message types: JSON round trips, and decode errors that name the key and field."""

import json

import msgspec
import pytest
from hypothesis import given, settings, strategies as st

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import KeySpace, Signal
from support.examples import EXAMPLES, OTHER_EXAMPLES

KEYS = KeySpace("t1")
ALL = list(EXAMPLES.values()) + OTHER_EXAMPLES


def test_every_signal_has_a_type_and_an_example():
    assert set(m.SIGNAL_TYPES) == set(Signal)
    assert set(EXAMPLES) == set(Signal)


@pytest.mark.parametrize("msg", ALL, ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    data = m.encode(msg)
    doc = json.loads(data)  # plain JSON any Zenoh tool can read
    assert isinstance(doc, dict)
    assert m.decode(data, type(msg)) == msg


@pytest.mark.parametrize("signal", list(Signal), ids=lambda s: s.path)
def test_decode_signal(signal):
    msg = EXAMPLES[signal]
    assert m.decode_signal(signal, m.encode(msg)) == msg


def test_units_in_field_names():
    fix = EXAMPLES[Signal.GNSS_FIX]
    names = set(msgspec.structs.asdict(fix))
    assert {"lat_deg", "lon_deg", "alt_m", "east_m", "north_m", "speed_mps", "course_deg"} <= names


WRONG = {int: "x", float: "x", str: 12, bool: "yes", list: 3, dict: [1]}


def _wrong_value(value):
    for tp, bad in WRONG.items():
        if isinstance(value, tp):
            return bad
    return {"nested": True}


@pytest.mark.parametrize("signal", list(Signal), ids=lambda s: s.path)
def test_wrong_typed_field_names_key_and_field(signal):
    msg = EXAMPLES[signal]
    doc = json.loads(m.encode(msg))
    key = KEYS.key(signal)
    for field, value in doc.items():
        if value is None:
            continue
        bad = dict(doc)
        bad[field] = _wrong_value(value)
        with pytest.raises(MessageDecodeError) as info:
            m.decode_signal(signal, json.dumps(bad).encode(), key)
        assert info.value.key == key
        assert info.value.field.split("[")[0].split(".")[0] == field, str(info.value)
        assert key in str(info.value) and field in str(info.value)


@pytest.mark.parametrize("payload,field", [
    (b"", "$"), (b"not json", "$"), (b"[1,2]", "$"), (b"null", "$"), (b'{"stamp": 1}', "lat_deg"),
    (b'{"stamp":1,"lat_deg":91,"lon_deg":0,"alt_m":0,"quality":4,"sats":1}', "lat_deg"),
    (b'{"stamp":1,"lat_deg":0,"lon_deg":0,"alt_m":0,"quality":12,"sats":1}', "quality"),
    (b'{"stamp":1,"lat_deg":0,"lon_deg":0,"alt_m":0,"quality":4,"sats":1,"course_deg":360}', "course_deg"),
    (b'{"stamp":-5,"lat_deg":0,"lon_deg":0,"alt_m":0,"quality":4,"sats":1}', "stamp"),
    (b'{"stamp":1,"lat_deg":NaN}', "$"),
])
def test_malformed_fix(payload, field):
    with pytest.raises(MessageDecodeError) as info:
        m.decode(payload, m.GnssFix, "rowpilot/t1/gnss/fix")
    assert info.value.field == field


def test_nan_is_refused_on_decode():
    fix = msgspec.structs.replace(EXAMPLES[Signal.GNSS_FIX], lat_deg=float("nan"))
    with pytest.raises(MessageDecodeError) as info:
        m.decode(m.encode(fix), m.GnssFix)
    assert info.value.field == "lat_deg"


def test_nested_field_path():
    bad = b'{"stamp":1,"devices":[{"device":"gnss","protocol":"nmea","path":5}]}'
    with pytest.raises(MessageDecodeError) as info:
        m.decode(bad, m.SimDevices)
    assert info.value.field == "devices[0].path"


def test_enum_value_checked():
    with pytest.raises(MessageDecodeError) as info:
        m.decode(b'{"stamp":1,"mode":"turbo"}', m.SupervisorMode)
    assert info.value.field == "mode"


def test_unknown_fields_are_ignored_for_forward_compatibility():
    doc = json.loads(m.encode(EXAMPLES[Signal.SUPERVISOR_MODE]))
    doc["new_field_from_a_newer_version"] = 1
    assert m.decode(json.dumps(doc).encode(), m.SupervisorMode) == EXAMPLES[Signal.SUPERVISOR_MODE]


JSON = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=150)
@given(st.sampled_from(list(Signal)), st.dictionaries(st.text(max_size=12), JSON, max_size=6))
def test_random_objects_only_raise_decode_error(signal, doc):
    base = json.loads(m.encode(EXAMPLES[signal]))
    base.update(doc)
    try:
        m.decode_signal(signal, json.dumps(base).encode())
    except MessageDecodeError:
        pass


@settings(max_examples=150)
@given(st.binary(max_size=64))
def test_random_bytes_only_raise_decode_error(data):
    for tp in (m.GnssFix, m.SteerStatus, m.EngageRequest):
        try:
            m.decode(data, tp)
        except MessageDecodeError:
            pass
