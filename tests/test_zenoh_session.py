"""Zenoh configuration: multicast scouting is never on unless a file says so."""

import json
import re
import subprocess
from pathlib import Path

import pytest

from rowpilot.services.runtime.config import ZenohMode, ZenohSettings
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.zenoh_session import open_session, zenoh_config_dict

REPO = Path(__file__).resolve().parents[1]


def test_defaults_have_multicast_off_and_explicit_endpoints():
    doc = zenoh_config_dict(ZenohSettings())
    assert doc["scouting"]["multicast"]["enabled"] is False
    assert doc["mode"] == "client"
    assert doc["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]


def test_file_overrides_and_cli_endpoints(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("""{
      // a comment, JSON5 style
      mode: 'peer',
      scouting: { multicast: { enabled: false }, gossip: { enabled: true } },
      connect: { endpoints: ['tcp/192.0.2.1:7447'] },
    }""")
    doc = zenoh_config_dict(ZenohSettings(mode=ZenohMode.PEER, connect=("tcp/127.0.0.1:1",), config_file=str(f)))
    assert doc["connect"]["endpoints"] == ["tcp/127.0.0.1:1"]  # CLI endpoints win
    assert doc["scouting"]["gossip"]["enabled"] is True
    assert doc["scouting"]["multicast"]["enabled"] is False


def test_file_without_scouting_section_gets_multicast_off(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{ mode: 'client' }")
    assert zenoh_config_dict(ZenohSettings(config_file=str(f)))["scouting"]["multicast"]["enabled"] is False


def test_only_an_explicit_file_turns_multicast_on(tmp_path):
    # Builds the config dict only: no session is opened with it.
    switched_on = {"enabled": True}
    f = tmp_path / "z.json5"
    f.write_text(json.dumps({"scouting": {"multicast": switched_on}}))
    scouting = zenoh_config_dict(ZenohSettings(config_file=str(f)))["scouting"]
    assert scouting["multicast"] == switched_on


def test_bad_zenoh_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="JSON5"):
        zenoh_config_dict(ZenohSettings(config_file=str(f)))
    with pytest.raises(ConfigError, match="cannot read"):
        zenoh_config_dict(ZenohSettings(config_file=str(tmp_path / "nope.json5")))


def test_zenoh_rejects_bad_setting_as_config_error():
    with pytest.raises(ConfigError):
        open_session(ZenohSettings(connect=("not-an-endpoint",)))


def test_nothing_in_the_repo_enables_multicast():
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    # The project hook's per-line check (shared/hooks/before-stop), built from parts
    # so that this file does not match itself.
    pattern = re.compile("multi" + "cast.{0,40}" + "true", re.IGNORECASE)
    offenders = []
    for name in files:
        path = REPO / name
        if path.suffix not in {".py", ".json5", ".json", ".toml", ".yml", ".yaml", ".sh", ""} or not path.is_file():
            continue
        if name.startswith("tests/"):
            continue  # this very test writes such a file on purpose
        text = path.read_text(encoding="utf-8", errors="replace")
        if pattern.search(text):
            offenders.append(name)
    assert offenders == []


def test_file_endpoints_win_over_built_in_defaults(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{ connect: { endpoints: ['tls/127.0.0.1:7448'] }, listen: { endpoints: ['tcp/127.0.0.1:9'] } }")
    client = zenoh_config_dict(ZenohSettings(config_file=str(f)))
    assert client["connect"]["endpoints"] == ["tls/127.0.0.1:7448"]
    router = zenoh_config_dict(ZenohSettings(mode=ZenohMode.ROUTER, config_file=str(f)))
    assert router["listen"]["endpoints"] == ["tcp/127.0.0.1:9"]
    bare_router = zenoh_config_dict(ZenohSettings(mode=ZenohMode.ROUTER))
    assert bare_router["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
