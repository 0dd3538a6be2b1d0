"""Drawing the dashboard from a :class:`~services.monitor.state.VehicleSnapshot`.

Pure apart from rich: every function takes the snapshot and the time and returns
a renderable (or text); nothing here reads a clock, the bus or the terminal.
:func:`render_text` renders into a recording console of a given size so that
tests read the dashboard as plain text (no terminal needed).

The panels (docs/monitor.md): header (vehicle, reachable or not, data age),
mode (mode, why, grant, keys and the last engage reply), alarms (active and
latched), tracking (xte with a sparkline trend, heading error, segment), GNSS
and heading, steering (commanded vs measured wheel angle, torque, current,
temperature), services (liveliness and their own rates), streams (rates seen
by this monitor) and an ASCII mini-map of the plan and the track.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from rich.console import Console, ConsoleOptions, Group, RenderResult
from rich.layout import Layout
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import Signal
from rowpilot.services.monitor.state import EngageOutcome, VehicleSnapshot, quality_name

SPARK_LEVELS: Final = "▁▂▃▄▅▆▇█"
MARK_ALIVE: Final = "✔"
MARK_DEAD: Final = "✘"
MAP_PLAN: Final = "."
MAP_TURN: Final = ":"
MAP_TRACK: Final = "o"
MAP_VEHICLE_UNKNOWN: Final = "@"
# Terminal cells are about twice as tall as wide: one row spans two columns' metres.
CELL_ASPECT: Final = 2.0
# The lag shown compares the vehicle's stamp with this machine's clock: below
# this much negative, the clocks disagree and the figure means nothing.
CLOCK_SLACK_S: Final = 0.05


@dataclass(frozen=True)
class DashboardView:
    """What the shell adds to the vehicle's state: the link, keys and engage status."""

    endpoint: str = ""
    connected: bool = True
    interactive: bool = False  # a live dashboard (keys shown) rather than a one-off print
    keys_enabled: bool = False
    keys_note: str = ""  # why the engage keys are off ("read-only", "not permitted")
    engage_pending: m.Mode | None = None
    last_engage: EngageOutcome | None = None
    inbox_drops: int = 0  # samples the monitor's inboxes dropped (it showed newer ones)
    log_lines: tuple[str, ...] = ()


# -- small pieces ------------------------------------------------------------------------


def sparkline(values: Sequence[float], width: int) -> str:
    """The last ``width`` values as block characters, symmetric about zero so that
    the middle level is "on the line" and the sign of xte stays visible."""
    if width < 1 or not values:
        return ""
    tail = list(values)[-width:]
    span = max(abs(v) for v in tail)
    if span <= 0.0:
        return SPARK_LEVELS[len(SPARK_LEVELS) // 2] * len(tail)
    top = len(SPARK_LEVELS) - 1
    return "".join(SPARK_LEVELS[round((v + span) / (2.0 * span) * top)] for v in tail)


def heading_arrow(heading_deg: float | None) -> str:
    """The vehicle's map mark: an arrow for the nearest of N/E/S/W (headings are
    clockwise from north, docs/design.md)."""
    if heading_deg is None:
        return MAP_VEHICLE_UNKNOWN
    return "^>v<"[round((heading_deg % 360.0) / 90.0) % 4]


def ascii_map(segments: Sequence[tuple[str, Sequence[tuple[float, float]]]],
              track: Sequence[tuple[float, float]], position: tuple[float, float] | None,
              heading_deg: float | None, width: int, height: int) -> tuple[list[str], float | None]:
    """Plan (``.`` rows, ``:`` turns), track (``o``) and the vehicle (arrow) on a
    ``width`` x ``height`` grid, north up, scaled to fit. Returns the lines and
    the scale (metres per column; None when there is nothing to draw)."""
    width, height = max(width, 1), max(height, 1)
    points = [p for _, pts in segments for p in pts] + list(track)
    if position is not None:
        points.append(position)
    if not points:
        return [" " * width for _ in range(height)], None
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    scale = max((x1 - x0) / max(width - 1, 1), (y1 - y0) / (CELL_ASPECT * max(height - 1, 1)), 1e-3)
    # Centre the drawing in the grid.
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    grid = [[" "] * width for _ in range(height)]

    def cell(x: float, y: float) -> tuple[int, int] | None:
        col = round((width - 1) / 2.0 + (x - cx) / scale)
        row = round((height - 1) / 2.0 - (y - cy) / (CELL_ASPECT * scale))
        return (row, col) if 0 <= row < height and 0 <= col < width else None

    def put(x: float, y: float, char: str) -> None:
        rc = cell(x, y)
        if rc is not None:
            grid[rc[0]][rc[1]] = char

    for kind, pts in segments:
        char = MAP_TURN if kind == "turn" else MAP_PLAN
        for a, b in zip(pts, pts[1:]):
            steps = max(1, math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / (scale * 0.5)))
            for i in range(steps + 1):
                f = i / steps
                put(a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, char)
        if len(pts) == 1:
            put(pts[0][0], pts[0][1], char)
    for x, y in track:
        put(x, y, MAP_TRACK)
    if position is not None:
        put(position[0], position[1], heading_arrow(heading_deg))
    return ["".join(row) for row in grid], scale


