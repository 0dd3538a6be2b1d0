"""A Docker engine for the container tests, and rowpilot's images on it.

The engine is the one ``DOCKER_HOST`` names when that is set (left running), or a
private ``dockerd`` started here and stopped again (root only): its own data
root, exec root, pid file and unix socket in a fresh directory under /tmp,
``--storage-driver=vfs`` (works inside a VM or a container without overlayfs)
and no network reach beyond this machine:

- ``--iptables=false --ip6tables=false``: no NAT, so nothing a container sends
  leaves through the host's interfaces;
- ``--ip-forward=false``: the host's net.ipv4.ip_forward is left as it is (and
  restored on stop should anything else have changed it);
- ``--ip=127.0.0.1``: a published port without an address binds loopback only;
- ``--bridge=none``: no default docker0 bridge; compose's own bridge network is
  the only one, and image builds run with ``--network none``;
- its HTTP(S) proxy is a closed port on 127.0.0.1: an image pull (a missing
  image) fails at once, without a DNS query or a packet to a registry.

No registry is needed: the base image comes from deploy/build-base-image.sh
(Debian packages through debootstrap, cached as a tar) unless ``ROWPILOT_BASE``
names one the engine already has, and pip installs from a wheelhouse built on
the host (deploy/make-wheelhouse.sh, cached). The cache lives in
``$ROWPILOT_DOCKER_CACHE`` (default ``~/.cache/rowpilot/docker``).
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
IMAGE = "rowpilot:latest"
OFFLINE_BASE = "rowpilot-base:bookworm"
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 60.0
IP_FORWARD = Path("/proc/sys/net/ipv4/ip_forward")
NO_REGISTRY = "http://127.0.0.1:9"  # the discard port: nothing listens
# What the image build needs of the checkout (deploy/Dockerfile's COPY sources).
CONTEXT_PARTS = ("pyproject.toml", "README.md", ".dockerignore", "rowpilot", "protocol", "services", "bridge", "sim",
                 "deploy")


class EngineUnavailable(RuntimeError):
    """No Docker engine can be used here; the message is one line saying why."""


def cache_dir() -> Path:
    return Path(os.environ.get("ROWPILOT_DOCKER_CACHE") or Path.home() / ".cache" / "rowpilot" / "docker")


def _docker_exe() -> str:
    exe = shutil.which("docker")
    if exe is None:
        raise EngineUnavailable("no docker command on PATH (apt-get install docker.io)")
    return exe


@dataclass
class Engine:
    host: str  # unix:///path/docker.sock
    private: bool
    root: Path | None = None
    proc: subprocess.Popen | None = None
    ip_forward_before: str | None = None
    stopped: bool = False
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def socket_path(self) -> str | None:
        return self.host.removeprefix("unix://") if self.host.startswith("unix://") else None

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("DOCKER_", "COMPOSE_", "ROWPILOT_"))}
        env.update(DOCKER_HOST=self.host, DOCKER_BUILDKIT="0")
        env.update(extra)
        return env

    def docker(self, *args: str, timeout: float = 300.0, check: bool = True,
               stdin: Any = None) -> subprocess.CompletedProcess:
        proc = subprocess.run([_docker_exe(), *args], env=self.env(), capture_output=True, text=stdin is None,
                              timeout=timeout, stdin=stdin)
        if check and proc.returncode != 0:
            err = proc.stderr if isinstance(proc.stderr, str) else proc.stderr.decode(errors="replace")
            raise AssertionError(f"docker {' '.join(args[:3])} failed ({proc.returncode}): {err.strip()[-2000:]}")
        return proc

    def api(self, method: str, path: str) -> tuple[int, Any]:
        """One request to the engine's HTTP API over its unix socket (a few ms,
        where the docker command takes tens: used where timing matters)."""
        sock_path = self.socket_path
        if sock_path is None:
            raise AssertionError(f"the API helper needs a unix socket, not {self.host}")
        conn = _UnixHTTPConnection(sock_path)
        try:
            conn.request(method, path, headers={"Host": "docker"})
            resp = conn.getresponse()
            data = resp.read()
            return resp.status, (json.loads(data) if data.strip() else None)
        finally:
            conn.close()

    def events(self, container: str, since: float, until: float) -> list[dict[str, Any]]:
        """The engine's events of ``container`` between two UNIX times."""
        sock_path = self.socket_path
        if sock_path is None:
            raise AssertionError(f"the API helper needs a unix socket, not {self.host}")
        filters = urllib.parse.quote(json.dumps({"container": [container]}))
        conn = _UnixHTTPConnection(sock_path)
        try:
            conn.request("GET", f"/events?since={since:.6f}&until={until:.6f}&filters={filters}",
                         headers={"Host": "docker"})
            data = conn.getresponse().read().decode()
        finally:
            conn.close()
        return [json.loads(line) for line in data.splitlines() if line.strip()]

    def has_image(self, name: str) -> bool:
        return self.docker("image", "inspect", name, check=False, timeout=60).returncode == 0

    def stop(self) -> None:
        """Stop a private dockerd (and the containerd it started), wait for both,
        check that no process or mount of it is left, remove its directory."""
        if not self.private or self.stopped:
            return
        self.stopped = True
        assert self.proc is not None and self.root is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        # containerd and the shims it ran are children of dockerd's session.
        deadline = time.monotonic() + 30.0
        while (left := processes_under(self.root)) and time.monotonic() < deadline:
            time.sleep(0.2)
        for pid in processes_under(self.root):
            with _suppress():
                os.kill(pid, signal.SIGKILL)
        mounts = mounts_under(self.root)
        for mount in sorted(mounts, key=len, reverse=True):
            subprocess.run(["umount", "-l", mount], capture_output=True, timeout=30)
        if self.ip_forward_before is not None and IP_FORWARD.exists():
            if IP_FORWARD.read_text().strip() != self.ip_forward_before:
                IP_FORWARD.write_text(self.ip_forward_before + "\n")
        if not mounts_under(self.root):
            shutil.rmtree(self.root, ignore_errors=True)
        assert not left, f"processes of the private dockerd still running: {left}"
        assert not mounts, f"mounts of the private dockerd were left: {mounts}"

    def is_stopped(self) -> bool:
        return self.proc is None or (self.proc.poll() is not None and not processes_under(self.root))


