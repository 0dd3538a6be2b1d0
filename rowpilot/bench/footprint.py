"""``rowpilot bench footprint``: import time and RSS of each service.

Two measurements, both on real processes (Linux ``/proc``):

- ``import``: for each service, a fresh ``python`` that runs the CLI up to the
  point where the service would start (``rowpilot.cli.main([NAME, "--help"])``:
  the CLI module, the command's module and its argument parser). Reported per
  service: ``import_s`` (median over ``--repeat`` runs: wall time of that, in the
  child), ``rss_mb`` (VmRSS after it), and ``heavy``: which of the modules a
  vehicle service has no use for (numpy, matplotlib, rich, mcap, cantools, the
  simulator, ...) got loaded on the way. Baselines in the same units: a bare
  interpreter, ``import zenoh``, and ``import zenoh`` with an open client session
  on a loopback router (the floor of any service).
- ``live`` (``--live``): a short ``rowpilot demo`` (one 5 m row, own loopback
  router port) with every child process sampled twice a second; reported per
  service is its peak VmRSS and peak PSS, and the vehicle stack's total (router
  and the six vehicle services, the simulator excluded).

The figures are MB of 10**6 bytes.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VEHICLE_SERVICES = ("router", "gnss", "compass", "navigator", "steering", "bridge-can", "bridge-serial",
                    "supervisor")
HEAVY = ("numpy", "matplotlib", "rich", "mcap", "zstandard", "lz4", "cantools", "rowpilot.sim",
         "rowpilot.bench", "rowpilot.demo", "rowpilot.services.recorder", "rowpilot.services.monitor")

_CHILD = r"""
import contextlib, io, json, sys, time
t0 = time.perf_counter()
import rowpilot.cli as cli
try:
    with contextlib.redirect_stdout(io.StringIO()):
        cli.main([sys.argv[1], "--help"])
except SystemExit:
    pass