class MapView:
    """The mini-map, drawn at whatever size its layout region has."""

    def __init__(self, snapshot: VehicleSnapshot, now: float) -> None:
        self._snapshot = snapshot
        self._now = now

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        snap = self._snapshot
        plan = snap.plan
        segments = [(seg.kind, seg.points) for seg in plan.segments] if plan is not None else []
        fix = snap.fix
        position = (fix.east_m, fix.north_m) if fix and fix.east_m is not None and fix.north_m is not None \
            else None
        heading = snap.heading(self._now)
        height = (options.height or 12) - 1  # one line for the legend
        lines, scale = ascii_map(segments, list(snap.track), position, heading[0] if heading else None,
                                 options.max_width, max(height, 1))
        for line in lines:
            yield Text(line, style="green", no_wrap=True, overflow="crop")
        if scale is None:
            yield Text("no plan or track yet", style="dim")
        else:
            yield Text(f"{MAP_PLAN} row {MAP_TURN} turn {MAP_TRACK} track  1 col = {_metres(scale)}",
                       style="dim", no_wrap=True, overflow="crop")


def _metres(value: float) -> str:
    return f"{value:.2f} m" if value < 10 else f"{value:.0f} m"


def _age(age_s: float | None) -> str:
    if age_s is None:
        return "never"
    if age_s < 10.0:
        return f"{age_s:.2f} s"
    return f"{age_s:.0f} s"


def _num(value: float | None, fmt: str, unit: str = "") -> str:
    return "—" if value is None else f"{value:{fmt}}{unit}"


def _age_style(snap: VehicleSnapshot, signal: Signal, now: float) -> str:
    return "red" if snap.stale(signal, now) else ""


# -- panels ------------------------------------------------------------------------------


def header(snap: VehicleSnapshot | None, now: float, view: DashboardView) -> Text:
    """Vehicle, reachable or not (in words), the data's age and the link."""
    text = Text("rowpilot monitor", style="bold")
    if snap is None:
        text.append("  ·  waiting: no vehicle seen yet", style="yellow")
    else:
        text.append(f"  ·  vehicle {snap.vehicle}  ·  ")
        silence = snap.silence_s(now)
        if not view.connected:
            text.append("UNREACHABLE: router not connected", style="bold white on red")
        elif silence is None:
            text.append("UNREACHABLE: nothing received yet", style="bold white on red")
        elif not snap.reachable(now):
            text.append(f"UNREACHABLE: nothing for {_age(silence)}", style="bold white on red")
        else:
            text.append("reachable", style="bold green")
            lag = snap.lag_s(now)
            text.append(f"  ·  data {_age(silence)} old")
            if lag is not None and lag >= -CLOCK_SLACK_S:
                text.append(f"  ·  mode lag {max(lag, 0.0) * 1000.0:.0f} ms")
            elif lag is not None:  # the vehicle's clock is ahead of this one's
                text.append("  ·  mode lag n/a (clocks differ)", style="dim")
    if view.endpoint:
        text.append(f"\nrouter {view.endpoint}", style="dim")
        if not view.connected:
            text.append(" (connecting…)", style="yellow")
    if view.inbox_drops:
        text.append(f"  ·  skipped {view.inbox_drops} stale samples (showing the newest)", style="dim")
    return text


