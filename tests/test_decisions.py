"""One scenario, two ways: the lockstep simulator and the real processes make the
same decisions.

The demo's tracked mission (two 8 m rows and a pivot turn at 2 km/h) with a GNSS
fault on the second row (GGA quality 1 for 2 s, then RTK fixed again) runs once
through ``rowpilot demo`` (router, simulator and every service as processes on
loopback Zenoh; the demo's operator engages and re-engages through
``supervisor/engage``) and once in the lockstep simulator with an operator that
does the same. The decisions must agree event by event: the navigator's segment
switches (nav/events from the first row on) and the supervisor's mode changes
(engaged, the trip and its alarm code, re-engaged, the trip at the end of the
mission). Times differ (the processes start at their own pace); the sequence may not.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest

from rowpilot.demo.scenario import DemoScenario, vehicle_toml
from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal, parse_key
from rowpilot.protocol.messages import GgaFixQuality, NavEventKind, VehicleKind
from rowpilot.services.navigator.plans import plan_field
from rowpilot.services.recorder.mcapio import RecordingReader
from rowpilot.services.runtime.config import vehicle_config_from_dict
from rowpilot.sim.lockstep import (
    LockstepSettings,
    Operator,
    navigator_decision,
    run_lockstep,
    supervisor_decision,
)

from conftest import free_port

ROWS, ROW_LENGTH_M, SPEED_KMH = 2, 8.0, 2.0
FAULT_ROW, FAULT_QUALITY, FAULT_S = 1, int(GgaFixQuality.GPS), 2.0


class _FaultOperator(Operator):
    """The demo operator's policy, with the demo's ``--gnss-fault`` on a row."""

    def __init__(self) -> None:
        super().__init__(engage_after_s=0.5, retry_s=1.0)
        self._until: float | None = None

    def on_nav_event(self, run, event, now) -> None:
        if event.kind is NavEventKind.ROW_STARTED and event.row == FAULT_ROW and self._until is None:
            run.set_gnss_quality(FAULT_QUALITY)
            self._until = now + FAULT_S

    def on_tick(self, run, now: float) -> None:
        if self._until is not None and now >= self._until:
            run.set_gnss_quality(int(GgaFixQuality.RTK_FIXED))
            self._until = float("inf")


def _sequence(records) -> tuple[list[tuple], list[tuple]]:
    nav = [(d.what, d.row) for d in records if d.source == "navigator"]
    first_row = next(i for i, (what, _) in enumerate(nav) if what == NavEventKind.ROW_STARTED.value)
    sup = [(d.what, d.code) for d in records if d.source == "supervisor"]
    return nav[first_row:], sup


def _lockstep() -> tuple[list[tuple], list[tuple]]:
    scenario = DemoScenario.default(VehicleKind.TRACKED, ROWS, ROW_LENGTH_M, SPEED_KMH)
    devices = {"gnss": "/dev/null", "compass": "/dev/null", "steering": "/dev/null"}
    cfg = vehicle_config_from_dict(tomllib.loads(vehicle_toml(scenario, "lockstep", "tcp/127.0.0.1:1", devices,
                                                              "events.jsonl", "mission.json")))
    east, north, _heading = scenario.start()
    settings = LockstepSettings(kind=VehicleKind.TRACKED, controller=cfg.navigator.controller,
                                speed_kmh=SPEED_KMH, seed=1, start_left_m=-east, start_behind_m=-north)
    result = run_lockstep(plan_field(scenario.plan_params()), settings, cfg, operator=_FaultOperator())
    assert result.completed
    return _sequence(result.decisions)


def _processes(out) -> tuple[list[tuple], list[tuple]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(
        [sys.executable, "-m", "rowpilot", "demo", "--plain", "--out", str(out), "--listen", endpoint,
         "--rows", str(ROWS), "--row-length-m", str(ROW_LENGTH_M), "--speed-kmh", str(SPEED_KMH),
         "--gnss-fault", f"{FAULT_ROW}:{FAULT_QUALITY}:{FAULT_S}", "--timeout-s", "200"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    records = []
    last_seq = None
    for rec in RecordingReader(out / "demo.mcap"):
        signal_ = parse_key(rec.key).known
        t_s = rec.log_time_ns / 1e9
        if signal_ is Signal.NAV_EVENTS:
            records.append(navigator_decision(t_s, m.decode(rec.payload, m.NavEvent, rec.key)))
        elif signal_ is Signal.SUPERVISOR_MODE:
            mode = m.decode(rec.payload, m.SupervisorMode, rec.key)
            if mode.seq != last_seq:  # supervisor/mode is refreshed at 50 Hz; seq counts changes
                if last_seq is not None:
                    records.append(supervisor_decision(t_s, mode))
                last_seq = mode.seq
    records.sort(key=lambda d: d.t_s)
    return _sequence(records)


@pytest.mark.integration
def test_lockstep_and_processes_decide_alike(tmp_path):
    lock_nav, lock_sup = _lockstep()
    proc_nav, proc_sup = _processes(tmp_path / "demo")
    # The scenario did what it is for: engage, a trip on the fault, re-engage, the end.
    assert lock_sup == [("auto", "engaged"), ("manual", "GNSS_NOT_RTK_FIXED"), ("auto", "engaged"),
                        ("manual", "NAV_NOT_READY")], lock_sup
    assert proc_nav == lock_nav
    assert proc_sup == lock_sup
