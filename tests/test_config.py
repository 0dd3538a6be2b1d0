import math
from pathlib import Path

import pytest

from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime.config import (CompassProtocol, VehicleConfig, ZenohMode, default_vehicle_config,
                                     load_vehicle_config, vehicle_config_from_dict)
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
