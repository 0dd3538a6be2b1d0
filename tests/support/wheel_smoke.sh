#!/usr/bin/env bash
# Wheel smoke test (.ci/run): what a user runs works from the installed wheel,
# from a directory that is not the checkout.
#
#   1. build the wheel (tests/support/wheel.py: from a scratch copy, no network);
#      `python -m zipfile -l` must list only rowpilot/ and its dist-info, and the DBC;
#   2. a fresh venv in a scratch directory, the wheel alone (the base
#      dependencies): every vehicle service parses its command line;
#   3. the same venv with rowpilot[sim,tools] (dependencies from the index): a
#      one-row demo and a short `bench safety --json` exit 0.
#
# ROWPILOT_PYTHON: the Python that builds (default: the checkout's .venv, which
# ./run makes). ROWPILOT_SMOKE_KEEP=1 keeps the scratch directory.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
py="${ROWPILOT_PYTHON:-$repo/.venv/bin/python}"
work="$(mktemp -d "${TMPDIR:-/tmp}/rowpilot-wheel-smoke.XXXXXX")"
if [ "${ROWPILOT_SMOKE_KEEP:-}" = 1 ]; then
  echo "wheel-smoke: keeping $work" >&2
else
  trap 'rm -rf "$work"' EXIT
fi
say() { echo "wheel-smoke: $* ($((SECONDS - t0)) s)"; }
fail() { echo "wheel-smoke: FAILED: $*" >&2; exit 1; }
t0=$SECONDS

wheel="$("$py" "$repo/tests/support/wheel.py" "$work/dist")"
listing="$("$py" -m zipfile -l "$wheel" | tail -n +2 | awk '{print $1}')"
stray="$(grep -v -E '^rowpilot/|^rowpilot-[^/]+\.dist-info/' <<<"$listing" || true)"
[ -z "$stray" ] || fail "the wheel holds more than rowpilot/ and its dist-info: $stray"
grep -qx 'rowpilot/protocol/steering_ecu.dbc' <<<"$listing" || fail "the wheel has no rowpilot/protocol/steering_ecu.dbc"
say "built $(basename "$wheel"): $(wc -l <<<"$listing") entries, only rowpilot/ and its dist-info"

"$py" -m venv "$work/venv"
vpy="$work/venv/bin/python"
pipi() { "$vpy" -m pip install --quiet --disable-pip-version-check "$@"; }
pipi "$wheel"
cd "$work"  # from here on, not the checkout
unset PYTHONPATH
"$vpy" - <<'EOF' || fail "the installed rowpilot is not the wheel's"
import rowpilot, sys
assert "site-packages" in rowpilot.__file__, rowpilot.__file__
EOF
for svc in router gnss compass navigator steering bridge-can bridge-serial supervisor up; do
  "$work/venv/bin/rowpilot" "$svc" --help >/dev/null || fail "rowpilot $svc --help with the base dependencies only"
done
say "base install: every vehicle service starts its CLI"

pipi "$wheel[sim,tools]"
say "installed rowpilot[sim,tools]"
port="$("$vpy" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
timeout 240 "$work/venv/bin/rowpilot" demo --plain --rows 1 --row-length-m 5 --timeout-s 150 \
  --listen "tcp/127.0.0.1:$port" --out "$work/demo" >"$work/demo.log" 2>&1 \
  || { tail -n 40 "$work/demo.log" >&2; for f in "$work"/demo/run/logs/*.log; do echo "== $f" >&2; tail -n 15 "$f" >&2; done; fail "rowpilot demo"; }
"$vpy" -c 'import json, sys; assert json.load(open(sys.argv[1]))["mission_complete"] is True' "$work/demo/report.json" \
  || fail "the demo's report says the mission is not complete"
say "rowpilot demo (1 row of 5 m) exit 0, mission complete"

safety() {
  timeout 300 "$work/venv/bin/rowpilot" bench safety --json --torque-trips 2 --silence-trips 2 --kills 1 \
    >"$work/safety.json" 2>"$work/safety.err"
}
# One retry: on a loaded 2-core machine an engage can miss the benchmark's 3 s
# window for its confirming auto frames (seen once in five runs); two misses fail.
if ! safety; then
  echo "wheel-smoke: bench safety failed once, retrying; it said:" >&2
  tail -n 3 "$work/safety.err" >&2
  safety || { tail -n 40 "$work/safety.err" >&2; fail "rowpilot bench safety"; }
fi
"$vpy" -c 'import json, sys; doc = json.load(open(sys.argv[1])); assert "goals_met" in doc, doc' "$work/safety.json" \
  || fail "bench safety printed no JSON document"
say "rowpilot bench safety --json exit 0"
echo "wheel-smoke: OK in $((SECONDS - t0)) s"
