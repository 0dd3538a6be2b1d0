"""The wheeled steering ECU's CAN codec (protocol/steering_can.py) against its DBC.

Spec: docs/paper-wheeled-steering.md, "CAN protocol" and its Decisions.
cantools reading protocol/steering_ecu.dbc is the independent reference: every field
of both frames is swept over its full range in both directions (ours -> cantools,
cantools -> ours), so the DBC and the codec cannot drift apart. The DBC carries the
0x005 angular speed in rad/s (TargetRate, factor and offset); the codec keeps the raw
code n in HostCommand.rate_code, so cantools' rad/s is compared with the codec's own
rate_code_to_radps(n), and cantools encoding that rad/s must give back exactly n.
"""

from __future__ import annotations

import dataclasses
import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.errors import CanCodecError
from rowpilot.protocol.steering_can import (
    ANGLE_RAW_MAX,
    BITRATE_DEFAULT,
    DBC_PATH,
    ECU_TIMEOUT_S,
    ECU_TO_HOST_ID,
    HOST_TO_ECU_ID,
    PERIOD_S,
    EcuFault,
    EcuMode,
    EcuStatus,
    HostCommand,
    counter_step,
    decode_angle_raw,
    decode_ecu_status,
    decode_host_command,
    ecu_requested_mode,
    encode_angle_raw,
    encode_ecu_status,
    encode_host_command,
    fault_names,
    next_counter,
    radps_to_rate_code,
    rate_code_to_radps,
)

TOL = 1e-9  # far below every field's resolution; only float rounding differs

FAULT_SIGNALS = {
    EcuFault.COMMS_TIMEOUT: "FaultCommsTimeout",
    EcuFault.DRIVER_OVERRIDE: "FaultDriverOverride",
    EcuFault.OVER_CURRENT: "FaultOverCurrent",
    EcuFault.OVER_TEMPERATURE: "FaultOverTemperature",
    EcuFault.SENSOR_FAULT: "FaultSensor",
}

BASE_STATUS = EcuStatus(
    mode=EcuMode.AUTO,
    wheel_angle_deg=0.0,
    torque_mv=0.0,
    motor_current_a=0.0,
    board_temp_c=25.0,
    supply_v=12.6,
    clutch_closed=True,
    faults=EcuFault.NONE,
    counter=0,
)


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(DBC_PATH)


@pytest.fixture(scope="module")
def msg5(db):
    return db.get_message_by_frame_id(HOST_TO_ECU_ID)


@pytest.fixture(scope="module")
def msg6(db):
    return db.get_message_by_frame_id(ECU_TO_HOST_ID)


# -- helpers: our dataclasses <-> cantools signal dicts --------------------------------


def command_signals(cmd: HostCommand) -> dict[str, float]:
    return {
        "HostMode": int(cmd.mode),
        "TargetWheelAngle": cmd.target_angle_deg,
        "TargetRate": cmd.rate_radps,
    }


def assert_command_matches(signals: dict, cmd: HostCommand) -> None:
    assert signals["HostMode"] == int(cmd.mode)
    assert signals["TargetWheelAngle"] == pytest.approx(cmd.target_angle_deg, abs=TOL)
    assert signals["TargetRate"] == pytest.approx(cmd.rate_radps, abs=TOL)


def status_signals(status: EcuStatus) -> dict[str, float]:
    signals = {
        "EcuMode": int(status.mode),
        "RollingCounter": status.counter,
        "WheelAngle": status.wheel_angle_deg,
        "ColumnTorque": status.torque_mv,
        "MotorCurrent": status.motor_current_a,
        "BoardTemperature": status.board_temp_c,
        "SupplyVoltage": status.supply_v,
        "ClutchClosed": int(status.clutch_closed),
    }
    for flag, name in FAULT_SIGNALS.items():
        signals[name] = int(flag in status.faults)
    return signals


def assert_status_matches(signals: dict, status: EcuStatus) -> None:
    expected = status_signals(status)
    assert signals.keys() == expected.keys()
    for name, value in expected.items():
        assert signals[name] == pytest.approx(value, abs=TOL), name


