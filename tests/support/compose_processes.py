"""The compose simulation's commands as plain processes: the baseline for the
figures of docs/containers.md (mission time in containers vs as processes).

    .venv/bin/python tests/support/compose_processes.py [tracked|wheeled]

Every service of deploy/docker-compose.yml (plus the laptop overlay's tls
listener) runs as a local process with the container paths and the router's
address mapped to this machine as tests/test_deploy.py does; the laptop engages
through supervisor/engage over tls, with the same operator as
tests/test_compose_docker.py, and the mission runs to complete. Prints one JSON
line: start to engaged, mission time, unplanned trips.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS))

import json5  # noqa: E402

from conftest import REPO, free_port  # noqa: E402
from test_compose_docker import TRACKED, WHEELED, Laptop, Profile  # noqa: E402
from test_deploy import Localizer, command_argv, compose_config  # noqa: E402


class _CertsLocalizer(Localizer):
    def __init__(self, root: Path, port: int, spare_port: int, certs: Path) -> None:
        self.certs = certs
        super().__init__(root, port, spare_port)

    @property
    def prefixes(self) -> dict[str, str]:
        return {"/etc/rowpilot/zenoh/certs": str(self.certs), **super().prefixes}


def run(profile: Profile) -> dict:
    exe = shutil.which("docker-compose")
    assert exe, "docker-compose is needed to read the compose file"
    tmp = Path(tempfile.mkdtemp(prefix="rp-compose-processes-"))
    procs: list[subprocess.Popen] = []
    try:
        tls_port = free_port()
        subprocess.run(["bash", str(REPO / "deploy" / "make-sim-certs.sh"), str(tmp / "certs"), str(tls_port)],
                       check=True, capture_output=True, timeout=120)
        loc = _CertsLocalizer(tmp / "root", free_port(), tls_port, tmp / "certs")
        shutil.copy(REPO / "deploy" / "missions" / profile.mission, loc.root / "missions" / profile.mission)
        config = compose_config(exe, ROWPILOT_VEHICLE=profile.vehicle_file, ROWPILOT_MISSION=profile.mission,
                                ROWPILOT_SPEED_KMH=f"{profile.speed_kmh:g}")
        t_start = time.time()
        for name in profile.services:
            argv = command_argv(config["services"][name]["command"])
            if name == "router":
                argv += ["--listen", "tls/0.0.0.0:7448"]  # deploy/docker-compose.laptop.yml
            with open(tmp / f"{name}.log", "w") as log:
                procs.append(subprocess.Popen([sys.executable, "-m", "rowpilot", *loc.argv(argv)[1:]], cwd=REPO,
                                              stdout=subprocess.DEVNULL, stderr=log, start_new_session=True))
        doc = json5.loads((tmp / "certs" / "laptop-client.json5").read_text())
        deadline = time.monotonic() + 60.0
        while True:  # the router may not listen yet
            try:
                laptop = Laptop(doc, profile.vehicle_id)
                break
            except Exception:
                assert time.monotonic() < deadline, "the router never answered"
                time.sleep(0.5)
        try:
            engaged = laptop.engage(timeout_s=120.0)
            deadline = time.monotonic() + profile.mission_timeout_s
            while laptop.done_at is None:
                assert time.monotonic() < deadline, f"mission not complete (last reply: {laptop.last_reply})"
                assert all(p.poll() is None for p in procs), "a service exited"
                time.sleep(0.2)
            trips = [r for st, _rx, r in laptop.switches_out_of_auto(engaged) if st < laptop.done_at]
            return {"vehicle": profile.vehicle_file, "as": "processes",
                    "start_to_engaged_s": round(engaged - t_start, 1),
                    "mission_s": round(laptop.done_at - engaged, 1), "unplanned_trips": len(trips),
                    "engagements": len(laptop.accepted), "load_avg_1min": os.getloadavg()[0]}
        finally:
            laptop.close()
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else "tracked"
    print(json.dumps(run({"tracked": TRACKED, "wheeled": WHEELED}[which])))