def mode_panel(snap: VehicleSnapshot, now: float, view: DashboardView) -> Panel:
    mode = snap.mode
    body = Text()
    if mode is None:
        body.append("MODE —", style="bold")
        body.append("  no supervisor/mode received", style="dim")
    else:
        style = "bold black on green" if mode.mode is m.Mode.AUTO else "bold black on yellow"
        body.append(f" {mode.mode.value.upper()} ", style=style)
        body.append(f"  {mode.reason or '(no reason given)'}")
        body.append("\n")
        if mode.grant_until is not None:
            body.append(f"grant {(mode.grant_until - mode.stamp) * 1000.0:.0f} ms  ·  ")
        body.append(f"seq {mode.seq}  ·  age ")
        body.append(_age(snap.age_s(Signal.SUPERVISOR_MODE, now)),
                    style=_age_style(snap, Signal.SUPERVISOR_MODE, now))
    if view.interactive:
        body.append("\n")
        if view.keys_enabled:
            body.append("[e] engage  [d] disengage  ", style="bold cyan")
        elif view.keys_note:
            body.append(f"engage keys off: {view.keys_note}  ", style="dim")
        body.append("[tab] next vehicle  [q] quit", style="cyan")
    if view.engage_pending is not None:
        verb = "engage" if view.engage_pending is m.Mode.AUTO else "disengage"
        body.append(f"\n{verb} requested, waiting for the supervisor…", style="yellow")
    elif view.last_engage is not None:
        outcome = view.last_engage
        style = "green" if outcome.accepted else "red"
        body.append(f"\n{outcome.text()}", style=style)
    return Panel(body, title="Mode", title_align="left")


def alarms_panel(snap: VehicleSnapshot, now: float) -> Panel:
    if not snap.alarms:
        return Panel(Text("no alarms", style="green"), title="Alarms", title_align="left")
    table = Table.grid(padding=(0, 1))
    for alarm in sorted(snap.alarms.values(), key=lambda a: (not a.active, a.code)):
        style = "bold red" if alarm.active else "yellow"
        table.add_row(Text(alarm.state, style=style), Text(alarm.code, style="bold"),
                      Text(alarm.severity), Text(alarm.message, overflow="ellipsis", no_wrap=True))
    latched = sum(1 for a in snap.alarms.values() if a.latched and not a.active)
    title = f"Alarms ({len(snap.alarms)}{f', {latched} latched' if latched else ''})"
    return Panel(table, title=title, title_align="left", border_style="red")


def events_panel(snap: VehicleSnapshot, now: float) -> Panel:
    if not snap.events:
        return Panel(Text("no events yet", style="dim"), title="Events", title_align="left")
    lines = [Text(f"{_age(now - e.received):>7} ago  {e.source}: {e.text}", no_wrap=True, overflow="ellipsis")
             for e in reversed(snap.events)]
    return Panel(Group(*lines), title="Events", title_align="left")


def tracking_panel(snap: VehicleSnapshot, now: float, trend_width: int = 30) -> Panel:
    nav = snap.nav
    body = Text()
    if nav is None:
        body.append("no nav/state received", style="dim")
        return Panel(body, title="Tracking", title_align="left")
    body.append("xte ", style="bold")
    body.append(f"{nav.xte_m:+.3f} m", style="bold")
    body.append("  ")
    trend = list(snap.xte_trend)
    body.append(sparkline(trend, trend_width), style="cyan")
    if trend:
        body.append(f"  ±{max(abs(v) for v in trend[-trend_width:]):.2f} m", style="dim")
    body.append(f"\nheading error {nav.heading_error_deg:+.1f}°  ·  speed {_num(nav.speed_mps, '.2f', ' m/s')}")
    body.append("  ·  age ")
    body.append(_age(snap.age_s(Signal.NAV_STATE, now)), style=_age_style(snap, Signal.NAV_STATE, now))
    row = f"  ·  row {nav.row}" if nav.row is not None else ""
    kind = f" ({nav.segment_kind})" if nav.segment_kind else ""
    body.append(f"\nsegment {nav.segment}{kind}{row}  ·  progress {nav.progress * 100.0:.0f}%")
    if nav.distance_to_turn_m is not None:
        body.append(f"  ·  {nav.distance_to_turn_m:.1f} m to turn")
    state = "done" if nav.done else ("ready" if nav.ready else "not ready")
    body.append(f"\n{state}", style="green" if nav.ready and not nav.done else "yellow")
    if nav.reason:
        body.append(f": {nav.reason}")
    if nav.controller:
        body.append(f"  ·  {nav.controller}", style="dim")
    return Panel(body, title="Tracking", title_align="left")


