"""The import layers of pyproject.toml's ``[tool.importlinter]`` hold, and the
check really fails when a forbidden import appears (a deliberate one, written
into a scratch copy of the tree: the checkout is never touched)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from conftest import REPO
from support.layers import assemble, lint, package_dirs


def _contracts() -> dict[str, dict]:
    with open(REPO / "pyproject.toml", "rb") as f:
        doc = tomllib.load(f)["tool"]["importlinter"]
    assert doc["root_package"] == "rowpilot"
    return {c["id"]: c for c in doc["contracts"]}


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    return assemble(tmp_path_factory.mktemp("layers"))


def _broken(output: str) -> set[str]:
    return {m.group(1).strip() for m in re.finditer(r"^(.*\S) BROKEN$", output, flags=re.M)}


def test_the_layers_hold(tree):
    proc = lint(tree)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    names = {c["name"] for c in _contracts().values()}
    for name in names:
        assert f"{name} KEPT" in proc.stdout
    assert f"Contracts: {len(names)} kept, 0 broken." in proc.stdout


def test_the_copy_holds_every_module():
    """The assembled tree has every Python file of every mapped folder."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        root = assemble(Path(tmp))
        copied = {p.relative_to(root).as_posix() for p in root.rglob("*.py")}
    expected = set()
    dirs = package_dirs()
    for name, folder in dirs.items():
        below = {o.split(".")[-1] for o in dirs if o.startswith(name + ".") and o.count(".") == name.count(".") + 1}
        for p in (REPO / folder).rglob("*.py"):
            rel = p.relative_to(REPO / folder)
            if "__pycache__" in rel.parts or (len(rel.parts) > 1 and rel.parts[0] in below):
                continue
            expected.add("/".join([*name.split("."), *rel.parts]))
    assert copied == expected


# (contract id, module written into the copy, its text)
VIOLATIONS = [
    ("protocol-pure", "rowpilot/protocol/_layer_probe.py", "from rowpilot.services.runtime import errors\n"),
    ("protocol-pure", "rowpilot/protocol/_layer_probe.py", "def late():\n    import rowpilot.cli\n"),
    ("runtime-on-protocol", "rowpilot/services/runtime/_layer_probe.py",
     "from rowpilot.services.navigator import core\n"),
    ("vehicle-without-tools", "rowpilot/services/gnss/_layer_probe.py", "import rowpilot.sim.world\n"),
    ("vehicle-without-tools", "rowpilot/bridge/_layer_probe.py", "from rowpilot.bench import stats\n"),
    ("sim-without-bridge", "rowpilot/sim/_layer_probe.py", "from rowpilot.bridge import core\n"),
    ("top-level-layers", "rowpilot/services/launcher/_layer_probe.py", "import rowpilot.cli\n"),
]


@pytest.mark.parametrize("contract,path,text", VIOLATIONS, ids=[f"{c}:{p.split('/', 1)[1]}" for c, p, _ in VIOLATIONS])
def test_a_forbidden_import_breaks_its_contract(tmp_path, contract, path, text):
    root = assemble(tmp_path / "tree")
    (root / path).write_text(text)
    proc = lint(root)
    assert proc.returncode != 0, proc.stdout
    assert _contracts()[contract]["name"] in _broken(proc.stdout), proc.stdout


def test_a_new_top_level_part_must_be_placed_in_the_layers(tmp_path):
    root = assemble(tmp_path / "tree")
    (root / "rowpilot" / "newpart").mkdir()
    (root / "rowpilot" / "newpart" / "__init__.py").write_text("")
    proc = lint(root)
    assert proc.returncode != 0
    assert "newpart" in proc.stdout + proc.stderr


def test_runtime_contract_forbids_every_other_part():
    """Contract (b) lists its forbidden modules one by one: a new service package
    (or top-level part) must be added to it."""
    forbidden = set(_contracts()["runtime-on-protocol"]["forbidden_modules"])
    services = {p.parent.name for p in (REPO / "services").glob("*/__init__.py")} | {
        p.stem for p in (REPO / "services").glob("*.py") if p.stem != "__init__"}
    expected = {f"rowpilot.services.{s}" for s in services - {"runtime"}}
    top = {name.split(".")[1] for name in package_dirs() if name.count(".") == 1} | {
        p.stem for p in (REPO / "rowpilot").glob("*.py") if p.stem != "__init__"} | {
        p.parent.name for p in (REPO / "rowpilot").glob("*/__init__.py")}
    expected |= {f"rowpilot.{t}" for t in top - {"protocol", "services"}}
    assert expected - forbidden == set()
