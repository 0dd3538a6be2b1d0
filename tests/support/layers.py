"""Run import-linter (``lint-imports``) on rowpilot as it is installed.

import-linter finds a package's modules by walking the folder of its root
package; in this checkout ``rowpilot.protocol``, ``rowpilot.services``, ... live
beside ``rowpilot/`` and are mapped in by pyproject.toml's ``package-dir``, so
the checker would not see them. :func:`assemble` lays the sources out as the
wheel does (``rowpilot/protocol/...``: Python files only) in a scratch folder,
and :func:`lint` runs ``lint-imports`` on that copy with this checkout's
contracts (``[tool.importlinter]`` in pyproject.toml).

As a script (``./run lint``, .ci/run): ``python tests/support/layers.py``
prints import-linter's report and exits with its status.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def package_dirs(repo: Path = REPO) -> dict[str, str]:
    """pyproject.toml's ``[tool.setuptools] package-dir``: import name -> folder."""
    with open(repo / "pyproject.toml", "rb") as f:
        return dict(tomllib.load(f)["tool"]["setuptools"]["package-dir"])


def assemble(dest: Path, repo: Path = REPO) -> Path:
    """Copy every mapped package's ``*.py`` into ``dest`` in the installed layout;
    returns ``dest`` (the folder to put on ``sys.path``)."""
    # Shallow mappings first, so that a sub-mapping's folder replaces what its
    # parent's folder may hold under the same name.
    for name, folder in sorted(package_dirs(repo).items(), key=lambda item: item[0].count(".")):
        src = repo / folder
        target = dest.joinpath(*name.split("."))
        mapped_below = {other.split(".")[-1] for other in package_dirs(repo)
                        if other.startswith(name + ".") and other.count(".") == name.count(".") + 1}
        for path in src.rglob("*.py"):
            rel = path.relative_to(src)
            if "__pycache__" in rel.parts or (len(rel.parts) > 1 and rel.parts[0] in mapped_below):
                continue
            out = target / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, out)
    return dest


def lint_imports_argv() -> list[str]:
    script = Path(sys.executable).with_name("lint-imports")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command;"
            " sys.exit(lint_imports_command())"]


def lint(tree: Path, config: Path = REPO / "pyproject.toml", *extra: str) -> subprocess.CompletedProcess:
    """``lint-imports`` on an assembled tree, with the contracts of ``config``
    (copied in as the tree's pyproject.toml, where the checker looks). The
    tree's ``rowpilot`` wins over the editable install: PYTHONPATH comes before
    the install's finder."""
    shutil.copyfile(config, tree / "pyproject.toml")
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    return subprocess.run([*lint_imports_argv(), "--no-cache", "--no-logo", *extra],
                          cwd=tree, env=env, capture_output=True, text=True, timeout=300)


def main(argv: list[str] | None = None) -> int:
    with tempfile.TemporaryDirectory(prefix="rowpilot-layers-") as tmp:
        proc = lint(assemble(Path(tmp)), REPO / "pyproject.toml", *(sys.argv[1:] if argv is None else argv))
    sys.stdout.write(proc.stdout)
    sys.stderr.write(proc.stderr)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
