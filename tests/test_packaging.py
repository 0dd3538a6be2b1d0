"""What pyproject.toml declares matches what the code imports and what the wheel holds.

- Every third-party import of every module is declared, in the group its module
  belongs to: the base (vehicle services), the ``sim`` extra (simulator), the
  ``tools`` extra (recorder, monitor, calibrate), both (bench, demo), ``test``
  (the test suite). An import inside ``try: ... except ImportError`` is
  optional and exempt.
- A vehicle service (every service ``rowpilot up`` can launch) imports only base
  dependencies at module level, through every rowpilot module it imports at
  module level: a vehicle computer runs with ``pip install rowpilot`` alone.
- Every folder holding an ``__init__.py`` is a listed package; the wheel holds
  only ``rowpilot/`` and its dist-info, every module, and the DBC.
"""

from __future__ import annotations

import ast
import email.parser
import re
import sys
import tomllib
import zipfile
from functools import cache
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

from conftest import REPO
from support.layers import package_dirs
from support.wheel import build_wheel

PYPROJECT = REPO / "pyproject.toml"
ROOT_FOLDERS = ("protocol", "services", "bridge", "sim", "rowpilot")

# Modules by the install they need (longest prefix wins); everything else is base.
GROUPS: dict[str, tuple[str, ...]] = {
    "rowpilot.sim": ("sim",),
    "rowpilot.services.recorder": ("tools",),
    "rowpilot.services.monitor": ("tools",),
    "rowpilot.services.web": ("tools",),
    "rowpilot.services.steering.calibrate": ("tools",),
    "rowpilot.services.planner": ("plan",),
    "rowpilot.bench": ("sim", "tools"),
    "rowpilot.bench.plan": ("sim", "tools", "plan"),
    "rowpilot.demo": ("sim", "tools"),
}
# The rowpilot commands that run on the vehicle computer (rowpilot up launches them).
VEHICLE_COMMANDS = ("router", "gnss", "compass", "navigator", "steering", "bridge-can", "bridge-serial", "supervisor",
                    "up")
# tests/ modules, not distributions: conftest, the support package and the test modules themselves.
TEST_LOCAL = {"conftest", "support"} | {f.stem for f in (Path(__file__).parent).glob("test_*.py")}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _pyproject() -> dict:
    with open(PYPROJECT, "rb") as f:
        return tomllib.load(f)


@cache
def declared() -> dict[str, frozenset[str]]:
    """Group ("base", "sim", "tools", "test", ...) -> the distributions it installs,
    with ``rowpilot[...]`` self-references expanded."""
    project = _pyproject()["project"]
    raw = {"base": project["dependencies"], **project["optional-dependencies"]}

    def expand(group: str, seen: frozenset[str] = frozenset()) -> set[str]:
        out: set[str] = set()
        for req in raw[group]:
            m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[([^\]]*)\])?", req)
            assert m, req
            name, extras = _norm(m.group(1)), m.group(2)
            if name == "rowpilot":
                for extra in (e.strip() for e in (extras or "").split(",") if e.strip()):
                    assert extra in raw, f"{group}: rowpilot[{extra}] names no extra"
                    if extra not in seen:
                        out |= expand(extra, seen | {group})
            else:
                out.add(name)
        if group != "base":
            out |= expand("base", seen | {group}) if "base" not in seen else set()
        return out

    return {g: frozenset(expand(g)) for g in raw}


