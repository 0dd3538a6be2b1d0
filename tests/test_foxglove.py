"""Foxglove channels of a recording (services/recorder/foxglove.py): every message
validated against Foxglove's published JSON schemas (vendored from
@foxglove/schemas, services/recorder/foxglove_schemas/), the covariance from GST,
the plan on the map, the frame transform in local metres; and a real
``rowpilot record`` writing them beside the raw channels, which replay and report
still read alone."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import jsonschema
import pytest
from mcap.reader import make_reader

from conftest import REPO
from rowpilot.protocol import messages as m
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.recorder import foxglove
from rowpilot.services.recorder.mcapio import RecordingReader, RecordingWriter
from support.examples import EXAMPLES
from support.web_vehicle import FakeVehicle

KEYS = KeySpace("v1")
T = 1_765_000_000.25


@pytest.fixture(scope="module")
def validators():
    out = {}
    for name in foxglove.SCHEMA_FILES:
        doc = json.loads(foxglove.schema(name))
        assert doc["title"] == name
        cls = jsonschema.validators.validator_for(doc, default=jsonschema.Draft202012Validator)
        cls.check_schema(doc)
        out[name] = cls(doc)
    return out


def _validate(validators, d: foxglove.Derived) -> dict:
    doc = json.loads(d.payload)
    validators[d.schema].validate(doc)
    return doc


def _fix(**kw) -> m.GnssFix:
    base = dict(stamp=T, lat_deg=39.9001, lon_deg=116.3002, alt_m=52.0, quality=4, sats=17, east_m=17.1,
                north_m=11.1, up_m=0.1, speed_mps=1.0, course_deg=90.0, sigma_east_m=0.01, sigma_north_m=0.02,
                sigma_up_m=0.03)
    base.update(kw)
    return m.GnssFix(**base)


def test_every_example_derives_valid_foxglove_messages(validators):
    fox = foxglove.FoxgloveChannels()
    plan = m.NavPlan(stamp=T, mission_id="p", origin_lat_deg=39.9, origin_lon_deg=116.3,
                     segments=EXAMPLES[Signal.NAV_PLAN].segments)
    derived = []
    for sig, msg in EXAMPLES.items():
        if isinstance(msg, m.EngageRequest):
            continue
        derived += fox.derive(KEYS.key(sig), m.encode(msg))
    derived += fox.derive(KEYS.key(Signal.NAV_PLAN), m.encode(plan))
    assert {d.schema for d in derived} == {foxglove.LOCATION_FIX, foxglove.FRAME_TRANSFORM, foxglove.GEOJSON}
    assert {d.topic for d in derived} == {"foxglove/v1/fix", "foxglove/v1/tf", "foxglove/v1/plan"}
    for d in derived:
        _validate(validators, d)
    assert fox.written == len(derived)


def test_location_fix_carries_the_gst_covariance(validators):
    fox = foxglove.FoxgloveChannels()
    [fix, tf] = fox.derive(KEYS.key(Signal.GNSS_FIX), m.encode(_fix()))
    doc = _validate(validators, fix)
    assert doc["timestamp"] == {"sec": 1_765_000_000, "nsec": 250_000_000}
    assert (doc["latitude"], doc["longitude"], doc["altitude"]) == (39.9001, 116.3002, 52.0)
    assert doc["position_covariance_type"] == foxglove.COVARIANCE_DIAGONAL_KNOWN
    assert doc["position_covariance"] == pytest.approx([1e-4, 0, 0, 0, 4e-4, 0, 0, 0, 9e-4])
    assert doc["velocity"] == pytest.approx({"x": 1.0, "y": 0.0, "z": 0.0}, abs=1e-12)
    assert "heading" not in doc  # no heading seen yet
    assert doc["frame_id"] == "v1/gnss"


@pytest.mark.parametrize("orientation, ee, nn", [(0.0, 0.02 ** 2, 0.05 ** 2), (90.0, 0.05 ** 2, 0.02 ** 2)])
def test_the_error_ellipse_gives_the_full_covariance(orientation, ee, nn):
    cov, kind = foxglove.covariance(_fix(sigma_major_m=0.05, sigma_minor_m=0.02,
                                         sigma_orientation_deg=orientation))
    assert kind == foxglove.COVARIANCE_KNOWN
    assert cov[0] == pytest.approx(ee) and cov[4] == pytest.approx(nn) and cov[8] == pytest.approx(0.03 ** 2)
    assert cov[1] == cov[3] == pytest.approx(0.0, abs=1e-15)


def test_a_tilted_ellipse_is_symmetric_positive_and_keeps_its_axes():
    cov, _ = foxglove.covariance(_fix(sigma_major_m=0.05, sigma_minor_m=0.02, sigma_orientation_deg=30.0))
    ee, en, nn = cov[0], cov[1], cov[4]
    assert cov[1] == cov[3]
    # Eigenvalues are the axes' variances; the major one points 30 deg east of north.
    tr, det = ee + nn, ee * nn - en * en
    lam = (tr + math.sqrt(tr * tr - 4 * det)) / 2
    assert lam == pytest.approx(0.05 ** 2) and det / lam == pytest.approx(0.02 ** 2)
    vx, vy = en, lam - ee  # eigenvector (east, north)
    assert math.degrees(math.atan2(vx, vy)) % 180.0 == pytest.approx(30.0)


def test_without_gst_the_covariance_is_unknown():
    cov, kind = foxglove.covariance(_fix(sigma_east_m=None, sigma_north_m=None, sigma_up_m=None))
    assert kind == foxglove.COVARIANCE_UNKNOWN and cov == [0.0] * 9


def test_frame_transform_is_in_local_metres_rotated_by_the_heading(validators):
    fox = foxglove.FoxgloveChannels()
    fox.derive(KEYS.key(Signal.GNSS_HEADING), m.encode(m.GnssHeading(stamp=T - 0.05, heading_deg=90.0, quality=4)))
    fix, tf = fox.derive(KEYS.key(Signal.GNSS_FIX), m.encode(_fix()))
    doc = _validate(validators, tf)
    assert doc["parent_frame_id"] == "v1/local" and doc["child_frame_id"] == "v1/gnss"
    assert doc["translation"] == {"x": 17.1, "y": 11.1, "z": 0.1}
    # Heading 90 (east) = yaw 0 about up.
    assert doc["rotation"] == pytest.approx({"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}, abs=1e-12)
    assert _validate(validators, fix)["heading"] == pytest.approx(math.pi / 2)
    # Heading 0 (north) = yaw +90 deg.
    fox.derive(KEYS.key(Signal.GNSS_HEADING), m.encode(m.GnssHeading(stamp=T, heading_deg=0.0, quality=4)))
    _, tf = fox.derive(KEYS.key(Signal.GNSS_FIX), m.encode(_fix()))
    rot = json.loads(tf.payload)["rotation"]
    assert (rot["z"], rot["w"]) == pytest.approx((math.sin(math.pi / 4), math.cos(math.pi / 4)))


def test_the_dual_antenna_heading_wins_while_fresh_then_the_compass():
    fox = foxglove.FoxgloveChannels()
    fox.derive(KEYS.key(Signal.GNSS_HEADING), m.encode(m.GnssHeading(stamp=T, heading_deg=10.0, quality=4)))
    fox.derive(KEYS.key(Signal.COMPASS_ATTITUDE), m.encode(m.CompassAttitude(stamp=T + 0.1, heading_deg=20.0)))
    [fix, _] = fox.derive(KEYS.key(Signal.GNSS_FIX), m.encode(_fix(stamp=T + 0.1)))
    assert json.loads(fix.payload)["heading"] == pytest.approx(math.radians(10.0))
    fox.derive(KEYS.key(Signal.COMPASS_ATTITUDE), m.encode(m.CompassAttitude(stamp=T + 2.0, heading_deg=30.0)))
    [fix, _] = fox.derive(KEYS.key(Signal.GNSS_FIX), m.encode(_fix(stamp=T + 2.0)))
    assert json.loads(fix.payload)["heading"] == pytest.approx(math.radians(30.0))
    # A heading older than a second is not used at all.
    [fix, _] = fox.derive(KEYS.key(Signal.GNSS_FIX), m.encode(_fix(stamp=T + 5.0)))
    assert "heading" not in json.loads(fix.payload)


def test_the_plan_is_geojson_on_the_map_and_written_when_it_changes(validators):
    fox = foxglove.FoxgloveChannels()
    segs = [m.PlanSegment(kind="row", row=0, points=[(0.0, 0.0), (0.0, 50.0)]),
            m.PlanSegment(kind="turn", points=[(0.0, 50.0), (2.5, 53.0), (5.0, 50.0)])]
    plan = m.NavPlan(stamp=T, mission_id="field", origin_lat_deg=39.9, origin_lon_deg=116.3, segments=segs)
    [d] = fox.derive(KEYS.key(Signal.NAV_PLAN), m.encode(plan))
    doc = _validate(validators, d)
    geo = json.loads(doc["geojson"])
    assert geo["type"] == "FeatureCollection" and len(geo["features"]) == 2
    row = geo["features"][0]
    assert row["geometry"]["type"] == "LineString" and row["properties"]["kind"] == "row"
    frame = LocalFrame(39.9, 116.3, 0.0)
    lon, lat = row["geometry"]["coordinates"][1]
    e, n, _ = frame.to_enu(lat, lon, 0.0)
    assert (e, n) == pytest.approx((0.0, 50.0), abs=1e-3)
    # The same plan again (nav/plan repeats every 5 s): nothing; a changed one: written.
    assert fox.derive(KEYS.key(Signal.NAV_PLAN), m.encode(m.NavPlan(
        stamp=T + 5, mission_id="field", origin_lat_deg=39.9, origin_lon_deg=116.3, segments=segs))) == []
    assert len(fox.derive(KEYS.key(Signal.NAV_PLAN), m.encode(m.NavPlan(
        stamp=T + 10, mission_id="field", origin_lat_deg=39.9, origin_lon_deg=116.3, segments=segs[:1])))) == 1
    # Without an origin the plan cannot be placed on a map.
    assert fox.derive(KEYS.key(Signal.NAV_PLAN),
                      m.encode(m.NavPlan(stamp=T, mission_id="x", segments=segs))) == []


@pytest.mark.parametrize("stamp, sec, nsec", [(T, 1_765_000_000, 250_000_000), (0.0, 0, 0), (-1.0, 0, 0),
                                              (1.9999999999, 2, 0), (12.000000001, 12, 1)])
def test_timestamps_split_into_sec_and_nsec(stamp, sec, nsec):
    assert foxglove.timestamp(stamp) == {"sec": sec, "nsec": nsec}


def test_what_rowpilot_cannot_read_derives_nothing():
    fox = foxglove.FoxgloveChannels()
    assert fox.derive(KEYS.key(Signal.GNSS_FIX), b'{"lat_deg": 999}') == []
    assert fox.derive("not/a/rowpilot/key/x", b"{}") == []
    assert fox.derive(KEYS.key(Signal.NAV_STATE), m.encode(EXAMPLES[Signal.NAV_STATE])) == []


def test_the_reader_skips_derived_channels_unless_asked(tmp_path):
    path = tmp_path / "r.mcap"
    with RecordingWriter(path, vehicle="v1", keyexpr="rowpilot/v1/**", start_time_s=T) as w:
        w.add(KEYS.key(Signal.GNSS_FIX), m.encode(_fix()), received_s=T, hlc_s=T)
        w.add_derived("foxglove/v1/fix", foxglove.LOCATION_FIX, foxglove.schema(foxglove.LOCATION_FIX), b"{}",
                      log_time_s=T, received_s=T)
    assert [r.key for r in RecordingReader(path)] == [KEYS.key(Signal.GNSS_FIX)]
    assert [r.key for r in RecordingReader(path, derived=True)] == [KEYS.key(Signal.GNSS_FIX), "foxglove/v1/fix"]


@pytest.mark.integration
def test_rowpilot_record_writes_foxglove_channels_that_validate(router_endpoint, tmp_path, validators):
    vehicle = FakeVehicle(router_endpoint).start()
    out = tmp_path / "day.mcap"
    try:
        proc = subprocess.Popen([sys.executable, "-m", "rowpilot", "record", "--vehicle", "v1", "--connect",
                                 router_endpoint, "--out", str(out), "--log-level", "WARNING"], cwd=REPO,
                                stderr=subprocess.PIPE, text=True)
        # Long enough for a nav/plan repeat (every 5 s) after the recorder subscribed.
        time.sleep(6.5)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        vehicle.stop()
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        for name, schema in (("fix", foxglove.LOCATION_FIX), ("tf", foxglove.FRAME_TRANSFORM),
                             ("plan", foxglove.GEOJSON)):
            ch = channels[f"foxglove/v1/{name}"]
            sc = summary.schemas[ch.schema_id]
            assert (sc.name, sc.encoding, ch.message_encoding) == (schema, "jsonschema", "json")
            assert json.loads(sc.data) == json.loads(foxglove.schema(schema))
        assert "rowpilot/v1/gnss/fix" in channels  # the raw channels stay
        counts = {"fix": 0, "tf": 0, "plan": 0}
        for sc, ch, msg in reader.iter_messages(topics=[t for t in channels if t.startswith("foxglove/")]):
            validators[sc.name].validate(json.loads(msg.data))
            counts[ch.topic.rsplit("/", 1)[1]] += 1
    raw_fixes = sum(1 for r in RecordingReader(out) if r.key == "rowpilot/v1/gnss/fix")
    assert counts["fix"] == counts["tf"] == raw_fixes > 30
    assert counts["plan"] == 1  # the plan did not change: written once
    assert not any(r.key.startswith("foxglove/") for r in RecordingReader(out))
    # --no-foxglove: the raw channels only.
    out2 = tmp_path / "raw.mcap"
    vehicle = FakeVehicle(router_endpoint).start()
    try:
        proc = subprocess.Popen([sys.executable, "-m", "rowpilot", "record", "--vehicle", "v1", "--connect",
                                 router_endpoint, "--out", str(out2), "--no-foxglove", "--log-level", "WARNING"],
                                cwd=REPO)
        deadline = time.monotonic() + 20
        while not (out2.exists() and out2.stat().st_size > 2000) and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        vehicle.stop()
    with open(out2, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert topics and not any(t.startswith("foxglove/") for t in topics)