def gnss_panel(snap: VehicleSnapshot, now: float) -> Panel:
    fix = snap.fix
    body = Text()
    if fix is None:
        body.append("no gnss/fix received", style="dim")
    else:
        good = fix.quality == m.GgaFixQuality.RTK_FIXED
        body.append(quality_name(fix.quality), style="bold green" if good else "bold yellow")
        body.append(f" ({fix.quality})  ·  {fix.sats} sats  ·  hdop {_num(fix.hdop, '.1f')}  ·  age ")
        body.append(_age(snap.age_s(Signal.GNSS_FIX, now)), style=_age_style(snap, Signal.GNSS_FIX, now))
        if fix.diff_age_s is not None:
            body.append(f"  ·  corr {fix.diff_age_s:.1f} s")
        if fix.east_m is not None and fix.north_m is not None:
            body.append(f"\nE {fix.east_m:.2f} m  N {fix.north_m:.2f} m")
        else:
            body.append(f"\n{fix.lat_deg:.7f}, {fix.lon_deg:.7f} (no local origin yet)")
    heading = snap.heading(now)
    body.append("\nheading ")
    body.append("—" if heading is None else f"{heading[0]:.1f}° ({heading[1]})")
    return Panel(body, title="GNSS / heading", title_align="left")


def steering_panel(snap: VehicleSnapshot, now: float) -> Panel:
    status, command, request = snap.steer_status, snap.steer_command, snap.steer_request
    table = Table.grid(padding=(0, 2))
    table.add_row(
        Text(f"cmd {_num(command.target_angle_deg if command else None, '+.1f', '°')}", style="bold"),
        Text(f"meas {_num(status.wheel_angle_deg if status else None, '+.1f', '°')}", style="bold"),
        Text(f"req {_num(request.angle_deg if request else None, '+.1f', '°')} (bicycle)", style="dim"),
    )
    if status is None:
        table.add_row(Text("no steer/status received", style="dim"))
        return Panel(table, title="Steering", title_align="left")
    table.add_row(Text(f"torque {_num(status.torque_mv, '.0f', ' mV')}"),
                  Text(f"current {_num(status.motor_current_a, '.1f', ' A')}"),
                  Text(f"temp {_num(status.board_temp_c, '.0f', ' °C')}"))
    faults = ", ".join(status.faults) if status.faults else "no faults"
    table.add_row(Text(f"ECU {status.mode.value}"),
                  Text("link ok" if status.link_ok else "LINK DOWN", style="" if status.link_ok else "bold red"),
                  Text(faults, style="red" if status.faults else "green"))
    extra = []
    if status.supply_v is not None:
        extra.append(f"supply {status.supply_v:.1f} V")
    if status.valve_direction is not None:
        extra.append(f"valve {status.valve_direction.value} {_num(status.valve_flow_pct, '.0f', '%')}")
    if status.air_pressure_mpa is not None:
        extra.append(f"air {status.air_pressure_mpa:.2f} MPa")
    age = Text(f"age {_age(snap.age_s(Signal.STEER_STATUS, now))}", style=_age_style(snap, Signal.STEER_STATUS, now))
    table.add_row(Text("  ·  ".join(extra)), age)
    return Panel(table, title="Steering", title_align="left")


def services_panel(snap: VehicleSnapshot, now: float) -> Panel:
    services = snap.services(now)
    if not services:
        return Panel(Text("no health/* tokens seen", style="dim"), title="Services", title_align="left")
    table = Table.grid(padding=(0, 1))
    for svc in services:
        mark = Text(MARK_ALIVE if svc.alive else MARK_DEAD, style="bold green" if svc.alive else "bold red")
        diag = svc.diag
        if diag is None:
            table.add_row(mark, Text(svc.name), Text("up" if svc.alive else "down"), Text(""))
            continue
        rates = "  ".join(f"{k} {v:.0f}" for k, v in sorted(diag.rates_hz.items())[:3])
        status_style = "" if diag.status == "ok" else "yellow"
        table.add_row(mark, Text(svc.name), Text(diag.status, style=status_style),
                      Text(rates, style="dim", no_wrap=True, overflow="ellipsis"))
    alive = sum(1 for s in services if s.alive)
    return Panel(table, title=f"Services ({alive}/{len(services)} alive)", title_align="left")


