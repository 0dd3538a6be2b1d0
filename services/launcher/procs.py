"""Child processes of ``rowpilot up`` and ``rowpilot demo``.

Every child is a ``python -m services <command> ...`` in its own process group,
with ``ROWPILOT_PARENT_PID`` set so that it asks the kernel to SIGTERM it when
the launcher dies (prctl PR_SET_PDEATHSIG, done by the child itself in
rowpilot/cli.py: no ``preexec_fn`` in a threaded parent). Stopping is SIGTERM to
the group, then SIGKILL after a grace period: no process is left behind, even
when the launcher itself is killed.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from rowpilot.services.launcher.core import RestartPolicy, RestartState

log = logging.getLogger(__name__)

PARENT_ENV = "ROWPILOT_PARENT_PID"


@dataclass(frozen=True)
class ChildSpec:
    name: str
    argv: tuple[str, ...]  # arguments after "python -m services"
    restart: bool = True
    stdout: int | None = asyncio.subprocess.DEVNULL
    log_file: Path | None = None


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env[PARENT_ENV] = str(os.getpid())
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class Child:
    spec: ChildSpec
    policy: RestartPolicy
    proc: asyncio.subprocess.Process | None = None
    state: RestartState = field(init=False)
    exits: list[tuple[float, int]] = field(default_factory=list)
    stopped: bool = False  # stopped on purpose: do not restart

    def __post_init__(self) -> None:
        self.state = RestartState(self.policy)
        self.running = asyncio.Event()  # set once the first process has been started

    async def start(self) -> asyncio.subprocess.Process:
        stderr = None
        if self.spec.log_file is not None:
            self.spec.log_file.parent.mkdir(parents=True, exist_ok=True)
            stderr = open(self.spec.log_file, "ab")  # noqa: SIM115 - handed to the child
        try:
            self.proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "rowpilot", *self.spec.argv,
                stdin=asyncio.subprocess.DEVNULL, stdout=self.spec.stdout, stderr=stderr,
                env=child_env(), start_new_session=True)
        finally:
            if stderr is not None:
                stderr.close()
        self.state.started(time.monotonic())
        self.running.set()
        log.info("started %s (pid %d)", self.spec.name, self.proc.pid)
        return self.proc

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.returncode is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    async def stop(self, grace_s: float = 5.0) -> None:
        self.stopped = True
        if self.proc is None or self.proc.returncode is not None:
            return
        self.signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(self.proc.wait(), grace_s)
        except asyncio.TimeoutError:
            log.warning("%s did not stop in %.0f s: killing it", self.spec.name, grace_s)
            self.signal(signal.SIGKILL)
            await self.proc.wait()


class Supervisor:
    """Keeps a set of children running (restart with backoff); stops them all."""

    def __init__(self, specs: list[ChildSpec], policy: RestartPolicy = RestartPolicy(),
                 on_exit: Callable[[Child, int, float | None], None] | None = None) -> None:
        self.policy = policy
        self.children = [Child(spec, policy) for spec in specs]
        self._on_exit = on_exit or (lambda _c, _rc, _delay: None)
        self._stopping = False

    def add(self, spec: ChildSpec) -> Child:
        child = Child(spec, self.policy)
        self.children.append(child)
        return child

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.spec.name == name)

    async def keep(self, child: Child) -> None:
        """Run one child until the supervisor stops, restarting it when it dies."""
        while True:
            proc = await child.start()
            rc = await proc.wait()
            child.exits.append((time.time(), rc))
            if self._stopping or child.stopped:
                return
            if not child.spec.restart:
                self._on_exit(child, rc, None)
                log.warning("%s exited with %d", child.spec.name, rc)
                return
            delay = child.state.exited(time.monotonic())
            log.warning("%s exited with %d; restarting in %.1f s (restart %d)", child.spec.name, rc, delay,
                        child.state.restarts)
            self._on_exit(child, rc, delay)
            await asyncio.sleep(delay)

    async def stop_all(self, grace_s: float = 5.0) -> None:
        self._stopping = True
        # Reverse start order: the supervisor and the bridges first... all at once is fine
        # since every service fails safe on its own; then wait for each.
        for child in self.children:
            child.signal(signal.SIGTERM)
        await asyncio.gather(*(c.stop(grace_s) for c in self.children))