@cache
def module_files() -> dict[str, Path]:
    """Every rowpilot module (dotted name) -> its file in the checkout."""
    dirs = package_dirs()
    out: dict[str, Path] = {}
    for name, folder in dirs.items():
        below = {o.split(".")[-1] for o in dirs if o.startswith(name + ".") and o.count(".") == name.count(".") + 1}
        for path in (REPO / folder).rglob("*.py"):
            rel = path.relative_to(REPO / folder)
            if "__pycache__" in rel.parts or (len(rel.parts) > 1 and rel.parts[0] in below):
                continue
            parts = [*name.split("."), *rel.with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


class _Import:
    def __init__(self, name: str, lineno: int, module_level: bool, optional: bool, member: bool = False) -> None:
        self.name, self.lineno, self.module_level, self.optional = name, lineno, module_level, optional
        self.member = member  # `from pkg import name`: pkg.name, which may be a submodule


def _is_import_error_guard(node: ast.Try) -> bool:
    for handler in node.handlers:
        names = []
        t = handler.type
        for e in (t.elts if isinstance(t, ast.Tuple) else [t]):
            if isinstance(e, ast.Name):
                names.append(e.id)
        if {"ImportError", "ModuleNotFoundError"} & set(names):
            return True
    return False


@cache
def imports_of(path: Path, package: str = "") -> tuple[_Import, ...]:
    """Absolute names imported by a file (relative ones resolved against ``package``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[_Import] = []

    def visit(node: ast.AST, module_level: bool, optional: bool) -> None:
        for child in ast.iter_child_nodes(node):
            level, opt = module_level, optional
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                level = False
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                level = False
            if isinstance(child, ast.Try) and _is_import_error_guard(child):
                for stmt in child.body:
                    visit_stmt(stmt, level, True)
                for part in (*child.handlers, *child.orelse, *child.finalbody):
                    visit_stmt(part, level, opt)
                continue
            visit_stmt(child, level, opt)

    def visit_stmt(child: ast.AST, level: bool, opt: bool) -> None:
        if isinstance(child, ast.Import):
            for alias in child.names:
                found.append(_Import(alias.name, child.lineno, level, opt))
        elif isinstance(child, ast.ImportFrom):
            if child.level:
                base = package.split(".")[: len(package.split(".")) - child.level + 1]
                mod = ".".join(base + ([child.module] if child.module else []))
            else:
                mod = child.module or ""
            found.append(_Import(mod, child.lineno, level, opt))
            for alias in child.names:  # `from pkg import submodule`
                found.append(_Import(f"{mod}.{alias.name}", child.lineno, level, opt, member=True))
        visit(child, level, opt) if not isinstance(child, (ast.Import, ast.ImportFrom)) else None

    visit(tree, True, False)
    return tuple(found)


@cache
def _distributions() -> dict[str, list[str]]:
    return packages_distributions()


def _top_dists(top: str) -> set[str]:
    return {_norm(d) for d in _distributions().get(top, [])}


def _third_party(name: str) -> str | None:
    top = name.split(".")[0]
    if not top or top in sys.stdlib_module_names or top in ("rowpilot", "__future__") or top in TEST_LOCAL:
        return None
    return top


def _groups_of(module: str) -> tuple[str, ...]:
    best = ""
    for prefix in GROUPS:
        if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > len(best):
            best = prefix
    return GROUPS.get(best, ())


def _allowed(groups: tuple[str, ...]) -> frozenset[str]:
    d = declared()
    out = set(d["base"])
    for g in groups:
        out |= d[g]
    return frozenset(out)


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def _problems_for(module: str, path: Path, groups: tuple[str, ...], lazy_groups: tuple[str, ...]) -> list[str]:
    problems = []
    for imp in imports_of(path, _package_of(module, path)):
        top = _third_party(imp.name)
        if top is None or imp.optional or imp.member:
            continue
        dists = _top_dists(top)
        allowed = _allowed(groups if imp.module_level else lazy_groups)
        if not dists:
            problems.append(f"{path.relative_to(REPO)}:{imp.lineno}: imports {top}, which no installed"
                            " distribution provides (not declared)")
        elif not dists & allowed:
            want = ", ".join(sorted(dists))
            where = "+".join(("base", *groups)) if imp.module_level else "+".join(("base", *lazy_groups))
            problems.append(f"{path.relative_to(REPO)}:{imp.lineno}: imports {top} ({want}), not declared in {where}")
    return problems


def test_every_third_party_import_is_declared_in_its_group():
    problems = []
    for module, path in sorted(module_files().items()):
        groups = _groups_of(module)
        # A base module may import a tool's library inside a function (the tool's code path).
        lazy = groups if groups else ("sim", "tools")
        problems += _problems_for(module, path, groups, lazy)
    for path in sorted((REPO / "tests").rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        problems += _problems_for("tests", path, ("test",), ("test",))
    assert problems == [], "\n".join(problems)


def _vehicle_closure() -> dict[str, list[str]]:
    """Module -> the chain that imports it at module level, from a vehicle command."""
    from rowpilot.commands import BY_NAME

    files = module_files()
    chains: dict[str, list[str]] = {}
    todo = []
    for name in VEHICLE_COMMANDS:
        mod = BY_NAME[name].module
        chains[mod] = [f"rowpilot {name}"]
        todo.append(mod)
    for mod in list(todo):  # the packages above a command's module run too
        parts = mod.split(".")
        for i in range(1, len(parts)):
            parent = ".".join(parts[:i])
            chains.setdefault(parent, chains[mod] + [parent])
            todo.append(parent)
    chains.setdefault("rowpilot.cli", ["rowpilot CLI"])
    todo.append("rowpilot.cli")
    while todo:
        mod = todo.pop()
        for imp in imports_of(files[mod], _package_of(mod, files[mod])):
            if not imp.module_level or not imp.name.startswith("rowpilot"):
                continue
            parts = imp.name.split(".")
            for i in range(1, len(parts) + 1):
                target = ".".join(parts[:i])
                if target in files and target not in chains:
                    chains[target] = chains[mod] + [target]
                    todo.append(target)
    return chains


def test_vehicle_services_import_only_base_dependencies_at_module_level():
    files = module_files()
    chains = _vehicle_closure()
    base = declared()["base"]
    problems = []
    for mod, chain in sorted(chains.items()):
        if _groups_of(mod):
            problems.append(f"{' -> '.join(chain)}: a vehicle service loads {mod} ({'+'.join(_groups_of(mod))})")
        for imp in imports_of(files[mod], _package_of(mod, files[mod])):
            top = _third_party(imp.name)
            if top is None or not imp.module_level or imp.optional or imp.member:
                continue
            if not _top_dists(top) & base:
                problems.append(f"{' -> '.join(chain)}: imports {top} at module level (line {imp.lineno});"
                                " not a base dependency")
    assert problems == [], "\n".join(problems)
    # The closure is the real one: the vehicle services themselves are in it.
    assert {"rowpilot.services.runtime.service", "rowpilot.bridge.can_bridge", "rowpilot.protocol.nmea"} <= set(chains)


def test_every_declared_runtime_dependency_is_imported():
    """No stale dependency in the base, sim or tools groups."""
    used: dict[str, set[str]] = {}
    for module, path in module_files().items():
        for imp in imports_of(path, _package_of(module, path)):
            top = _third_party(imp.name)
            if top and not imp.optional:
                for dist in _top_dists(top):
                    used.setdefault(dist, set()).add(module)
    d = declared()
    for group in ("base", "sim", "tools"):
        own = d[group] - (d["base"] if group != "base" else frozenset())
        assert own - set(used) == set(), f"{group} declares dependencies nothing imports: {sorted(own - set(used))}"


def test_every_package_folder_is_listed():
    dirs = package_dirs()
    folder_to_name = {folder: name for name, folder in dirs.items()}
    listed = set(_pyproject()["tool"]["setuptools"]["packages"])
    found = set()
    for root in ROOT_FOLDERS:
        for init in (REPO / root).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO)
            if "__pycache__" in rel.parts:
                continue
            # The deepest mapped folder containing it names it.
            for depth in range(len(rel.parts), 0, -1):
                head = "/".join(rel.parts[:depth])
                if head in folder_to_name:
                    found.add(".".join([folder_to_name[head], *rel.parts[depth:]]))
                    break
            else:
                pytest.fail(f"{rel}/ holds an __init__.py but no package-dir maps it")
    assert found - listed == set(), f"folders missing from [tool.setuptools] packages: {sorted(found - listed)}"
    assert listed - found == set(), f"listed packages with no folder: {sorted(listed - found)}"


# -- the wheel ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    path = build_wheel(tmp_path_factory.mktemp("wheel"))
    with zipfile.ZipFile(path) as zf:
        yield zf


def _dist_info(zf: zipfile.ZipFile) -> str:
    version = _pyproject()["project"]["version"]
    return f"rowpilot-{version}.dist-info/"


def test_wheel_holds_only_rowpilot_and_its_dist_info(wheel):
    names = wheel.namelist()
    dist_info = _dist_info(wheel)
    stray = [n for n in names if not n.startswith(("rowpilot/", dist_info))]
    assert stray == []
    assert not any("/tests/" in n or "__pycache__" in n or n.endswith(".pyc") for n in names)


def test_wheel_holds_every_module_and_the_dbc(wheel):
    names = set(wheel.namelist())
    for module, path in module_files().items():
        rel = "/".join(module.split(".")) + ("/__init__.py" if path.name == "__init__.py" else ".py")
        assert rel in names, f"{module} ({path.relative_to(REPO)}) is not in the wheel"
    dbcs = sorted((REPO / "protocol").glob("*.dbc"))
    assert dbcs
    for dbc in dbcs:
        assert f"rowpilot/protocol/{dbc.name}" in names


def test_wheel_holds_the_web_page(wheel):
    """rowpilot web serves its page from the package (no CDN, no build step)."""
    names = set(wheel.namelist())
    assets = sorted(p.name for p in (REPO / "services" / "web" / "static").iterdir() if p.is_file())
    assert {"index.html", "app.js", "style.css"} <= set(assets)
    for name in assets:
        assert f"rowpilot/services/web/static/{name}" in names


def test_wheel_holds_the_foxglove_schemas_and_their_licence(wheel):
    names = set(wheel.namelist())
    folder = REPO / "services" / "recorder" / "foxglove_schemas"
    files = sorted(p.name for p in folder.iterdir() if p.is_file())
    assert {"LocationFix.json", "GeoJSON.json", "FrameTransform.json", "README.md"} <= set(files)
    for name in files:
        assert f"rowpilot/services/recorder/foxglove_schemas/{name}" in names


def test_wheel_metadata_declares_the_groups_and_the_command(wheel):
    dist_info = _dist_info(wheel)
    meta = email.parser.Parser().parsestr(wheel.read(dist_info + "METADATA").decode())
    extras = set(meta.get_all("Provides-Extra") or [])
    assert {"sim", "tools", "test", "all"} <= extras
    requires = meta.get_all("Requires-Dist") or []
    base = {_norm(re.match(r"[A-Za-z0-9._-]+", r).group(0)) for r in requires if "extra ==" not in r}
    assert base == declared()["base"]
    entry_points = wheel.read(dist_info + "entry_points.txt").decode()
    assert re.search(r"^rowpilot\s*=\s*rowpilot\.cli:main$", entry_points, flags=re.M)
