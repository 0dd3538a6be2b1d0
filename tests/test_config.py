import math
import re
from pathlib import Path

import msgspec
import msgspec.inspect
import msgspec.structs
import pytest

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime.config import (CompassProtocol, VehicleConfig, ZenohMode, default_vehicle_config,
                                              load_vehicle_config, replace_section, vehicle_config_from_dict)
from rowpilot.services.runtime.errors import ConfigError

VEHICLES = sorted((Path(__file__).resolve().parents[1] / "deploy" / "vehicles").glob("*.toml"))


def test_shipped_vehicle_configs_exist():
    kinds = {load_vehicle_config(p).kind for p in VEHICLES}
    assert kinds == {VehicleKind.WHEELED, VehicleKind.TRACKED}


@pytest.mark.parametrize("path", VEHICLES, ids=lambda p: p.name)
def test_shipped_vehicle_config_loads(path):
    cfg = load_vehicle_config(path)
    assert isinstance(cfg, VehicleConfig)
    assert cfg.zenoh.mode is ZenohMode.CLIENT
    # Services on the IPC talk to the local router only.
    assert all(e.startswith("tcp/127.0.0.1:") for e in cfg.zenoh.connect)


def test_values_are_read():
    cfg = vehicle_config_from_dict({
        "vehicle": {"id": "t1", "kind": "wheeled"},
        "wheeled": {"wheelbase_m": 3, "kingpin_track_m": 1.7},
        "compass": {"protocol": "nmea"},
        "zenoh": {"connect": ["tcp/127.0.0.1:9000"], "mode": "peer"},
        "launch": {"services": ["gnss", "navigator"]},
    })
    assert cfg.kind is VehicleKind.WHEELED
    assert cfg.wheeled.wheelbase_m == 3.0 and isinstance(cfg.wheeled.wheelbase_m, float)
    assert cfg.compass.protocol is CompassProtocol.NMEA
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:9000",) and cfg.zenoh.mode is ZenohMode.PEER
    assert cfg.launch.services == ("gnss", "navigator")
    assert math.isnan(cfg.gnss.origin_lat_deg)


@pytest.mark.parametrize("doc,needle", [
    ({}, "[vehicle]"),
    ({"vehicle": {"id": "t1"}}, "vehicle.kind"),
    ({"vehicle": {"id": "t1", "kind": "boat"}}, "vehicle.kind"),
    ({"vehicle": {"id": "t/1", "kind": "tracked"}}, "vehicle.id"),
    ({"vehicle": {"id": "t1", "kind": "tracked", "colour": "red"}}, "colour"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "gnss": {"baud": "fast"}}, "gnss.baud"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "gnss": {"baud": True}}, "gnss.baud"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "gnss": {"bauds": 9600}}, "gnss.bauds"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "gnss": 5}, "gnss"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "wheeled": {"max_wheel_angle_deg": 55}}, "wheeled.max_wheel_angle_deg"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "supervisor": {"grant_ttl_s": 0.5}}, "supervisor.grant_ttl_s"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "zenoh": {"connect": "tcp/127.0.0.1:1"}}, "zenoh.connect"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "zenoh": {"mode": "broker"}}, "zenoh.mode"),
    ({"vehicle": {"id": "t1", "kind": "tracked"}, "mystery": {}}, "mystery"),
])
def test_bad_config_names_the_key(doc, needle):
    with pytest.raises(ConfigError) as info:
        vehicle_config_from_dict(doc, source="v.toml")
    assert needle in str(info.value)
    assert str(info.value).startswith("v.toml")