t1 = time.perf_counter()
heavy = sorted({h for h in HEAVY for m in sys.modules if m == h or m.startswith(h + ".")})
print(json.dumps({"import_s": t1 - t0, "rss_kb": RSS(), "heavy": heavy, "modules": len(sys.modules)}))
"""

_BASELINES = {
    "python": "",
    "import zenoh": "import zenoh",
    "zenoh session": (
        "import json, sys, zenoh\n"
        "doc = {'mode': 'client', 'scouting': {'multicast': {'enabled': False}},"
        " 'connect': {'endpoints': [sys.argv[1]]}}\n"
        "s = zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))\n"
    ),
}

_RSS = (
    "def RSS():\n"
    "    for line in open('/proc/self/status'):\n"
    "        if line.startswith('VmRSS:'):\n"
    "            return int(line.split()[1])\n"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--services", default=",".join(VEHICLE_SERVICES),
                        help="comma-separated rowpilot commands to measure")
    parser.add_argument("--repeat", type=int, default=3, help="fresh processes per service (median)")
    parser.add_argument("--live", action="store_true",
                        help="also run a short demo and sample the real processes' RSS")
    parser.add_argument("--live-timeout-s", type=float, default=150.0, help="give up on the demo after this")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "ROWPILOT_PARENT_PID"}
    env["PYTHONDONTWRITEBYTECODE"] = "0"
    return env


def _mb(kb: float) -> float:
    return round(kb * 1024 / 1e6, 1)


def measure_import(name: str, repeat: int) -> dict:
    code = _RSS + f"HEAVY = {HEAVY!r}\n" + _CHILD
    runs = []
    for _ in range(max(1, repeat)):
        out = subprocess.run([sys.executable, "-c", code, name], capture_output=True, text=True, timeout=120,
                             env=_env(), stdin=subprocess.DEVNULL, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return {
        "import_s": round(statistics.median(r["import_s"] for r in runs), 3),
        "rss_mb": _mb(statistics.median(r["rss_kb"] for r in runs)),
        "modules": runs[-1]["modules"],
        "heavy": runs[-1]["heavy"],
    }


def measure_baselines(repeat: int) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-c", _BASELINES["zenoh session"].replace("'client'", "'router'").replace(
            "'connect'", "'listen'") + "import time; time.sleep(3600)\n", endpoint],
        env=_env(), stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        time.sleep(0.5)
        doc = {}
        for label, body in _BASELINES.items():
            settle = 1.0 if "zenoh.open" in body else 0.0  # the session's threads have started
            code = "import time; t0 = time.perf_counter()\n" + body + "\nt1 = time.perf_counter()\n" + \
                f"time.sleep({settle})\n" + _RSS + \
                "import json; print(json.dumps({'s': t1 - t0, 'rss_kb': RSS()}))\n"
            runs = []
            for _ in range(max(1, repeat)):
                out = subprocess.run([sys.executable, "-c", code, endpoint], capture_output=True, text=True,
                                     timeout=60, env=_env(), stdin=subprocess.DEVNULL, check=True)
                runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
            doc[label] = {"s": round(statistics.median(r["s"] for r in runs), 3),
                          "rss_mb": _mb(statistics.median(r["rss_kb"] for r in runs))}
        return doc
    finally:
        router.terminate()
        router.wait(timeout=10)


# -- live: the demo's real processes ------------------------------------------------------


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            text = (task / "children").read_text().split()
            out += [int(c) for c in text]
    except OSError:
        pass
    return out


def _descendants(pid: int) -> list[int]:
    seen, todo = [], [pid]
    while todo:
        for child in _children(todo.pop()):
            if child not in seen:
                seen.append(child)
                todo.append(child)
    return seen


def _command_of(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    args = [a.decode(errors="replace") for a in argv]
    for i, arg in enumerate(args[:-1]):
        if arg == "-m" and args[i + 1] == "rowpilot" and i + 2 < len(args):
            return args[i + 2]
    return None


def _memory_kb(pid: int) -> tuple[int, int] | None:
    rss = pss = None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                pss = int(line.split()[1])
    except (OSError, ValueError):
        return None
    if rss is None:
        return None
    return rss, pss if pss is not None else rss


def measure_live(timeout_s: float) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    peaks: dict[str, list[int]] = {}
    with tempfile.TemporaryDirectory(prefix="rowpilot-footprint-") as tmp:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rowpilot", "demo", "--plain", "--rows", "1", "--row-length-m", "5",
             "--listen", endpoint, "--out", str(Path(tmp) / "demo"), "--timeout-s", str(timeout_s)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, env=_env(),
            start_new_session=True)
        deadline = time.monotonic() + timeout_s + 30
        try:
            while proc.poll() is None and time.monotonic() < deadline:
                for pid in _descendants(proc.pid):
                    name = _command_of(pid)
                    mem = _memory_kb(pid) if name else None
                    if name and mem:
                        peak = peaks.setdefault(name, [0, 0])
                        peak[0], peak[1] = max(peak[0], mem[0]), max(peak[1], mem[1])
                time.sleep(0.5)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, 9)
            proc.wait()
    services = {name: {"rss_mb": _mb(rss), "pss_mb": _mb(pss)} for name, (rss, pss) in sorted(peaks.items())}
    stack = [n for n in services if n in VEHICLE_SERVICES]
    return {
        "demo_rc": proc.returncode,
        "services": services,
        "vehicle_stack": {
            "processes": stack,
            "rss_mb": round(sum(services[n]["rss_mb"] for n in stack), 1),
            "pss_mb": round(sum(services[n]["pss_mb"] for n in stack), 1),
        },
    }


async def run(args: argparse.Namespace) -> dict:
    names = [n.strip() for n in args.services.split(",") if n.strip()]
    doc: dict = {"python": sys.version.split()[0], "units": "MB = 10**6 bytes; s"}
    doc["baselines"] = await asyncio.to_thread(measure_baselines, args.repeat)
    doc["import"] = {}
    for name in names:
        doc["import"][name] = await asyncio.to_thread(measure_import, name, args.repeat)
    if args.live:
        doc["live"] = await asyncio.to_thread(measure_live, args.live_timeout_s)
    return doc


def print_table(doc: dict) -> None:
    print(f"python {doc['python']}  ({doc['units']})")
    print("baselines:")
    for label, row in doc["baselines"].items():
        print(f"  {label:<16} {row['s']:6.3f} s  {row['rss_mb']:6.1f} MB")
    print(f"{'service':<16} {'import s':>8} {'RSS MB':>7} {'modules':>7}  heavy modules loaded")
    for name, row in doc["import"].items():
        heavy = ", ".join(row["heavy"]) or "-"
        print(f"{name:<16} {row['import_s']:8.3f} {row['rss_mb']:7.1f} {row['modules']:7d}  {heavy}")
    live = doc.get("live")
    if live:
        print(f"live (demo exit {live['demo_rc']}): peak per process")
        for name, row in live["services"].items():
            print(f"  {name:<16} RSS {row['rss_mb']:6.1f} MB  PSS {row['pss_mb']:6.1f} MB")
        stack = live["vehicle_stack"]
        print(f"  vehicle stack ({len(stack['processes'])} processes): RSS {stack['rss_mb']:.1f} MB,"
              f" PSS {stack['pss_mb']:.1f} MB")
