"""The ISOBUS guidance codec (protocol/isobus_guidance.py) against its J1939 DBC, and
the address-claim state machine.

cantools reading protocol/isobus_guidance.dbc is the independent reference, as for
the ECU's DBC (tests/test_steering_can.py): every field of GSC, GMI and Address
Claimed is swept over its full range both ways (ours -> cantools, cantools ->
ours); identifiers are checked against cantools' own J1939 packing. Vectors from
public sources (docs/isobus.md "Sources") are pinned as they were published.
"""

from __future__ import annotations

import cantools
import cantools.j1939
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol import isobus_guidance as g
from rowpilot.protocol.errors import CanCodecError
from rowpilot.protocol.isobus_guidance import (
    AddressClaimer,
    ClaimState,
    CurvatureCommandStatus,
    GuidanceLimitStatus,
    GuidanceMachineInfo,
    GuidanceSystemCommand,
    IsoName,
    J1939Id,
    MechanicalLockout,
    ResetRequest,
    TwoBit,
)

GSC_ID = 0x0CAD131C  # AgOpenGPS' CAN firmware, Valtra/Massey (Danfoss ISO): 0x1C -> 0x13
GMI_ID = 0x0CAC1C13


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(g.DBC_PATH)


@pytest.fixture(scope="module")
def gsc_msg(db):
    return db.get_message_by_name("GuidanceSystemCommand")


@pytest.fixture(scope="module")
def gmi_msg(db):
    return db.get_message_by_name("GuidanceMachineInfo")


@pytest.fixture(scope="module")
def claim_msg(db):
    return db.get_message_by_name("AddressClaimed")


# -- the facts -------------------------------------------------------------------------------------


def test_constants_follow_the_sources():
    assert (g.PGN_GSC, g.PGN_GMI, g.PGN_ADDRESS_CLAIMED, g.PGN_REQUEST) == (44288, 44032, 60928, 59904)
    assert g.GUIDANCE_PRIORITY == 3 and g.ADDRESS_CLAIM_PRIORITY == 6
    assert g.CURVATURE_RAW_ZERO == 32128 and g.encode_curvature_raw(0.0) == 32128
    assert (g.CURVATURE_MIN_KM, g.CURVATURE_MAX_KM, g.CURVATURE_RAW_MAX) == (-8032.0, 8031.75, 64255)
    assert (g.GSC_PERIOD_S, g.GSC_TIMEOUT_S, g.ISOBUS_BITRATE) == (0.1, 0.2, 250_000)


def test_dbc_describes_the_messages(db, gsc_msg, gmi_msg, claim_msg):
    assert gsc_msg.frame_id == GSC_ID and gmi_msg.frame_id == GMI_ID and claim_msg.frame_id == 0x18EEFF1C
    for msg in (gsc_msg, gmi_msg, claim_msg):
        assert msg.is_extended_frame and msg.protocol == "j1939" and msg.length == 8
    assert gsc_msg.frame_id == g.gsc_frame(GuidanceSystemCommand(0.0, 0), source=0x1C, destination=0x13).can_id
    assert gmi_msg.frame_id == g.gmi_frame(GuidanceMachineInfo(0.0), source=0x13, destination=0x1C).can_id


def test_acceptance_gsc_from_the_facts_decodes_the_same_in_the_dbc(gsc_msg):
    """A GSC written byte by byte from the issue's facts: raw 32128 - 4 * 50 = 50 km^-1
    left of straight (-50, positive right), intended to steer, unused bytes 0xFF."""
    raw = 32128 - 200
    frame = bytes((raw & 0xFF, raw >> 8, 0xFC | 1, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))
    ours = g.decode_gsc(frame)
    theirs = gsc_msg.decode(frame, decode_choices=False)
    assert ours == GuidanceSystemCommand(-50.0, CurvatureCommandStatus.INTENDED)
    assert theirs == {"CurvatureCommand": -50.0, "SteeringCommandStatus": 1}
    assert g.encode_gsc(ours) == frame
    assert g.curvature_1pm_from_wire(ours.curvature_km_right) == pytest.approx(0.05)  # rowpilot: + left