def test_bad_toml_file(tmp_path):
    p = tmp_path / "v.toml"
    p.write_text("[vehicle\nid=1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_vehicle_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_vehicle_config(tmp_path / "missing.toml")


def test_default_config_validates_vehicle():
    assert default_vehicle_config("t1").id == "t1"
    with pytest.raises(ConfigError):
        default_vehicle_config("t*")


def test_configs_are_frozen():
    cfg = default_vehicle_config("t1")
    with pytest.raises(AttributeError):
        cfg.gnss.baud = 1  # type: ignore[misc]


# -- one declaration: ranges, nan/inf, cross-field rules, overrides ----------------------------------------

TRACKED_DOC = {"vehicle": {"id": "t1", "kind": "tracked"}}

# Every safety key with a value just above its finite upper bound.
SAFETY_KEYS = {
    "supervisor.torque_threshold_mv": 5001.0,
    "supervisor.engage_torque_max_mv": 5001.0,
    "supervisor.status_timeout_s": 5.1,
    "supervisor.stale_periods": 21.0,
    "supervisor.rtk_float_grace_s": 10.5,
    "supervisor.safe_distance_m": 5.5,
    "supervisor.headland_safe_distance_m": 5.5,
    "supervisor.min_speed_mps": 15.5,
    "supervisor.max_speed_mps": 15.5,
    "supervisor.grant_ttl_s": 0.25,
    "supervisor.mode_rate_hz": 1001.0,
    "supervisor.ecu_settle_s": 2.5,
    "supervisor.low_speed_grace_s": 61.0,
    "steering.request_timeout_s": 5.5,
    "steering.heading_timeout_s": 5.5,
    "steering.monitor_error_deg": 21.0,
    "steering.monitor_stuck_motion_deg": 5.5,
    "steering.monitor_stuck_window_s": 10.5,
    "steering.monitor_ramp_margin_s": 10.5,
    "steering.monitor_runaway_away_deg": 21.0,
    "steering.monitor_runaway_window_s": 5.5,
    "steering.monitor_reversal_s": 2.5,
    "steering.monitor_tracking_lag_s": 2.5,
    "navigator.max_fix_age_s": 5.5,
    "can.command_timeout_s": 0.25,
    "can.rate_hz": 201.0,
    "serial_steering.command_timeout_s": 0.25,
    "serial_steering.rate_hz": 201.0,
    "gnss.rate_hz": 101.0,
    "compass.rate_hz": 101.0,
    "wheeled.max_wheel_angle_deg": 41.0,
}


def _write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "v.toml"
    p.write_text('[vehicle]\nid = "t1"\nkind = "wheeled"\n\n' + body, encoding="utf-8")
    return p


@pytest.mark.parametrize("literal", ["inf", "+inf", "-inf", "nan", "above"])
@pytest.mark.parametrize("dotted", sorted(SAFETY_KEYS))
def test_no_safety_key_can_be_switched_off(tmp_path, dotted, literal):
    section, key = dotted.split(".")
    value = repr(SAFETY_KEYS[dotted]) if literal == "above" else literal
    path = _write(tmp_path, f"[{section}]\n{key} = {value}\n")
    with pytest.raises(ConfigError) as info:
        load_vehicle_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {dotted} = "), message
    assert "\n" not in message


def _float_keys() -> list[tuple[str, bool]]:
    """(dotted key, nan allowed) of every float in every section."""
    keys = []
    for section in msgspec.structs.fields(VehicleConfig):
        if not isinstance(section.type, type) or not issubclass(section.type, msgspec.Struct):
            continue
        for f in msgspec.inspect.type_info(section.type).fields:
            info, extra = f.type, {}
            while isinstance(info, msgspec.inspect.Metadata):
                extra |= info.extra or {}
                info = info.type
            if isinstance(info, msgspec.inspect.FloatType):
                keys.append((f"{section.name}.{f.name}", "nan" in extra))
    return keys


def test_every_float_has_finite_bounds_unless_nan_means_something():
    for section in msgspec.structs.fields(VehicleConfig):
        if not isinstance(section.type, type) or not issubclass(section.type, msgspec.Struct):
            continue
        for f in msgspec.inspect.type_info(section.type).fields:
            info, extra = f.type, {}
            while isinstance(info, msgspec.inspect.Metadata):
                extra |= info.extra or {}
                info = info.type
            if isinstance(info, msgspec.inspect.FloatType) and "nan" not in extra:
                low = info.ge if info.ge is not None else info.gt
                high = info.le if info.le is not None else info.lt
                assert low is not None and high is not None, f"{section.name}.{f.name} needs finite bounds"
                assert math.isfinite(low) and math.isfinite(high), f"{section.name}.{f.name}"
    assert ("gnss.origin_lat_deg", True) in _float_keys()


@pytest.mark.parametrize("dotted,nan_allowed", _float_keys())
def test_every_float_refuses_inf_and_nan(dotted, nan_allowed):
    section, key = dotted.split(".")
    for bad in (math.inf, -math.inf, math.nan):
        doc = {**TRACKED_DOC, section: {key: bad}}
        if nan_allowed and math.isnan(bad):
            assert math.isnan(getattr(getattr(vehicle_config_from_dict(doc, source="v.toml"), section), key))
            continue
        with pytest.raises(ConfigError, match=rf"^v\.toml: {re.escape(dotted)} = "):
            vehicle_config_from_dict(doc, source="v.toml")


def test_gnss_origin_nan_means_the_first_fix_but_a_bad_latitude_is_refused():
    cfg = vehicle_config_from_dict({**TRACKED_DOC, "gnss": {"origin_lat_deg": 30.5, "origin_lon_deg": 114.0}})
    assert (cfg.gnss.origin_lat_deg, cfg.gnss.origin_lon_deg) == (30.5, 114.0)
    with pytest.raises(ConfigError, match=r"^v\.toml: gnss\.origin_lat_deg = 91"):
        vehicle_config_from_dict({**TRACKED_DOC, "gnss": {"origin_lat_deg": 91.0}}, source="v.toml")
    with pytest.raises(ConfigError, match=r"^v\.toml: gnss\.origin_lon_deg = -181"):
        vehicle_config_from_dict({**TRACKED_DOC, "gnss": {"origin_lon_deg": -181}}, source="v.toml")


@pytest.mark.parametrize("section,needle", [
    ({"min_speed_mps": 2.0, "max_speed_mps": 1.0}, "supervisor.min_speed_mps = 2.0 must be below"),
    ({"min_speed_mps": 1.0, "max_speed_mps": 1.0}, "supervisor.min_speed_mps = 1.0 must be below"),
    ({"engage_torque_max_mv": 900.0}, "supervisor.engage_torque_max_mv = 900.0 must be at most"),
])
def test_cross_field_rules_name_the_file(tmp_path, section, needle):
    body = "[supervisor]\n" + "".join(f"{k} = {v}\n" for k, v in section.items())
    path = _write(tmp_path, body)
    with pytest.raises(ConfigError) as info:
        load_vehicle_config(path)
    assert str(info.value).startswith(f"{path}: {needle}")


@pytest.mark.parametrize("doc,message", [
    ({"gnss": {"baud": "fast"}}, "v.toml: gnss.baud = 'fast' (a string) must be an integer above 0 (a baud rate)"),
    ({"supervisor": {"stale_periods": math.inf}}, "v.toml: supervisor.stale_periods = inf must be a number"
                                                  " in [1, 20] periods"),
    ({"supervisor": {"grant_ttl_s": 0.5}}, "v.toml: supervisor.grant_ttl_s = 0.5 must be a number in (0, 0.2] s"
                                           " (the bridge's 200 ms rule)"),
    ({"zenoh": {"lease_ms": 50}}, "v.toml: zenoh.lease_ms = 50 must be 0 (Zenoh default) or at least 100 ms"),
    ({"supervisor": {"required_services": ["gnss", "bad name"]}},
     "v.toml: supervisor.required_services[1] = 'bad name' must be a service name (no spaces or * $ / ? #)"),
    ({"compass": {"protocol": "ascii"}}, "v.toml: compass.protocol = 'ascii' must be one of 'tcm', 'nmea'"),
    ({"gnss": {"bauds": 1, "port2": "x"}}, "v.toml: unknown key(s) gnss.bauds, gnss.port2 (known: base_station, baud,"),
    ({"mystery": {}}, "v.toml: unknown key(s) mystery (known: antenna, can,"),
])
def test_error_messages_are_one_clear_line(doc, message):
    with pytest.raises(ConfigError) as info:
        vehicle_config_from_dict({**TRACKED_DOC, **doc}, source="v.toml")
    assert str(info.value).startswith(message), str(info.value)


def test_a_good_file_loads(tmp_path):
    path = _write(tmp_path, "\n".join([
        "[gnss]", "rate_hz = 5", "origin_lat_deg = nan", "origin_lon_deg = nan",
        "[supervisor]", "stale_periods = 20", "rtk_float_grace_s = 0", "safe_distance_m = 5",
        "headland_safe_distance_m = 1.5", "min_speed_mps = 0", "max_speed_mps = 15", "ecu_settle_s = 2",
        'required_services = ["gnss", "bridge-can"]',
        "[steering]", "request_timeout_s = 0.05", "heading_timeout_s = 5",
    ]) + "\n")
    cfg = load_vehicle_config(path)
    assert cfg.supervisor.stale_periods == 20.0 and isinstance(cfg.supervisor.stale_periods, float)
    assert cfg.supervisor.rtk_float_grace_s == 0.0 and cfg.supervisor.max_speed_mps == 15.0
    assert cfg.supervisor.required_services == ("gnss", "bridge-can")
    assert cfg.gnss.rate_hz == 5.0 and math.isnan(cfg.gnss.origin_lat_deg)


@pytest.mark.parametrize("kind", list(VehicleKind))
def test_the_defaults_satisfy_their_own_declaration(kind):
    cfg = default_vehicle_config("t1", kind)
    assert replace_section(cfg) == cfg  # re-checked against every range and rule


def test_overrides_are_checked_like_the_file():
    cfg = default_vehicle_config("t1", VehicleKind.WHEELED)
    gnss = replace_section(cfg.gnss, port="/dev/ttyACM0", baud=9600)
    assert (gnss.port, gnss.baud) == ("/dev/ttyACM0", 9600)
    assert replace_section(cfg, gnss=gnss).gnss == gnss
    with pytest.raises(ConfigError, match=r"^override: gnss\.baud = 0 must be"):
        replace_section(cfg.gnss, baud=0)
    with pytest.raises(ConfigError, match=r"^--bitrate: can\.bitrate = 5 must be"):
        replace_section(cfg.can, bitrate=5, source="--bitrate")
    with pytest.raises(ConfigError, match=r"^override: supervisor\.min_speed_mps = 5\.0 must be below"):
        replace_section(cfg.supervisor, min_speed_mps=5.0)
    with pytest.raises(ConfigError, match="gnss.bogus"):
        replace_section(cfg.gnss, bogus=1)
    with pytest.raises(ConfigError, match=r"^override: zenoh\.lease_ms = 3 must be"):
        replace_section(cfg, zenoh={"lease_ms": 3})