def check_status_agreement(msg6, status: EcuStatus) -> None:
    """Ours -> cantools and cantools -> ours, for one status on the raw grid."""
    ours = encode_ecu_status(status)
    assert_status_matches(msg6.decode(ours, decode_choices=False), status)
    theirs = msg6.encode(status_signals(status))
    assert theirs == ours
    assert decode_ecu_status(theirs) == status


# -- strategies (values on each field's raw grid) ----------------------------------------

angle_grid = st.integers(0, ANGLE_RAW_MAX).map(decode_angle_raw)
host_commands = st.builds(
    HostCommand,
    mode=st.sampled_from([EcuMode.MANUAL, EcuMode.AUTO]),
    target_angle_deg=angle_grid,
    rate_code=st.integers(1, 255),
)
statuses = st.builds(
    EcuStatus,
    mode=st.sampled_from(list(EcuMode)),
    wheel_angle_deg=angle_grid,
    torque_mv=st.integers(-5000, 5000).map(float),
    motor_current_a=st.integers(0, 255).map(lambda r: r * 0.5),
    board_temp_c=st.integers(-40, 215).map(float),
    supply_v=st.integers(0, 255).map(lambda r: round(r * 0.1, 1)),
    clutch_closed=st.booleans(),
    faults=st.integers(0, 0x1F).map(EcuFault),
    counter=st.integers(0, 15),
)


# -- bus parameters -------------------------------------------------------------------


def test_constants_follow_the_spec():
    assert (HOST_TO_ECU_ID, ECU_TO_HOST_ID) == (0x005, 0x006)
    assert BITRATE_DEFAULT == 500_000
    assert PERIOD_S == 0.02
    assert ECU_TIMEOUT_S == 0.2
    assert (EcuMode.MANUAL, EcuMode.AUTO) == (0, 2)


def test_dbc_describes_both_frames(db, msg5, msg6):
    assert DBC_PATH.name == "steering_ecu.dbc" and DBC_PATH.parent.name == "protocol"
    assert db.buses[0].baudrate == BITRATE_DEFAULT
    assert {n.name for n in db.nodes} == {"HOST", "STEERING_ECU"}
    assert (msg5.length, msg5.senders, msg5.cycle_time, msg5.is_extended_frame) == (8, ["HOST"], 20, False)
    assert (msg6.length, msg6.senders, msg6.cycle_time, msg6.is_extended_frame) == (8, ["STEERING_ECU"], 20, False)
    for msg in (msg5, msg6):
        assert msg.comment
        for signal in msg.signals:
            assert signal.comment, signal.name
    for msg, name in [(msg5, "TargetWheelAngle"), (msg6, "WheelAngle"), (msg6, "ColumnTorque")]:
        assert msg.get_signal_by_name(name).byte_order == "big_endian", name
    assert msg6.get_signal_by_name("ColumnTorque").is_signed
    angle = msg5.get_signal_by_name("TargetWheelAngle")
    assert (angle.scale, angle.offset, angle.minimum, angle.maximum) == (0.1, -40, -40, 40)
    assert msg5.get_signal_by_name("HostMode").choices == {0: "MANUAL", 2: "AUTO"}
    rate = msg5.get_signal_by_name("TargetRate")
    assert (rate.minimum, rate.maximum, rate.unit) == (0.157, 0.576, "rad/s")
    assert rate.scale == pytest.approx((0.576 - 0.157) / 254, rel=1e-15)
    assert rate.offset == pytest.approx(0.157 - (0.576 - 0.157) / 254, rel=1e-15)
    assert msg6.get_signal_by_name("EcuMode").choices == {0: "MANUAL", 2: "AUTO", 3: "FAULT"}


# -- acceptance (spec frames) -------------------------------------------------------------


def test_acceptance_auto_centre_fastest(msg5):
    data = bytes.fromhex("02 00 00 00 00 01 90 FF")
    signals = msg5.decode(data)
    assert signals["HostMode"] == "AUTO"
    assert signals["TargetWheelAngle"] == pytest.approx(0.0, abs=TOL)
    assert signals["TargetRate"] == pytest.approx(0.576, abs=1e-12)  # rad/s
    assert msg5.decode(data, scaling=False)["TargetRate"] == 255

    cmd = decode_host_command(data)
    assert cmd == HostCommand(EcuMode.AUTO, 0.0, 255)
    assert cmd.rate_radps == pytest.approx(0.576, abs=1e-12)
    assert encode_host_command(cmd) == data