def streams_panel(snap: VehicleSnapshot, now: float) -> Panel:
    rates = snap.rates_hz(now)
    if not rates:
        return Panel(Text("nothing received", style="dim"), title="Streams here", title_align="left")
    table = Table.grid(padding=(0, 1))
    table.add_column(no_wrap=True)
    table.add_column(justify="right")
    table.add_column(justify="right")
    for path, hz in rates.items():
        age = snap.arrival_age_s(path, now)
        stale = age is None or age > snap.params.stale_after_s
        table.add_row(path, f"{hz:.1f} Hz", Text(_age(age), style="red" if stale else "dim"))
    errors = sum(snap.decode_errors.values())
    title = "Streams here" + (f" ({errors} bad)" if errors else "")
    return Panel(table, title=title, title_align="left")


def fleet_table(vehicles: Sequence[VehicleSnapshot], selected: str | None, now: float) -> Panel:
    table = Table(expand=True, box=None, padding=(0, 1))
    for column in ("", "vehicle", "link", "mode", "xte", "gnss", "alarms", "services"):
        table.add_column(column)
    for snap in vehicles:
        mode = snap.mode
        fix = snap.fix
        nav = snap.nav
        alive = snap.services_alive()
        active = sum(1 for a in snap.alarms.values() if a.active)
        table.add_row(
            ">" if snap.vehicle == selected else "",
            snap.vehicle,
            Text("ok", style="green") if snap.reachable(now) else Text("UNREACHABLE", style="bold red"),
            mode.mode.value if mode else "—",
            f"{nav.xte_m:+.3f} m" if nav else "—",
            quality_name(fix.quality) if fix else "—",
            f"{active} active / {len(snap.alarms)}",
            f"{sum(alive.values())}/{len(alive)}",
        )
    return Panel(table, title=f"Vehicles ({len(vehicles)})", title_align="left")


# -- the whole dashboard -----------------------------------------------------------------


def render_dashboard(snap: VehicleSnapshot | None, now: float, view: DashboardView | None = None,
                     fleet: Sequence[VehicleSnapshot] = ()) -> Layout:
    """The full-screen layout: ``snap`` in detail, ``fleet`` (if more than one
    vehicle) as a table on top."""
    view = view or DashboardView()
    root = Layout(name="root")
    parts = [Layout(Panel(header(snap, now, view)), name="header", size=4)]
    if len(fleet) > 1:
        parts.append(Layout(fleet_table(fleet, snap.vehicle if snap else None, now), name="fleet",
                            size=len(fleet) + 3))
    if snap is None:
        parts.append(Layout(Panel(Text("waiting for rowpilot/** data…", style="dim")), name="body"))
        root.split_column(*parts)
        return root
    body = Layout(name="body")
    parts.append(body)
    if view.log_lines:
        parts.append(Layout(Panel(Text("\n".join(view.log_lines[-2:]), style="dim")), name="log", size=4))
    root.split_column(*parts)
    left, right = Layout(name="left"), Layout(name="right")
    body.split_row(left, right)
    n_alarms = len(snap.alarms)
    left.split_column(
        Layout(mode_panel(snap, now, view), name="mode", size=6),
        Layout(tracking_panel(snap, now), name="tracking", size=7),
        Layout(steering_panel(snap, now), name="steering", size=6),
        Layout(alarms_panel(snap, now), name="alarms", size=max(3, n_alarms + 2)),
        Layout(events_panel(snap, now), name="events", minimum_size=3),
    )
    n_services = max(1, len(snap.services(now)))
    n_streams = max(1, len(snap.rates_hz(now)))
    right.split_column(
        Layout(gnss_panel(snap, now), name="gnss", size=5),
        Layout(services_panel(snap, now), name="services", size=n_services + 2),
        Layout(streams_panel(snap, now), name="streams", size=n_streams + 2),
        Layout(Panel(MapView(snap, now), title="Map", title_align="left"), name="map", minimum_size=5),
    )
    return root


def render_text(snapshot: VehicleSnapshot | None, width: int = 120, height: int = 48, *,
                now: float | None = None, view: DashboardView | None = None,
                fleet: Sequence[VehicleSnapshot] = ()) -> str:
    """The dashboard as plain text ``width`` x ``height`` (for tests and ``--once``).

    ``now`` defaults to the snapshot's own clock (the latest time it was given).
    """
    if now is None:
        now = snapshot.clock if snapshot is not None else 0.0
    console = Console(record=True, width=width, height=height, file=io.StringIO(), color_system=None,
                      force_terminal=False, legacy_windows=False)
    console.print(render_dashboard(snapshot, now, view, fleet))
    return console.export_text()
