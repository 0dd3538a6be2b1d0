"""The wall clock steps while in auto (NTP or GNSS time sync at boot) and nothing changes.

Every process of the wheeled vehicle (simulator, router clients, all services)
runs with an LD_PRELOAD shim (tests/support/wallstep.c, built here with the C
compiler) that adds an offset read from a file this test rewrites to the wall
clock: +1 s, -1 s, +1 h, -1 h, as an NTP step would do to the whole vehicle PC.
The monotonic clock is left alone, as a real step leaves it. (Debian's
libfaketime 0.9.10 cannot do this: told not to fake the monotonic clock, it
breaks clock_nanosleep and Python's time.sleep fails with EINVAL.) Every deadline inside the processes runs on the monotonic clock
(services/runtime/clock.py), so: the engagement holds through every step (no
manual frame on the bus, the same signed engagement before and after) and the
trips after a step come at their usual latency (GNSS silence at 3 periods,
ECU status silence at 200 ms). The bus tap's times are monotonic too.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import pytest_asyncio

from rowpilot.bench.attack import _genuine_mode
from rowpilot.bench.safety import RigSettings, VehicleRig

pytestmark = [pytest.mark.integration, pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(300)]

SHIM_SOURCE = Path(__file__).parent / "support" / "wallstep.c"
GNSS_STALE_MS = 300.0
STATUS_TIMEOUT_MS = 200.0
LOADED_MARGIN_MS = 100.0
HOLD_S = 2.5  # longer than the shim's once-a-second re-read of the offset file
STEPS = ("1", "-1", "3600", "-3600")


def _build_shim(out: Path) -> Path:
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        if os.environ.get("CI"):
            raise RuntimeError("the wall-clock step test needs a C compiler (cc/gcc)")
        pytest.skip("the wall-clock step test needs a C compiler (cc/gcc)")
    lib = out / "wallstep.so"
    subprocess.run([compiler, "-shared", "-fPIC", "-O2", "-o", str(lib), str(SHIM_SOURCE), "-ldl"], check=True)
    return lib


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def stepped(tmp_path_factory):
    work = tmp_path_factory.mktemp("clockstep")
    offset_file = work / "wall-offset"
    offset_file.write_text("0\n")
    shim = _build_shim(work)
    faked = {"LD_PRELOAD": str(shim), "ROWPILOT_WALL_OFFSET_FILE": str(offset_file)}
    saved = {k: os.environ.get(k) for k in faked}
    rig = VehicleRig(RigSettings(vehicle=f"clock{os.getpid()}"), work)
    os.environ.update(faked)  # inherited by the rig's children only: this process is already running
    try:
        await rig.start()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    try:
        yield rig, offset_file
    finally:
        await rig.close()


async def test_the_children_really_run_on_the_stepped_clock(stepped):
    rig, offset_file = stepped
    pid = rig.procs["supervisor"].popen.pid
    environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    assert f"ROWPILOT_WALL_OFFSET_FILE={offset_file}".encode() in environ
    assert "wallstep.so" in Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.parametrize("step", STEPS)
async def test_engagement_holds_through_a_wall_clock_step(stepped, step):
    rig, offset_file = stepped
    await rig.engage()
    before = await _genuine_mode(rig)
    offset_file.write_text(step + "\n")
    manual_frames = await rig.hold_auto(HOLD_S)
    # The step really happened in the services: their wall-clock stamps moved by it.
    diag = await rig.diagnostics_after("supervisor", time.monotonic())
    assert abs(diag.stamp - time.time() - float(step)) < 2.0, (step, diag.stamp - time.time())
    after = await _genuine_mode(rig)
    assert manual_frames == 0, f"manual frames after the {step} step"
    assert before is not None and after is not None
    assert after.mode.value == "auto" and after.seq == before.seq, (before, after)
    assert rig.dead() == []


@pytest.mark.parametrize("step", ("3600", "-3600"))
async def test_trips_keep_their_latency_after_a_step(stepped, step):
    rig, offset_file = stepped
    offset_file.write_text(step + "\n")
    await asyncio.sleep(1.5)
    gnss = await rig.gnss_silence_trip()
    await rig.finish(gnss)
    assert GNSS_STALE_MS - 5.0 <= gnss.latency_ms < GNSS_STALE_MS + LOADED_MARGIN_MS, gnss
    assert "GNSS_STALE" in gnss.reason, gnss
    status = await rig.silence_trip()
    await rig.finish(status)
    assert STATUS_TIMEOUT_MS - 5.0 <= status.latency_ms < STATUS_TIMEOUT_MS + LOADED_MARGIN_MS, status
    assert rig.dead() == []