def test_published_vectors():
    # AgOpenGPS: "intended" byte 3 = 253, "not intended" = 252 (reserved bits ones).
    assert g.encode_gsc(GuidanceSystemCommand(0.0, CurvatureCommandStatus.INTENDED))[2] == 253
    assert g.encode_gsc(GuidanceSystemCommand(0.0, CurvatureCommandStatus.NOT_INTENDED))[2] == 252
    # AgIsoStack++'s tests: GMI from 0x44 to the global address is 0x0CACFF44; -43.4 km^-1
    # goes out as -43.5 (nearest 0.25).
    assert g.gmi_frame(GuidanceMachineInfo(10.0), source=0x44).can_id == 0x0CACFF44
    assert g.decode_gsc(g.encode_gsc(GuidanceSystemCommand(-43.4, 1))).curvature_km_right == -43.5
    # AgIsoStack++: GMI byte 3 = 0x55 sets all four two-bit fields to 1; byte 5 = 0x24 | 1 << 6.
    info = g.decode_gmi(bytes((0, 0, 0x55, 7 << 5, 0x24 | 1 << 6, 0xFF, 0xFF, 0xFF)))
    assert (info.lockout, info.readiness, info.steering_input_position, info.reset_request) == (
        MechanicalLockout.ACTIVE, TwoBit.ON, TwoBit.ON, ResetRequest.REQUIRED)
    assert (info.limit_status, info.exit_reason, info.remote_engage_switch) == (
        GuidanceLimitStatus.NOT_AVAILABLE, 36, TwoBit.ON)
    # AgOpenGPS' NAME (Address Claimed data 00 00 C0 0C 00 17 02 20): function 23 vehicle
    # navigation, device class 1, industry group 2 (agriculture), not self-configurable.
    name = IsoName.from_bytes(bytes.fromhex("0000C00C00170220"))
    assert (name.function, name.device_class, name.industry_group, name.self_configurable) == (23, 1, 2, False)
    assert name.to_bytes() == bytes.fromhex("0000C00C00170220")


def test_the_sign_convention():
    """ISO 11783-7 curvature is positive turning RIGHT; rowpilot's positive LEFT."""
    assert g.wire_curvature_km(0.05) == -50.0  # 20 m radius to the left
    assert g.curvature_1pm_from_wire(-50.0) == 0.05
    assert g.curvature_1pm_from_wire(g.wire_curvature_km(-0.123)) == pytest.approx(-0.123)


# -- GSC over the full range -------------------------------------------------------------------------


def test_gsc_every_curvature_agrees_with_cantools(gsc_msg):
    for raw in range(g.CURVATURE_RAW_MAX + 1):
        km = g.decode_curvature_raw(raw)
        cmd = GuidanceSystemCommand(km, CurvatureCommandStatus(raw % 4))
        ours = g.encode_gsc(cmd)
        assert ours[0] | ours[1] << 8 == raw
        theirs = gsc_msg.decode(ours, decode_choices=False)
        assert theirs["CurvatureCommand"] == km and theirs["SteeringCommandStatus"] == raw % 4
        if raw % 97 == 0:  # cantools' encoder is slow: every 97th value (all residues of 4)
            assert gsc_msg.encode({"CurvatureCommand": km, "SteeringCommandStatus": raw % 4}, padding=True) == ours
        assert g.decode_gsc(ours) == cmd


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=8, max_size=8))
def test_gsc_any_frame_we_accept_cantools_reads_the_same(gsc_msg, data):
    try:
        cmd = g.decode_gsc(data)
    except CanCodecError:
        assert 0xFB00 <= (data[0] | data[1] << 8) < 0xFE00
        return
    theirs = gsc_msg.decode(data, decode_choices=False)
    assert theirs["SteeringCommandStatus"] == cmd.status
    if cmd.curvature_km_right is not None:
        assert theirs["CurvatureCommand"] == cmd.curvature_km_right


@pytest.mark.parametrize("raw", [0xFB00, 0xFDFF])
def test_reserved_curvature_raw_is_an_error(raw):
    with pytest.raises(CanCodecError):
        g.decode_gsc(bytes((raw & 0xFF, raw >> 8, 0xFD, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF)))


@pytest.mark.parametrize("raw", [0xFE00, 0xFEFF, 0xFF00, 0xFFFF])
def test_error_and_not_available_curvature_decode_as_none(raw):
    frame = bytes((raw & 0xFF, raw >> 8, 0xFD, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))
    assert g.decode_gsc(frame).curvature_km_right is None
    assert g.decode_gmi(frame).estimated_curvature_km_right is None


@pytest.mark.parametrize("km", [-8032.25, 8032.0, float("nan"), float("inf")])
def test_curvature_outside_the_wire_is_refused_not_clamped(km):
    with pytest.raises(CanCodecError):
        g.encode_gsc(GuidanceSystemCommand(km, CurvatureCommandStatus.INTENDED))


@pytest.mark.parametrize("length", [0, 7, 9])
def test_wrong_length_is_an_error(length):
    with pytest.raises(CanCodecError):
        g.decode_gsc(bytes(length))
    with pytest.raises(CanCodecError):
        g.decode_gmi(bytes(length))


