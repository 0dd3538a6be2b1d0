import subprocess
import sys

import pytest

from rowpilot.cli import COMMANDS, build_parser, main

REQUIRED = {"gnss", "compass", "navigator", "steering", "bridge-can", "bridge-serial", "supervisor",
            "router", "sim", "record", "monitor", "bench", "demo", "up"}


def test_help_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "rowpilot", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for name in REQUIRED:
        assert name in out


@pytest.mark.parametrize("name", sorted(c.name for c in COMMANDS))
def test_each_subcommand_help(name, capsys):
    with pytest.raises(SystemExit) as info:
        main([name, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--config", "--vehicle", "--connect", "--listen"):
        assert opt in out


def test_common_options_parse_and_repeat():
    args = build_parser().parse_args(["router", "--vehicle", "v1", "--connect", "tcp/127.0.0.1:1",
                                      "--connect", "tcp/127.0.0.1:2", "--listen", "tcp/127.0.0.1:3"])
    assert args.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert args.listen == ["tcp/127.0.0.1:3"]


def test_unbuilt_command_says_so_and_fails(capsys, monkeypatch):
    import rowpilot.cli as cli

    fake = cli.Command("gnss", "rowpilot.services.does_not_exist", "x", 99)
    monkeypatch.setattr(cli, "COMMANDS", (fake,))
    assert cli.main(["gnss"]) == cli.EXIT_NOT_BUILT
    assert "not built yet" in capsys.readouterr().err


def test_bad_config_exits_2(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text('[vehicle]\nid = "x"\nkind = "boat"\n')
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "router", "--config", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "vehicle.kind" in proc.stderr
