"""Shared fixtures: loopback ports, an in-process Zenoh router, process cleanup."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(mode: str, *, listen=(), connect=()):
    """A loopback-only Zenoh config (multicast scouting off, explicit endpoints)."""
    import zenoh

    doc = {"mode": mode, "scouting": {"multicast": {"enabled": False}},
           "timestamping": {"enabled": True}}
    if listen:
        doc["listen"] = {"endpoints": list(listen)}
    if connect:
        doc["connect"] = {"endpoints": list(connect)}
    return zenoh.Config.from_json5(json.dumps(doc))


@pytest.fixture
def router_endpoint():
    """An in-process Zenoh router on a fresh loopback port; yields its endpoint."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config("router", listen=[endpoint]))
    try:
        yield endpoint
    finally:
        session.close()


class ProcessGroup:
    """Processes started by a test; all killed at teardown, whatever happened."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], **kw) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.update(kw.pop("env", {}))
        proc = subprocess.Popen(args, env=env, start_new_session=True, **kw)
        self.procs.append(proc)
        return proc

    def rowpilot(self, *args: str, **kw) -> subprocess.Popen:
        return self.start([sys.executable, "-m", "rowpilot", *args], **kw)

    def cleanup(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
            for stream in (proc.stdout, proc.stderr, proc.stdin):
                if stream is not None:
                    stream.close()


@pytest.fixture
def processes():
    group = ProcessGroup()
    try:
        yield group
    finally:
        group.cleanup()