def test_not_available_curvature_is_sent_as_ffff():
    assert g.encode_gsc(GuidanceSystemCommand(None, CurvatureCommandStatus.NOT_AVAILABLE)) == b"\xff" * 8


# -- GMI over the full range ---------------------------------------------------------------------------


def gmi_signals(info: GuidanceMachineInfo) -> dict[str, float]:
    return {
        "EstimatedCurvature": info.estimated_curvature_km_right,
        "MechanicalSystemLockout": int(info.lockout),
        "SteeringSystemReadiness": int(info.readiness),
        "SteeringInputPosition": int(info.steering_input_position),
        "RequestResetCommandStatus": int(info.reset_request),
        "GuidanceLimitStatus": int(info.limit_status),
        "ExitReasonCode": int(info.exit_reason),
        "RemoteEngageSwitch": int(info.remote_engage_switch),
    }


def assert_gmi_both_ways(gmi_msg, info: GuidanceMachineInfo, encode_too: bool = True) -> None:
    ours = g.encode_gmi(info)
    assert gmi_msg.decode(ours, decode_choices=False) == gmi_signals(info)
    assert g.decode_gmi(ours) == info
    if encode_too:
        assert gmi_msg.encode(gmi_signals(info), padding=True) == ours


def test_gmi_every_curvature_agrees_with_cantools(gmi_msg):
    for raw in range(g.CURVATURE_RAW_MAX + 1):
        assert_gmi_both_ways(gmi_msg, GuidanceMachineInfo(g.decode_curvature_raw(raw)), encode_too=raw % 97 == 0)


def test_gmi_every_state_field_agrees_with_cantools(gmi_msg):
    for lockout in MechanicalLockout:
        for readiness in TwoBit:
            for position in TwoBit:
                for reset in ResetRequest:
                    assert_gmi_both_ways(gmi_msg, GuidanceMachineInfo(1.25, lockout, readiness, position, reset))
    for limit in GuidanceLimitStatus:
        for code in range(64):
            for switch in TwoBit:
                assert_gmi_both_ways(gmi_msg, GuidanceMachineInfo(-0.5, limit_status=limit, exit_reason=code,
                                                                  remote_engage_switch=switch),
                                     encode_too=code % 9 == 0)


def test_gmi_reserved_bits_are_ones():
    data = g.encode_gmi(GuidanceMachineInfo(0.0, *(0,) * 7))
    assert data[3] & 0x1F == 0x1F and data[5:] == b"\xff\xff\xff"


def test_exit_reason_names():
    assert g.exit_reason_name(3) == "operator_override"
    assert g.exit_reason_name(5) == "remote_command_timeout"
    assert g.exit_reason_name(40) == "exit_code_40"  # reserved / manufacturer-specific


# -- identifiers ----------------------------------------------------------------------------------------


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 7), st.integers(0, 1), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))
def test_identifiers_agree_with_cantools_j1939(priority, page, pf, ps, source):
    can_id = cantools.j1939.frame_id_pack(priority, 0, page, pf, ps, source)
    ident = g.decode_id(can_id)
    assert g.encode_id(ident) == can_id
    assert (ident.priority, ident.source) == (priority, source)
    packed = cantools.j1939.pgn_pack(0, page, pf, ps if pf >= 240 else 0)
    assert ident.pgn == packed
    assert ident.destination == (ps if pf < 240 else g.GLOBAL_ADDRESS)


def test_identifier_refusals():
    with pytest.raises(CanCodecError):
        J1939Id(3, 0xAD13, 0x1C)  # a PDU1 PGN with PS set
    with pytest.raises(CanCodecError):
        J1939Id(6, 0xFECA, 0x1C, destination=0x13)  # PDU2 has no destination
    with pytest.raises(CanCodecError):
        g.decode_id(1 << 29)


# -- NAME and address claim ----------------------------------------------------------------------------------

names = st.builds(IsoName, st.integers(0, 2**21 - 1), st.integers(0, 2047), st.integers(0, 7), st.integers(0, 31),
                  st.integers(0, 255), st.integers(0, 127), st.integers(0, 15), st.integers(0, 7), st.booleans())


@settings(max_examples=300, deadline=None)
@given(names)
def test_name_agrees_with_cantools(claim_msg, name):
    data = g.address_claimed_frame(name, 0x1C).data
    signals = claim_msg.decode(data)
    assert signals == {
        "IdentityNumber": name.identity_number, "ManufacturerCode": name.manufacturer_code,
        "EcuInstance": name.ecu_instance, "FunctionInstance": name.function_instance, "Function": name.function,
        "DeviceClass": name.device_class, "DeviceClassInstance": name.device_class_instance,
        "IndustryGroup": name.industry_group, "SelfConfigurableAddress": int(name.self_configurable)}
    assert claim_msg.encode(signals) == data
    assert IsoName.from_bytes(data) == name and IsoName.from_value(name.value) == name


