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
    args = build_parser(("router",)).parse_args(["router", "--vehicle", "v1", "--connect", "tcp/127.0.0.1:1",
                                      "--connect", "tcp/127.0.0.1:2", "--listen", "tcp/127.0.0.1:3"])
    assert args.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert args.listen == ["tcp/127.0.0.1:3"]


VEHICLE_SERVICES = ("router", "gnss", "compass", "navigator", "steering", "bridge-can", "bridge-serial",
                    "supervisor")
# What a vehicle service has no use for: tools' and the simulator's libraries.
NOT_FOR_SERVICES = ("numpy", "matplotlib", "rich", "mcap", "zstandard", "lz4", "cantools", "rowpilot.sim",
                    "rowpilot.bench", "rowpilot.demo", "rowpilot.services.recorder", "rowpilot.services.monitor")


def _modules_after(argv: list[str]) -> set[str]:
    """The modules loaded by ``rowpilot ARGV`` (in a fresh interpreter) once it has parsed ARGV."""
    code = ("import contextlib, io, sys\n"
            "import rowpilot.cli as cli\n"
            "try:\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        cli.main(sys.argv[1:])\n"
            "except SystemExit:\n"
            "    pass\n"
            "print('\\n'.join(sorted(sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, check=True,
                         timeout=60).stdout
    return set(out.split())


def test_top_level_help_imports_no_command_module():
    loaded = _modules_after(["--help"])
    modules = {c.module for c in COMMANDS}
    assert loaded & modules == set()
    assert not any(m.startswith(("zenoh", "msgspec", "rowpilot.services", "rowpilot.bridge")) for m in loaded)


@pytest.mark.parametrize("name", VEHICLE_SERVICES)
def test_vehicle_service_loads_only_its_own_command(name):
    loaded = _modules_after([name, "--help"])
    others = {c.module for c in COMMANDS if c.name != name}
    assert loaded & others == set()
    heavy = sorted(m for m in loaded if any(m == h or m.startswith(h + ".") for h in NOT_FOR_SERVICES))
    assert heavy == [], f"rowpilot {name} loads {heavy}"


def test_unknown_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["no-such-command"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_full_parser_knows_every_command():
    parser = build_parser()
    for cmd in COMMANDS:
        args = parser.parse_args([cmd.name, *_minimal_args(cmd.name)])
        assert args._command is cmd


def _minimal_args(name: str) -> list[str]:
    return {"calibrate": ["was", "x.mcap"], "bench": ["sim"], "report": ["x.mcap"], "replay": ["x.mcap"],
            "plan": ["field.geojson"], "nudge": ["0.05"]}.get(name, [])


def test_bad_config_exits_2(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text('[vehicle]\nid = "x"\nkind = "boat"\n')
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "router", "--config", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "vehicle.kind" in proc.stderr


def test_bench_footprint_reports_a_lean_service():
    """`rowpilot bench footprint`: figures for a vehicle service, in a fresh
    process; its RSS once started stays well below the old 67 MB (everything
    imported) and its import list holds none of the tools' libraries."""
    import json

    proc = subprocess.run([sys.executable, "-m", "rowpilot", "bench", "footprint", "--json", "--services",
                           "supervisor", "--repeat", "1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    row = doc["import"]["supervisor"]
    assert row["heavy"] == []
    assert 0 < row["rss_mb"] < 40, row
    assert set(doc["baselines"]) == {"python", "import zenoh", "zenoh session"}