class _UnixHTTPConnection(http.client.HTTPConnection):
    def __init__(self, path: str) -> None:
        super().__init__("localhost", timeout=30)
        self._path = path

    def connect(self) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(30)
        self.sock.connect(self._path)


class _suppress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: Any) -> bool:
        return exc[0] is not None and issubclass(exc[0], OSError)


def processes_under(root: Path | None) -> list[int]:
    """Pids whose command line names ``root`` (dockerd, its containerd, shims)."""
    if root is None:
        return []
    needle = str(root).encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if needle in (entry / "cmdline").read_bytes():
                found.append(int(entry.name))
        except OSError:
            continue
    return found


def mounts_under(root: Path) -> list[str]:
    prefix = str(root) + "/"
    out = []
    for line in Path("/proc/self/mounts").read_text().splitlines():
        parts = line.split()
        if len(parts) > 1 and (parts[1] + "/").startswith(prefix):
            out.append(parts[1])
    return out


def _engine_answers(engine: Engine, timeout: float = 10.0) -> bool:
    try:
        return engine.docker("version", "--format", "{{.Server.Version}}", check=False,
                             timeout=timeout).returncode == 0
    except subprocess.TimeoutExpired:
        return False


STALE_AFTER_S = 600.0


def sweep_stale_roots() -> list[Path]:
    """Remove the directories of private dockerds that are gone (a test run
    killed before its teardown): no process names the directory, nothing is
    mounted under it, and it is older than ten minutes. Returns what it removed."""
    removed = []
    for root in Path("/tmp").glob("rp-dockerd-*"):
        try:
            age = time.time() - root.stat().st_mtime
        except OSError:
            continue
        if age < STALE_AFTER_S or processes_under(root) or mounts_under(root):
            continue
        shutil.rmtree(root, ignore_errors=True)
        removed.append(root)
    return removed


def start_private_dockerd() -> Engine:
    if os.geteuid() != 0:
        raise EngineUnavailable("a private dockerd needs root, and DOCKER_HOST names no engine")
    dockerd = shutil.which("dockerd")
    if dockerd is None:
        raise EngineUnavailable("dockerd is not installed (apt-get install docker.io)")
    _docker_exe()
    sweep_stale_roots()
    root = Path(tempfile.mkdtemp(prefix="rp-dockerd-", dir="/tmp"))
    root.chmod(0o711)
    sock = root / "docker.sock"
    tag = f"rowpilot-test-{os.getpid()}"
    argv = [dockerd,
            "--storage-driver=vfs", "--iptables=false", "--ip6tables=false", "--ip-forward=false",
            "--ip=127.0.0.1", "--bridge=none",
            "--data-root", str(root / "data"), "--exec-root", str(root / "exec"),
            "--pidfile", str(root / "dockerd.pid"), "-H", f"unix://{sock}",
            "--containerd-namespace", tag, "--containerd-plugins-namespace", f"{tag}-plugins"]
    before = IP_FORWARD.read_text().strip() if IP_FORWARD.exists() else None
    log = open(root / "dockerd.log", "wb")
    t0 = time.monotonic()
    # No registry is ever asked: a pull (an image missing by mistake) goes to a
    # closed port on loopback instead of resolving and dialling a registry.
    env = {k: v for k, v in os.environ.items() if not k.lower().endswith("_proxy")}
    env.update(HTTP_PROXY=NO_REGISTRY, HTTPS_PROXY=NO_REGISTRY, NO_PROXY="")
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, env=env)
    log.close()
    engine = Engine(f"unix://{sock}", True, root, proc, before)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = (root / "dockerd.log").read_text(errors="replace").strip().splitlines()[-1:]
            engine.stop()
            raise EngineUnavailable(f"dockerd exited with {proc.returncode}: {' '.join(tail)[:300]}")
        if sock.exists() and _engine_answers(engine, 5.0):
            engine.timings["dockerd_start_s"] = time.monotonic() - t0
            return engine
        time.sleep(0.2)
    engine.stop()
    raise EngineUnavailable(f"dockerd did not answer within {START_TIMEOUT_S:.0f} s")


