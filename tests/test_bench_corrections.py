"""``rowpilot bench corrections --json`` runs end to end (small counts)."""

import json
import subprocess
import sys

import pytest


@pytest.mark.integration
def test_bench_corrections_runs() -> None:
    out = subprocess.run([sys.executable, "-m", "rowpilot", "bench", "corrections", "--json", "--samples", "10",
                          "--restarts", "1", "--rate-hz", "20", "--revision", "1"],
                         capture_output=True, text=True, timeout=120, check=True)
    doc = json.loads(out.stdout)
    assert doc["latency_ms"]["n"] == 10 and doc["latency_ms"]["median"] < 100
    assert doc["bad_frames_at_receiver"] == 0
    assert doc["restarts"][0]["reconnect_s"] < 5.0