def test_acceptance_manual_full_right_slowest(msg5):
    data = bytes.fromhex("00 00 00 00 00 00 00 01")
    signals = msg5.decode(data)
    assert signals["HostMode"] == "MANUAL"
    assert signals["TargetWheelAngle"] == pytest.approx(-40.0, abs=TOL)
    assert signals["TargetRate"] == pytest.approx(0.157, abs=1e-12)  # rad/s
    assert msg5.decode(data, scaling=False)["TargetRate"] == 1

    cmd = decode_host_command(data)
    assert cmd == HostCommand(EcuMode.MANUAL, -40.0, 1)
    assert cmd.rate_radps == pytest.approx(0.157, abs=1e-12)
    assert encode_host_command(cmd) == data


# -- angle and rate helpers -----------------------------------------------------------


def test_angle_encoding_points():
    assert [encode_angle_raw(a) for a in (-40.0, 0.0, 40.0, 12.34, -0.04)] == [0, 400, 800, 523, 400]
    assert [decode_angle_raw(r) for r in (0, 400, 800, 401)] == [-40.0, 0.0, 40.0, 0.1]


def test_angle_raw_round_trips_over_the_whole_range():
    assert all(encode_angle_raw(decode_angle_raw(r)) == r for r in range(ANGLE_RAW_MAX + 1))


@pytest.mark.parametrize("angle", [40.01, -40.01, 90.0, math.nan, math.inf, -math.inf])
def test_angle_out_of_range_is_an_error(angle):
    with pytest.raises(CanCodecError, match="angle"):
        encode_angle_raw(angle)


@pytest.mark.parametrize("raw", [801, 0xFFFF, -1])
def test_angle_raw_out_of_range_is_an_error(raw):
    with pytest.raises(CanCodecError, match="angle"):
        decode_angle_raw(raw)


def test_rate_mapping_endpoints_and_linearity():
    assert rate_code_to_radps(1) == pytest.approx(0.157, abs=1e-12)
    assert rate_code_to_radps(255) == pytest.approx(0.576, abs=1e-12)
    step = (0.576 - 0.157) / 254
    for n in range(1, 255):
        assert rate_code_to_radps(n + 1) - rate_code_to_radps(n) == pytest.approx(step, abs=1e-12)


def test_rate_code_inverse_is_exact_for_every_code():
    assert all(radps_to_rate_code(rate_code_to_radps(n)) == n for n in range(1, 256))


def test_rate_request_is_clamped_into_the_ecu_range():
    assert radps_to_rate_code(0.096) == 1  # the paper's test speed is below the range
    assert radps_to_rate_code(0.0) == 1
    assert radps_to_rate_code(0.581) == 255  # the paper's measured top speed
    assert radps_to_rate_code(10.0) == 255


@pytest.mark.parametrize("rate", [-0.1, math.nan, math.inf])
def test_rate_request_that_is_no_speed_is_an_error(rate):
    with pytest.raises(CanCodecError, match="rate_radps"):
        radps_to_rate_code(rate)


@pytest.mark.parametrize("code", [0, 256, -1])
def test_rate_code_out_of_range_is_an_error(code):
    with pytest.raises(CanCodecError, match="rate_code"):
        rate_code_to_radps(code)


@given(st.floats(0.157, 0.576))
def test_nearest_rate_code_is_within_half_a_step(rate):
    code = radps_to_rate_code(rate)
    assert abs(rate_code_to_radps(code) - rate) <= (0.576 - 0.157) / 254 / 2 + 1e-12


# -- 0x005 agreement with cantools over the full range -----------------------------------


@pytest.mark.parametrize("mode", [EcuMode.MANUAL, EcuMode.AUTO])
def test_0x005_every_angle_agrees_with_cantools(msg5, mode):
    for raw in range(ANGLE_RAW_MAX + 1):
        cmd = HostCommand(mode, decode_angle_raw(raw), 128)
        ours = encode_host_command(cmd)
        assert int.from_bytes(ours[5:7], "big") == raw
        assert_command_matches(msg5.decode(ours, decode_choices=False), cmd)
        theirs = msg5.encode(command_signals(cmd))
        assert theirs == ours
        assert decode_host_command(theirs) == cmd


