"""The table of ``rowpilot`` sub-commands: name, module, one-line summary.

A leaf module (no imports of rowpilot): the CLI (rowpilot/cli.py) builds its
parser from it and imports a command's module only when that command runs; the
launcher (``rowpilot up``) reads the service names from it. A new command is one
line here; its module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Command:
    name: str
    module: str
    summary: str


COMMANDS: tuple[Command, ...] = (
    Command("gnss", "rowpilot.services.gnss.main", "GNSS NMEA reader: publishes gnss/fix and gnss/heading"),
    Command("ntrip", "rowpilot.services.ntrip.main", "NTRIP client: RTCM corrections on gnss/rtcm, state on gnss/corrections"),
    Command("rtcm-serial", "rowpilot.services.rtcm_serial.main",
            "RTCM corrections from a serial port (radio modem, base receiver) onto gnss/rtcm"),
    Command("compass", "rowpilot.services.compass.main", "compass reader (PNI TCM or NMEA): publishes compass/attitude"),
    Command("navigator", "rowpilot.services.navigator.main", "path plans and path tracking: nav/state, nav/steer_request"),
    Command("steering", "rowpilot.services.steering.main", "steering controller: steer/command at 50 Hz"),
    Command("bridge-can", "rowpilot.bridge.can_bridge", "Zenoh <-> CAN bridge to the wheeled steering ECU (0x005/0x006)"),
    Command("bridge-serial", "rowpilot.bridge.serial_bridge", "Zenoh <-> RS232 bridge to the tracked steering controller"),
    Command("bridge-isobus", "rowpilot.bridge.isobus_bridge",
            "Zenoh <-> ISOBUS guidance (ISO 11783-7 GSC/GMI) to a steer-ready tractor"),
    Command("supervisor", "rowpilot.services.supervisor.main", "mode switching and safety rules: supervisor/mode"),
    Command("router", "rowpilot.services.router", "Zenoh router for the vehicle IPC"),
    Command("sim", "rowpilot.sim.main", "real-time simulator: emulated devices on ptys and slcan"),
    Command("record", "rowpilot.services.recorder.record", "record rowpilot/** into MCAP"),
    Command("replay", "rowpilot.services.recorder.replay", "replay an MCAP recording onto Zenoh"),
    Command("report", "rowpilot.services.recorder.report", "paper-style report from an MCAP recording"),
    Command("monitor", "rowpilot.services.monitor.main", "live terminal dashboard of a vehicle"),
    Command("web", "rowpilot.services.web.server", "cab display in the browser: map, lightbar, engage (HTTP + WebSocket)"),
    Command("calibrate", "rowpilot.services.steering.calibrate", "wheel-angle sensor calibration procedure"),
    Command("nudge", "rowpilot.services.supervisor.nudge_cli", "shift the active line sideways (or return): supervisor/nudge"),
    Command("plan", "rowpilot.services.planner.main", "coverage plan from a field boundary: mission, GeoJSON, PNG, metrics"),
    Command("bench", "rowpilot.bench.main", "benchmarks (sensors, tracking, steering, safety, footprint)"),
    Command("demo", "rowpilot.demo.main", "simulated mission on the embedded default"),
    Command("up", "rowpilot.services.launcher.main", "launch the services a vehicle config names"),
)
BY_NAME: dict[str, Command] = {c.name: c for c in COMMANDS}
