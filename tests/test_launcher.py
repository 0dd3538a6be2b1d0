"""`rowpilot up`: starts what the config names, restarts a dead service with
backoff, stops everything on SIGTERM, and leaves nothing behind when killed."""

import asyncio
import os
import signal
import time
from pathlib import Path

import pytest

from rowpilot.protocol.keys import KeySpace
from rowpilot.services.launcher.core import RestartPolicy, RestartState
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from conftest import free_port

KEYS = KeySpace("uptest")


def test_backoff_doubles_and_resets_after_healthy_run():
    st = RestartState(RestartPolicy(initial_s=0.5, max_s=4.0, healthy_after_s=10.0))
    st.started(0.0)
    assert [st.exited(1.0), st.exited(2.0), st.exited(3.0), st.exited(4.0), st.exited(5.0)] == [0.5, 1, 2, 4, 4]
    st.started(10.0)
    assert st.exited(30.0) == 0.5  # ran 20 s: healthy, backoff starts over


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid:
            out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


async def _wait(predicate, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        await asyncio.sleep(0.05)


@pytest.mark.integration
async def test_up_restarts_and_stops(tmp_path, processes):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = tmp_path / "v.toml"
    cfg.write_text(f'[vehicle]\nid = "{KEYS.vehicle}"\nkind = "tracked"\n[zenoh]\nconnect = ["{endpoint}"]\n'
                   '[launch]\nservices = ["router", "steering"]\n')
    up = processes.rowpilot("up", "--config", str(cfg), "--listen", endpoint, "--log-level", "WARNING",
                            "--restart-max-s", "1")
    bus = await ZenohBus.connect(ZenohSettings(connect=(endpoint,)))
    try:
        changes = bus.subscribe_liveliness(KEYS.health_all())
        alive: set[str] = set()

        async def until(name: str, state: bool) -> None:
            async with asyncio.timeout(30):
                while (name in alive) != state:
                    ch = await changes.get()
                    svc = ch.key.rsplit("/", 1)[1]
                    (alive.add if ch.alive else alive.discard)(svc)

        await until("steering", True)
        kids = _children(up.pid)
        assert len(kids) == 2
        steering_pid = next(p for p in kids if b"steering" in Path(f"/proc/{p}/cmdline").read_bytes())
        os.kill(steering_pid, signal.SIGKILL)
        await until("steering", False)
        await until("steering", True)  # restarted by the launcher
        assert steering_pid not in _children(up.pid)
        kids = _children(up.pid)
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=20) == 0
        await _wait(lambda: not any(_alive(p) for p in kids), 10)
    finally:
        bus.close()


@pytest.mark.integration
async def test_killed_launcher_leaves_no_process(tmp_path, processes):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "v.toml"
    cfg.write_text(f'[vehicle]\nid = "{KEYS.vehicle}"\nkind = "tracked"\n[zenoh]\nconnect = ["{endpoint}"]\n'
                   '[launch]\nservices = ["router", "steering"]\n')
    up = processes.rowpilot("up", "--config", str(cfg), "--listen", endpoint, "--log-level", "WARNING")
    bus = await ZenohBus.connect(ZenohSettings(connect=(endpoint,)))
    try:
        # A live token means the child got past its start-up (and its prctl).
        changes = bus.subscribe_liveliness(KEYS.health("steering"))
        async with asyncio.timeout(30):
            while not (await changes.get()).alive:
                pass
    finally:
        bus.close()
    kids = _children(up.pid)
    assert len(kids) == 2
    os.kill(up.pid, signal.SIGKILL)
    up.wait(timeout=10)
    await _wait(lambda: not any(_alive(p) for p in kids), 15)


def test_up_refuses_unknown_service(tmp_path):
    import subprocess
    import sys

    cfg = tmp_path / "v.toml"
    cfg.write_text('[vehicle]\nid = "x"\nkind = "tracked"\n[launch]\nservices = ["gnss", "warp-drive"]\n')
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "up", "--config", str(cfg)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "warp-drive" in proc.stderr