@pytest.mark.parametrize("mode", [EcuMode.MANUAL, EcuMode.AUTO])
def test_0x005_every_rate_code_agrees_with_cantools(msg5, mode):
    for code in range(1, 256):
        cmd = HostCommand(mode, 0.0, code)
        ours = encode_host_command(cmd)
        assert ours[7] == code
        assert msg5.decode(ours, scaling=False)["TargetRate"] == code
        assert_command_matches(msg5.decode(ours, decode_choices=False), cmd)  # rad/s
        theirs = msg5.encode(command_signals(cmd))  # the codec's rad/s -> cantools raw
        assert theirs[7] == code
        assert theirs == ours
        assert decode_host_command(theirs) == cmd


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=8, max_size=8))
def test_0x005_any_frame_we_accept_cantools_reads_the_same(msg5, data):
    raw = msg5.decode(data, decode_choices=False, scaling=False)
    valid = raw["HostMode"] in (0, 2) and raw["TargetWheelAngle"] <= 800 and raw["TargetRate"] >= 1
    if not valid:
        with pytest.raises(CanCodecError):
            decode_host_command(data)
        return
    assert_command_matches(msg5.decode(data, decode_choices=False), decode_host_command(data))


# -- 0x005 round trips and errors --------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(host_commands)
def test_0x005_round_trip_on_the_grid(cmd):
    data = encode_host_command(cmd)
    assert len(data) == 8 and data[1:5] == bytes(4)
    assert decode_host_command(data) == cmd


@settings(max_examples=200, deadline=None)
@given(st.floats(-40.0, 40.0), st.integers(1, 255))
def test_0x005_round_trip_quantises_the_angle_to_0_1_deg(angle, code):
    cmd = decode_host_command(encode_host_command(HostCommand(EcuMode.AUTO, angle, code)))
    assert abs(cmd.target_angle_deg - angle) <= 0.05 + 1e-9
    assert cmd.rate_code == code


@pytest.mark.parametrize("mode_byte", [1, 3, 0x80, 0xFF])
def test_0x005_unknown_mode_byte_is_an_error(mode_byte):
    with pytest.raises(CanCodecError, match="mode"):
        decode_host_command(bytes([mode_byte, 0, 0, 0, 0, 0x01, 0x90, 0x80]))


def test_0x005_raw_angle_801_is_an_error():
    with pytest.raises(CanCodecError, match="angle.*801"):
        decode_host_command(bytes.fromhex("02 00 00 00 00 03 21 80"))
    decode_host_command(bytes.fromhex("02 00 00 00 00 03 20 80"))  # 800 is the limit


def test_0x005_rate_code_0_is_an_error():
    with pytest.raises(CanCodecError, match="rate"):
        decode_host_command(bytes.fromhex("02 00 00 00 00 01 90 00"))


@pytest.mark.parametrize("length", [0, 1, 7, 9, 16])
def test_0x005_wrong_length_is_an_error(length):
    with pytest.raises(CanCodecError, match="8 data bytes"):
        decode_host_command(bytes(length))


def test_0x005_reserved_bytes_are_ignored_as_the_ecu_does():
    assert decode_host_command(bytes.fromhex("02 AA BB CC DD 01 90 FF")) == HostCommand(EcuMode.AUTO, 0.0, 255)


@pytest.mark.parametrize(
    ("cmd", "field"),
    [
        (HostCommand(EcuMode.FAULT, 0.0, 1), "mode"),
        (HostCommand(EcuMode.AUTO, 40.1, 1), "target_angle_deg"),
        (HostCommand(EcuMode.AUTO, math.nan, 1), "target_angle_deg"),
        (HostCommand(EcuMode.AUTO, 0.0, 0), "rate_code"),
        (HostCommand(EcuMode.AUTO, 0.0, 256), "rate_code"),
        (HostCommand(EcuMode.AUTO, 0.0, 1.0), "rate_code"),  # type: ignore[arg-type]
    ],
)
def test_0x005_encode_rejects_out_of_range_commands(cmd, field):
    with pytest.raises(CanCodecError, match=field):
        encode_host_command(cmd)


