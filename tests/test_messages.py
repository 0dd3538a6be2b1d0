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


# -- decode is total: payload caps, the nesting cap, and nothing but MessageDecodeError -------------

DEEP_OBJECTS = b'{"a":' * 1000 + b"1" + b"}" * 1000  # ~6 KB: RecursionError inside msgspec without the cap
DEEP_ARRAYS = b'{"stamp":1.0,"x":' + b"[" * 1000 + b"]" * 1000 + b"}"
EVERY_TYPE = sorted({*m.SIGNAL_TYPES.values(), m.EngageReply, m.Diagnostics}, key=lambda t: t.__name__)


def _nested(depth: int) -> bytes:
    """A valid supervisor/mode with an unknown field nested ``depth`` levels in all."""
    inner = depth - 1  # the message object itself is one level
    return b'{"stamp":1.0,"mode":"manual","x":' + b"[" * inner + b"]" * inner + b"}"


@pytest.mark.parametrize("payload", [DEEP_OBJECTS, DEEP_ARRAYS, b"[" * 5000, b'{"x":' + b"{" * 20000],
                         ids=["objects", "arrays", "unclosed", "unclosed_objects"])
@pytest.mark.parametrize("msg_type", EVERY_TYPE, ids=lambda t: t.__name__)
def test_deep_nesting_is_a_decode_error_for_every_type(msg_type, payload):
    with pytest.raises(MessageDecodeError) as info:
        m.decode(payload, msg_type, "rowpilot/t1/any")
    assert info.value.field == "$" and info.value.key == "rowpilot/t1/any"


def test_depth_cap_boundary():
    assert m.decode(_nested(m.MAX_DEPTH), m.SupervisorMode).mode is m.Mode.MANUAL
    with pytest.raises(MessageDecodeError) as info:
        m.decode(_nested(m.MAX_DEPTH + 1), m.SupervisorMode)
    assert "nested deeper than 32" in info.value.reason


def test_brackets_inside_strings_do_not_count():
    reason = "[" * 500 + '\\"{' * 100 + "\\\\" + "}" * 3
    payload = json.dumps({"stamp": 1.0, "mode": "manual", "reason": reason}).encode()
    assert m.decode(payload, m.SupervisorMode).reason == reason


def _depth(obj) -> int:
    if isinstance(obj, (list, dict)):
        return 1 + max((_depth(v) for v in (obj.values() if isinstance(obj, dict) else obj)), default=0)
    return 0


TRICKY_TEXT = st.sampled_from(['[', ']', '{', '}', '"', '\\', '\\"', '\\\\', 'a', '[{"\\']) | st.text(max_size=4)
DEEP_JSON = st.recursive(st.none() | st.integers() | st.lists(TRICKY_TEXT, max_size=3).map("".join),
                         lambda c: st.lists(c, max_size=3) | st.dictionaries(TRICKY_TEXT, c, max_size=3),
                         max_leaves=60)


@settings(max_examples=300)
@given(DEEP_JSON, st.integers(min_value=0, max_value=40))
def test_nesting_check_is_exact(doc, limit):
    assert m.nesting_exceeds(json.dumps(doc).encode(), limit) == (_depth(doc) > limit)


def test_payload_cap_default_and_boundary():
    msg = EXAMPLES[Signal.GNSS_FIX]
    body = m.encode(msg)
    padded = body[:-1] + b" " * (m.MAX_PAYLOAD_BYTES - len(body)) + b"}"
    assert len(padded) == m.MAX_PAYLOAD_BYTES == m.payload_limit(m.GnssFix) == 64 * 1024
    assert m.decode(padded, m.GnssFix) == msg
    over = body[:-1] + b" " * (m.MAX_PAYLOAD_BYTES + 1 - len(body)) + b"}"
    with pytest.raises(MessageDecodeError) as info:
        m.decode(over, m.GnssFix, "rowpilot/t1/gnss/fix")
    assert info.value.field == "$" and "65537 bytes" in info.value.reason


@pytest.mark.parametrize("size", [2 * 1024 * 1024, 10 * 1024 * 1024])
@pytest.mark.parametrize("msg_type", EVERY_TYPE, ids=lambda t: t.__name__)
def test_huge_payloads_refused_before_parsing(msg_type, size):
    payload = b'{"stamp":1.0,"pad":"' + b"x" * size + b'"}'
    with pytest.raises(MessageDecodeError) as info:
        m.decode(payload, msg_type)
    if size > m.payload_limit(msg_type):
        assert "limit" in info.value.reason


def test_nav_plan_has_room_for_a_big_field():
    """nav/plan is the one larger type: a 1000-row wheeled field decodes, and
    every other example is far below its cap."""
    from rowpilot.services.navigator.plans import PlanParams, plan_field, to_nav_plan

    plan = plan_field(PlanParams(0.0, 0.0, 0.0, 1000.0, 3.0, 1000, "left", "wheeled", headland_width_m=20.0))
    data = m.encode(to_nav_plan(plan.path, "big", 1.0))
    assert 3_000_000 < len(data) < m.payload_limit(m.NavPlan) == 4 * 1024 * 1024
    assert len(m.decode(data, m.NavPlan).segments) == len(plan.path.segments)
    for msg in ALL:
        assert len(m.encode(msg)) < m.payload_limit(type(msg)) // 16
        assert not m.nesting_exceeds(m.encode(msg))


NON_FINITE = [b"1e999", b"-1e999", b'"NaN"', b'"nan"', b'"Infinity"', b'"-inf"', b"NaN", b"Infinity"]


@pytest.mark.parametrize("value", NON_FINITE, ids=lambda v: v.decode())
@pytest.mark.parametrize("signal", list(Signal), ids=lambda s: s.path)
def test_non_finite_numbers_are_refused_in_every_float_field(signal, value):
    doc = json.loads(m.encode(EXAMPLES[signal]))
    floats = [k for k, v in doc.items() if isinstance(v, float)]
    for field in floats:
        text = json.dumps({**doc, field: "@"}).encode().replace(b'"@"', value)
        with pytest.raises(MessageDecodeError) as info:
            m.decode_signal(signal, text)
        assert info.value.field in (field, "$"), str(info.value)


def test_decode_errors_of_any_kind_are_translated(monkeypatch):
    """The depth check is the first line; a RecursionError (or anything else)
    from the decoder itself still comes out as a MessageDecodeError."""
    monkeypatch.setattr(m, "nesting_exceeds", lambda data, limit=m.MAX_DEPTH: False)
    with pytest.raises(MessageDecodeError) as info:
        m.decode(DEEP_ARRAYS, m.SupervisorMode, "k")
    assert info.value.field == "$" and "nested too deep" in info.value.reason

    class Boom(msgspec.Struct):
        x: int

        def __post_init__(self):
            raise MemoryError("no room")

    with pytest.raises(MessageDecodeError) as info:
        m.decode(b'{"x": 1}', Boom)
    assert "MemoryError" in info.value.reason


@pytest.mark.parametrize("payload", [None, 5, 1.5, object(), ["a"]], ids=repr)
def test_payloads_that_are_not_bytes(payload):
    with pytest.raises(MessageDecodeError) as info:
        m.decode(payload, m.GnssFix, "k")
    assert "not bytes" in info.value.reason


def test_bytes_like_payloads_decode():
    data = m.encode(EXAMPLES[Signal.STEER_STATUS])
    for payload in (bytearray(data), memoryview(data)):
        assert m.decode(payload, m.SteerStatus) == EXAMPLES[Signal.STEER_STATUS]
