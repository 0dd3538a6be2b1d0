"""The whole demo as a user runs it (shortened mission): completes, stays inside
the orchard's safe distance, writes its report, leaves no process behind; a
laptop-side `monitor --once --json` sees it live; the recording replays into
the same report."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import free_port

pytestmark = pytest.mark.integration
SAFE_DISTANCE_M = 0.3
VEHICLE = "demo-tracked"


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline:
            found.append(int(entry.name))
    return found


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "rowpilot", "demo", "--plain", "--out", str(out),
                             "--listen", endpoint, "--rows", "2", "--row-length-m", "10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    snapshot = None
    try:
        # The laptop: poll the vehicle until it is seen in auto (each try is a new process).
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None:
            mon = subprocess.run([sys.executable, "-m", "rowpilot", "monitor", "--once", "--json", "--vehicle",
                                  VEHICLE, "--connect", endpoint, "--timeout", "5"],
                                 capture_output=True, text=True, timeout=60)
            if mon.returncode == 0:
                doc = json.loads(mon.stdout)
                if doc.get("mode") == "auto" and doc.get("xte_m") is not None:
                    snapshot = doc
                    break
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
    return {"rc": proc.returncode, "stdout": stdout, "stderr": stderr, "report": report, "out": out,
            "endpoint": endpoint, "snapshot": snapshot}


def test_tracked_demo_completes_inside_the_safe_distance(demo_run):
    report = demo_run["report"]
    assert demo_run["rc"] == 0, demo_run["stdout"][-2000:] + demo_run["stderr"][-2000:]
    assert report["mission_complete"] is True
    rows = report["rows"]
    assert [r["row"] for r in rows] == [0, 1]
    assert all(r["n"] > 20 for r in rows), rows
    assert report["overall"]["max_abs_xte_m"] < SAFE_DISTANCE_M, report["overall"]
    for png in ("plan_vs_track.png", "xte_distance.png"):
        assert (demo_run["out"] / png).stat().st_size > 1000
    assert "mission complete" in demo_run["stdout"]
    assert _processes_mentioning(demo_run["endpoint"]) == []  # router, sim and every service are gone


def test_laptop_monitor_saw_the_demo_live(demo_run):
    snap = demo_run["snapshot"]
    assert snap is not None, "monitor --once --json never saw the vehicle in auto"
    assert snap["vehicle"] == VEHICLE and snap["mode"] == "auto"
    assert abs(snap["xte_m"]) < SAFE_DISTANCE_M
    assert snap["gnss_quality"] == 4
    for service in ("gnss", "compass", "navigator", "steering", "bridge-serial", "supervisor"):
        assert snap["services"].get(service) is True, snap["services"]


def test_recorded_demo_replays_into_the_same_report(demo_run, router_endpoint, processes, tmp_path):
    """Replay demo.mcap onto a fresh router (as fast as possible, under another vehicle id),
    record it again, and report: the per-row figures are the demo's."""
    again = tmp_path / "again.mcap"
    rec = processes.rowpilot("record", "--vehicle", "replayed", "--connect", router_endpoint, "--out", str(again),
                             "rowpilot/replayed/**")
    # the recorder is ready once its own diagnostics appear in its file's channel list... wait on its token
    import asyncio

    from rowpilot.protocol.keys import KeySpace
    from rowpilot.services.runtime.bus import ZenohBus
    from rowpilot.services.runtime.config import ZenohSettings

    async def wait_recorder():
        bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
        try:
            inbox = bus.subscribe_liveliness(KeySpace("replayed").health_all())
            async with asyncio.timeout(30):
                while True:
                    ch = await inbox.get()
                    if ch.alive and ch.key.endswith("/recorder"):
                        return
        finally:
            bus.close()

    asyncio.run(wait_recorder())
    replay = subprocess.run([sys.executable, "-m", "rowpilot", "replay", str(demo_run["out"] / "demo.mcap"),
                             "--speed", "0", "--remap-vehicle", "replayed", "--connect", router_endpoint],
                            capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0, replay.stderr[-2000:]
    import re

    sent = int(re.search(r"replayed (\d+) samples", replay.stderr).group(1))

    async def wait_recorded():
        from rowpilot.protocol import messages as m

        bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
        try:
            diag = bus.subscribe(KeySpace("replayed").diagnostics("recorder"), maxsize=4)
            async with asyncio.timeout(60):
                while m.decode((await diag.get()).payload, m.Diagnostics).counters.get("samples", 0) < sent:
                    pass
        finally:
            bus.close()

    asyncio.run(wait_recorded())
    rec.terminate()
    assert rec.wait(timeout=30) == 0
    out = tmp_path / "report"
    rep = subprocess.run([sys.executable, "-m", "rowpilot", "report", str(again), "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr[-2000:]
    replayed = json.loads((out / "report.json").read_text())
    assert replayed["rows"] == demo_run["report"]["rows"]
    assert replayed["mission_complete"] is True