def test_ecu_reads_only_0x02_as_auto():
    """Spec ECU rule: Data[0] != 0x02 opens the clutch and leaves auto."""
    assert [b for b in range(256) if ecu_requested_mode(b) is EcuMode.AUTO] == [2]
    assert ecu_requested_mode(0xFF) is EcuMode.MANUAL


# -- 0x006 agreement with cantools, field by field over the full range ------------------


def test_0x006_every_wheel_angle_agrees_with_cantools(msg6):
    for raw in range(ANGLE_RAW_MAX + 1):
        check_status_agreement(msg6, dataclasses.replace(BASE_STATUS, wheel_angle_deg=decode_angle_raw(raw)))


def test_0x006_every_torque_agrees_with_cantools(msg6):
    for torque_mv in range(-5000, 5001):
        check_status_agreement(msg6, dataclasses.replace(BASE_STATUS, torque_mv=float(torque_mv)))


def test_0x006_every_byte_field_agrees_with_cantools(msg6):
    for raw in range(256):
        check_status_agreement(msg6, dataclasses.replace(BASE_STATUS, motor_current_a=raw * 0.5))
        check_status_agreement(msg6, dataclasses.replace(BASE_STATUS, board_temp_c=raw - 40.0))
        check_status_agreement(msg6, dataclasses.replace(BASE_STATUS, supply_v=round(raw * 0.1, 1)))


def test_0x006_every_mode_counter_clutch_and_fault_agrees_with_cantools(msg6):
    for mode in EcuMode:
        for counter in range(16):
            check_status_agreement(msg6, dataclasses.replace(BASE_STATUS, mode=mode, counter=counter))
    for clutch in (False, True):
        for bits in range(0x20):
            check_status_agreement(msg6, dataclasses.replace(BASE_STATUS, clutch_closed=clutch, faults=EcuFault(bits)))


@settings(max_examples=300, deadline=None)
@given(statuses)
def test_0x006_combinations_agree_with_cantools(msg6, status):
    check_status_agreement(msg6, status)


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=8, max_size=8))
def test_0x006_any_frame_we_accept_cantools_reads_the_same(msg6, data):
    try:
        status = decode_ecu_status(data)
    except CanCodecError:
        raw = msg6.decode(data, decode_choices=False, scaling=False)
        assert (
            raw["EcuMode"] not in (0, 2, 3)
            or raw["WheelAngle"] > 800
            or abs(raw["ColumnTorque"]) > 5000
            or data[7] & 0x60
        )
        return
    assert_status_matches(msg6.decode(data, decode_choices=False), status)


def test_0x006_layout_example():
    status = EcuStatus(
        mode=EcuMode.AUTO,
        wheel_angle_deg=-12.3,
        torque_mv=-4321.0,
        motor_current_a=33.5,
        board_temp_c=45.0,
        supply_v=13.8,
        clutch_closed=True,
        faults=EcuFault.OVER_CURRENT | EcuFault.COMMS_TIMEOUT,
        counter=9,
    )
    # 0x29: mode 2, counter 9; 277 << 14 | (-4321 & 0x3FFF) = 0x456F1F; 67; 85; 138; 0x85.
    assert encode_ecu_status(status) == bytes.fromhex("29 45 6F 1F 43 55 8A 85")