def test_name_refusals():
    with pytest.raises(CanCodecError):
        IsoName(identity_number=2**21)
    with pytest.raises(CanCodecError):
        IsoName.from_value(1 << 48)  # the reserved bit


def test_claim_and_request_frames():
    name = IsoName(identity_number=77)
    claim = g.address_claimed_frame(name, 0x1C)
    assert claim.can_id == 0x18EEFF1C and claim.data == name.to_bytes()
    assert g.cannot_claim_frame(name).can_id == 0x18EEFFFE
    request = g.request_frame(g.PGN_ADDRESS_CLAIMED)
    assert request.can_id == 0x18EAFFFE and request.data == bytes((0x00, 0xEE, 0x00))
    assert g.decode_request(request.data) == g.PGN_ADDRESS_CLAIMED


OURS = IsoName(identity_number=500)
LOWER = IsoName(identity_number=100)  # wins against OURS
HIGHER = IsoName(identity_number=900)


def claimed(preferred: int = 0x1C, name: IsoName = OURS) -> AddressClaimer:
    claimer = AddressClaimer(name, preferred)
    assert claimer.start(0.0) == [g.request_frame(g.PGN_ADDRESS_CLAIMED)]
    assert claimer.poll(0.2) == [] and claimer.state is ClaimState.REQUESTED
    assert claimer.poll(0.25) == [g.address_claimed_frame(name, preferred)]
    assert not claimer.can_send
    claimer.poll(0.49)
    assert not claimer.can_send
    claimer.poll(0.5)
    assert claimer.can_send and claimer.source == preferred
    return claimer


def test_claims_the_preferred_address_after_the_contention_time():
    claimed()


def test_answers_a_request_for_address_claimed():
    claimer = claimed()
    request = g.request_frame(g.PGN_ADDRESS_CLAIMED)
    assert claimer.on_frame(request.can_id, request.data, 1.0) == [g.address_claimed_frame(OURS, 0x1C)]
    other = g.request_frame(0xFECA)
    assert claimer.on_frame(other.can_id, other.data, 1.0) == []


def test_defends_against_a_higher_name():
    claimer = claimed()
    theirs = g.address_claimed_frame(HIGHER, 0x1C)
    assert claimer.on_frame(theirs.can_id, theirs.data, 1.0) == [g.address_claimed_frame(OURS, 0x1C)]
    assert claimer.can_send


def test_loses_to_a_lower_name_and_stops_sending():
    claimer = claimed()
    theirs = g.address_claimed_frame(LOWER, 0x1C)
    assert claimer.on_frame(theirs.can_id, theirs.data, 1.0) == [g.cannot_claim_frame(OURS)]
    assert claimer.state is ClaimState.LOST and not claimer.can_send and claimer.source == g.NULL_ADDRESS
    assert claimer.lost_to == LOWER.value
    request = g.request_frame(g.PGN_ADDRESS_CLAIMED)
    assert claimer.on_frame(request.can_id, request.data, 2.0) == [g.cannot_claim_frame(OURS)]


def test_a_self_configurable_name_moves_instead():
    name = IsoName(identity_number=500, self_configurable=True)
    claimer = claimed(name=name)
    theirs = g.address_claimed_frame(LOWER, 0x1C)
    assert claimer.on_frame(theirs.can_id, theirs.data, 1.0) == [g.address_claimed_frame(name, 128)]
    claimer.poll(1.25)
    assert claimer.can_send and claimer.source == 128


def test_a_held_address_seen_before_claiming_is_not_taken():
    claimer = AddressClaimer(OURS, 0x1C)
    claimer.start(0.0)
    theirs = g.address_claimed_frame(LOWER, 0x1C)
    assert claimer.on_frame(theirs.can_id, theirs.data, 0.1) == []
    assert claimer.poll(0.25) == [g.cannot_claim_frame(OURS)]
    assert claimer.state is ClaimState.LOST


def test_our_own_claim_echoed_changes_nothing():
    claimer = claimed()
    echo = g.address_claimed_frame(OURS, 0x1C)
    assert claimer.on_frame(echo.can_id, echo.data, 1.0) == [] and claimer.can_send


def test_restart_forgets_everything():
    claimer = claimed()
    theirs = g.address_claimed_frame(LOWER, 0x1C)
    claimer.on_frame(theirs.can_id, theirs.data, 1.0)
    claimer.start(5.0)
    assert claimer.state is ClaimState.REQUESTED and claimer.others == {}
