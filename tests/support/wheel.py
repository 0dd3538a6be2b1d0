"""Build rowpilot's wheel from a scratch copy of the checkout.

The build runs in a copy (pyproject.toml, README.md and the folders that
``package-dir`` maps), so it leaves no ``build/`` or ``*.egg-info`` in the
checkout and two builds at once do not collide. ``--no-isolation``: the build
backend is the calling environment's setuptools (the venv ./run makes has it),
so no download is needed.

As a script: ``python tests/support/wheel.py OUTDIR`` builds into OUTDIR and
prints the wheel's path (tests/wheel_smoke.sh).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

if __name__ == "__main__":  # as a script: tests/ on the path, as under pytest
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from support.layers import REPO, package_dirs  # noqa: E402

TOP_FILES = ("pyproject.toml", "README.md")
_SKIP = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build", "dist")


def source_copy(dest: Path, repo: Path = REPO) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for name in TOP_FILES:
        if (repo / name).exists():
            shutil.copyfile(repo / name, dest / name)
    for folder in sorted(set(package_dirs(repo).values())):
        shutil.copytree(repo / folder, dest / folder, ignore=_SKIP, dirs_exist_ok=True)
    return dest


def build_wheel(outdir: Path, repo: Path = REPO) -> Path:
    outdir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="rowpilot-wheel-src-") as tmp:
        src = source_copy(Path(tmp) / "src", repo)
        proc = subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(outdir),
                               str(src)], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"wheel build failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    wheels = sorted(outdir.glob("rowpilot-*.whl"), key=lambda p: p.stat().st_mtime)
    if not wheels:
        raise RuntimeError(f"no wheel in {outdir}:\n{proc.stdout[-2000:]}")
    return wheels[-1]


if __name__ == "__main__":
    print(build_wheel(Path(sys.argv[1]).resolve()))