def find_engine() -> Engine:
    """The engine DOCKER_HOST names (must answer), else a private dockerd."""
    host = os.environ.get("DOCKER_HOST")
    if host:
        engine = Engine(host, False)
        if not _engine_answers(engine):
            raise EngineUnavailable(f"DOCKER_HOST={host} does not answer")
        return engine
    return start_private_dockerd()


# -- images ------------------------------------------------------------------------------


def _requirements_digest() -> str:
    import tomllib

    doc = tomllib.loads((REPO / "pyproject.toml").read_text())
    reqs = doc["project"]["dependencies"] + doc["project"]["optional-dependencies"]["sim"]
    reqs += doc["build-system"]["requires"]
    return hashlib.sha256("\n".join(reqs).encode()).hexdigest()[:12]


def ensure_wheelhouse() -> Path:
    """The wheels of rowpilot's dependencies (cached per set of requirements)."""
    dest = cache_dir() / f"wheelhouse-{_requirements_digest()}"
    if not list(dest.glob("*.whl")):
        tmp = dest.with_name(dest.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        proc = subprocess.run(["bash", str(DEPLOY / "make-wheelhouse.sh"), str(tmp)],
                              env=dict(os.environ, ROWPILOT_PYTHON=sys.executable), capture_output=True,
                              text=True, timeout=600)
        if proc.returncode != 0:
            raise AssertionError(f"make-wheelhouse.sh failed: {proc.stderr.strip()[-2000:]}")
        shutil.rmtree(dest, ignore_errors=True)
        tmp.rename(dest)
    return dest


def ensure_base_image(engine: Engine) -> str:
    """``ROWPILOT_BASE`` if set (the engine must have it: nothing is pulled), else
    rowpilot-base:bookworm, imported from the cached tar or made by
    deploy/build-base-image.sh (debootstrap, about a minute) and cached."""
    named = os.environ.get("ROWPILOT_BASE")
    if named:
        if not engine.has_image(named):
            raise AssertionError(f"ROWPILOT_BASE={named}: the engine has no such image (nothing is pulled)")
        return named
    if engine.has_image(OFFLINE_BASE):
        return OFFLINE_BASE
    tarball = cache_dir() / "rowpilot-base-bookworm.tar"
    if not tarball.is_file() and shutil.which("debootstrap") is None:
        raise EngineUnavailable("no base image: debootstrap is not installed (apt-get install debootstrap)")
    tarball.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    cold = not tarball.is_file()
    proc = subprocess.run(["bash", str(DEPLOY / "build-base-image.sh"), OFFLINE_BASE],
                          env=engine.env(ROWPILOT_BASE_TARBALL=str(tarball)), capture_output=True, text=True,
                          timeout=900)
    if proc.returncode != 0:
        raise AssertionError(f"build-base-image.sh failed: {proc.stderr.strip()[-2000:]}")
    engine.timings["base_debootstrap_s" if cold else "base_import_s"] = time.monotonic() - t0
    return OFFLINE_BASE


def build_context(dest: Path, wheels: Path) -> Path:
    """What the image is built from: the checkout's package folders and deploy/,
    with the wheelhouse's wheels in deploy/wheelhouse/ (the checkout is not
    touched)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.whl", "*.key", "*.egg-info", "certs")
    for part in CONTEXT_PARTS:
        src = REPO / part
        if src.is_dir():
            shutil.copytree(src, dest / part, ignore=ignore)
        else:
            dest.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / part)
    for wheel in wheels.glob("*.whl"):
        shutil.copy2(wheel, dest / "deploy" / "wheelhouse" / wheel.name)
    return dest


def build_image(engine: Engine, context: Path, base: str, tag: str = IMAGE) -> float:
    """``docker build`` of deploy/Dockerfile, no network; returns the seconds."""
    t0 = time.monotonic()
    engine.docker("build", "--network", "none", "--quiet", "-f", str(context / "deploy" / "Dockerfile"),
                  "--build-arg", f"BASE={base}", "-t", tag, str(context), timeout=1200)
    return time.monotonic() - t0


def image_size_mb(engine: Engine, name: str = IMAGE) -> float:
    out = engine.docker("image", "inspect", "--format", "{{.Size}}", name, timeout=60).stdout.strip()
    return int(out) / 1e6
