#!/usr/bin/env bash
# A wheelhouse for an offline image build: every third-party wheel rowpilot and
# its "sim" extra need, for the image's Python (3.11) and this machine's
# architecture, plus setuptools and wheel to build rowpilot's own wheel inside
# the build. Run it where PyPI is reachable (or through your pip's proxy/index);
# deploy/Dockerfile then installs with `pip install --no-index --find-links`:
#
#   deploy/make-wheelhouse.sh                 # -> deploy/wheelhouse/*.whl
#   docker build -f deploy/Dockerfile -t rowpilot:latest .
#
# With no wheel in deploy/wheelhouse/ the build installs from the package index
# instead (a machine whose containers can reach PyPI).
#
#   deploy/make-wheelhouse.sh DIR             # another directory (a cache); copy
#                                             # its wheels into deploy/wheelhouse/
# Environment: ROWPILOT_PYTHON (a Python >= 3.11 with pip; default python3).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(dirname "$here")"
dest="${1:-$here/wheelhouse}"
python="${ROWPILOT_PYTHON:-python3}"
arch="$(uname -m)"
mkdir -p "$dest"
# The requirements as pyproject.toml declares them: the base and the sim extra.
mapfile -t reqs < <("$python" - "$repo/pyproject.toml" <<'PY'
import sys, tomllib
project = tomllib.load(open(sys.argv[1], "rb"))["project"]
for req in project["dependencies"] + project["optional-dependencies"]["sim"]:
    print(req)
# rowpilot's own build backend (build-system.requires) and wheel.
for req in tomllib.load(open(sys.argv[1], "rb"))["build-system"]["requires"] + ["wheel"]:
    print(req)
PY
)
# Binary wheels only, for CPython 3.11 on glibc (bookworm has glibc 2.36), whatever
# Python runs this script.
"$python" -m pip download --quiet --disable-pip-version-check --dest "$dest" \
  --only-binary=:all: --implementation cp --python-version 3.11 --abi cp311 --abi abi3 --abi none \
  --platform "manylinux_2_28_$arch" --platform "manylinux_2_17_$arch" --platform "manylinux2014_$arch" \
  --platform "manylinux_2_5_$arch" --platform "manylinux1_$arch" --platform any \
  "${reqs[@]}"
echo "make-wheelhouse: $(ls "$dest"/*.whl | wc -l) wheels in $dest ($(du -sh "$dest" | cut -f1))" >&2