# -- 0x006 round trips and errors --------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(statuses)
def test_0x006_round_trip_on_the_grid(status):
    assert decode_ecu_status(encode_ecu_status(status)) == status


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-40.0, 40.0),
    st.floats(-5000.0, 5000.0),
    st.floats(0.0, 127.5),
    st.floats(-40.0, 215.0),
    st.floats(0.0, 25.5),
)
def test_0x006_round_trip_quantises_to_the_field_resolution(angle, torque, current, temp, supply):
    status = dataclasses.replace(
        BASE_STATUS,
        wheel_angle_deg=angle,
        torque_mv=torque,
        motor_current_a=current,
        board_temp_c=temp,
        supply_v=supply,
    )
    back = decode_ecu_status(encode_ecu_status(status))
    assert abs(back.wheel_angle_deg - angle) <= 0.05 + 1e-9
    assert abs(back.torque_mv - torque) <= 0.5 + 1e-9
    assert abs(back.motor_current_a - current) <= 0.25 + 1e-9
    assert abs(back.board_temp_c - temp) <= 0.5 + 1e-9  # offset added before rounding
    assert abs(back.supply_v - supply) <= 0.05 + 1e-9


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("wheel_angle_deg", 40.1),
        ("wheel_angle_deg", -40.1),
        ("torque_mv", 5000.5),
        ("torque_mv", -5001.0),
        ("torque_mv", math.nan),
        ("motor_current_a", 127.6),
        ("motor_current_a", -0.1),
        ("board_temp_c", -41.0),
        ("board_temp_c", 215.5),
        ("supply_v", 25.6),
        ("supply_v", -0.1),
        ("supply_v", math.inf),
        ("counter", 16),
        ("counter", -1),
        ("faults", 0x20),
        ("faults", 0x80),
        ("clutch_closed", 1),
        ("mode", 1),
    ],
)
def test_0x006_encode_rejects_out_of_range_values(field, value):
    with pytest.raises(CanCodecError, match=field):
        encode_ecu_status(dataclasses.replace(BASE_STATUS, **{field: value}))


@pytest.mark.parametrize("mode_nibble", [1, 4, 0xF])
def test_0x006_unknown_mode_is_an_error(mode_nibble):
    with pytest.raises(CanCodecError, match="mode"):
        decode_ecu_status(bytes([mode_nibble << 4, 0x64, 0, 0, 0, 0, 0, 0]))


def test_0x006_raw_angle_801_is_an_error():
    with pytest.raises(CanCodecError, match="angle.*801"):
        decode_ecu_status(bytes([0x20, 801 >> 2, (801 & 0x3) << 6, 0, 0, 0, 0, 0]))


def test_0x006_torque_beyond_5000_mv_is_an_error():
    word = (400 << 14) | 5001
    with pytest.raises(CanCodecError, match="torque"):
        decode_ecu_status(bytes([0x20]) + word.to_bytes(3, "big") + bytes(4))


@pytest.mark.parametrize("flags", [0x20, 0x40, 0xE0])
def test_0x006_reserved_bits_are_an_error(flags):
    with pytest.raises(CanCodecError, match="reserved"):
        decode_ecu_status(bytes([0x20, 0x64, 0, 0, 0, 0, 0, flags]))


@pytest.mark.parametrize("length", [0, 7, 9])
def test_0x006_wrong_length_is_an_error(length):
    with pytest.raises(CanCodecError, match="8 data bytes"):
        decode_ecu_status(bytes(length))


# -- garbage: only CanCodecError may escape ----------------------------------------------


@settings(max_examples=500, deadline=None)
@given(st.binary(min_size=0, max_size=16))
def test_garbage_raises_only_can_codec_error(data):
    for decode in (decode_host_command, decode_ecu_status):
        try:
            decode(data)
        except CanCodecError:
            pass


@pytest.mark.parametrize("data", ["02000000000190ff", 8, None, [2, 0, 0, 0, 0, 1, 0x90, 0xFF]])
def test_non_bytes_input_is_a_can_codec_error(data):
    for decode in (decode_host_command, decode_ecu_status):
        with pytest.raises(CanCodecError, match="expected bytes"):
            decode(data)


def test_bytearray_and_memoryview_are_accepted():
    data = bytes.fromhex("02 00 00 00 00 01 90 FF")
    assert decode_host_command(bytearray(data)) == decode_host_command(memoryview(data))


# -- counter and faults ------------------------------------------------------------------


def test_counter_rolls_over_at_16():
    assert [next_counter(c) for c in (0, 1, 14, 15)] == [1, 2, 15, 0]


def test_counter_step_tells_frozen_from_lost_frames():
    assert counter_step(15, 0) == 1  # normal, across the wrap
    assert counter_step(7, 7) == 0  # frozen ECU
    assert counter_step(3, 6) == 3  # two frames lost
    with pytest.raises(CanCodecError, match="counter"):
        counter_step(0, 16)


def test_fault_names_for_steer_status():
    assert fault_names(EcuFault.NONE) == ()
    assert fault_names(EcuFault.SENSOR_FAULT | EcuFault.COMMS_TIMEOUT) == ("comms_timeout", "sensor_fault")
    assert len(fault_names(EcuFault(0x1F))) == 5
