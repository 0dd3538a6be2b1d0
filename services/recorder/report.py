"""``rowpilot report FILE.mcap [--out DIR]``: the paper-style results of a run.

Writes into DIR (default ``<FILE>-report/`` next to the file):

- ``report.json``: per-row signed lateral error figures (n, max, min, mean, std,
  max and mean of the absolute value, rms), all rows together, whether the
  mission completed, distance, duration, the mode/alarm/event timeline, message
  counts and where the figures came from;
- ``report.md``: a Markdown summary with the table, linking the figures;
- PNG figures: plan vs track, lateral error over distance, its histogram,
  steering command vs measured, the mode and alarm timeline.

The numbers come from :mod:`services.recorder.analysis` (the demo prints its
table with the same functions). Plots use matplotlib's Agg canvas through the
object API (no pyplot, no global backend switch, no screen needed).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Iterator, Mapping

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.services.recorder.analysis import ModeChange, Record, RowTable, RunAnalysis, analyse, decode_record
from rowpilot.services.recorder.mcapio import RecordedMessage, RecordingError, RecordingReader
from rowpilot.services.runtime.service import setup_logging

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_INPUT = 2
MARKDOWN_NAME = "report.md"
JSON_NAME = "report.json"
# name -> (file, title)
FIGURES: dict[str, tuple[str, str]] = {
    "plan_vs_track": ("plan_vs_track.png", "Plan and track"),
    "xte_distance": ("xte_distance.png", "Lateral error over distance"),
    "xte_histogram": ("xte_histogram.png", "Lateral error histogram (rows)"),
    "steering": ("steering.png", "Steering: commanded vs measured"),
    "timeline": ("timeline.png", "Mode, alarms and events"),
}
MAX_TIMELINE_LINES = 200
FIG_DPI = 110


@dataclass(frozen=True)
class ReportSummary:
    out_dir: Path
    markdown: Path
    json: Path
    figures: tuple[Path, ...]
    table: RowTable
    mission_complete: bool


# -- command ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="recording to report on")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="output directory (default: <FILE>-report next to the file)")
    parser.add_argument("--no-figures", action="store_true",
                        help="write report.json and report.md only (quick, no plotting)")


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    path = Path(args.file)
    out_dir = Path(args.out) if args.out else path.with_name(f"{path.stem}-report")
    try:
        summary = report_recording(path, out_dir, vehicle=args.vehicle, figures=not args.no_figures)
    except RecordingError as err:
        log.error("%s", err)
        return EXIT_INPUT
    log.info("wrote %s (%d rows, mission %s)", summary.markdown, len(summary.table.rows),
             "complete" if summary.mission_complete else "not complete")
    return EXIT_OK


def decoded_records(messages: Iterable[RecordedMessage],
                    decode_errors: collections.Counter[str]) -> Iterator[Record]:
    """``(key, decoded message)`` of the recorded messages rowpilot types; payloads
    that do not decode are counted per key in ``decode_errors`` and left out."""
    for msg in messages:
        try:
            decoded = decode_record(msg.key, msg.payload)
        except MessageDecodeError:
            decode_errors[msg.key] += 1
            continue
        if decoded is not None:
            yield msg.key, decoded


def report_recording(path: Path, out_dir: Path, *, vehicle: str | None = None,
                     figures: bool = True) -> ReportSummary:
    """Read a recording and write its report; ``vehicle``: only that vehicle's keys."""
    reader = RecordingReader(path)
    decode_errors: collections.Counter[str] = collections.Counter()
    messages = 0

    def counted() -> Iterator[RecordedMessage]:
        nonlocal messages
        for msg in reader:
            messages += 1
            yield msg

    analysis = analyse(decoded_records(counted(), decode_errors), vehicle=vehicle)
    if decode_errors:
        log.warning("%d recorded payloads did not decode (left out): %s",
                    sum(decode_errors.values()), dict(decode_errors))
    source = {
        "file": str(path),
        "complete": reader.complete,
        "truncated": reader.truncated,
        "metadata": dict(reader.metadata),
        "messages": messages,
        "decode_errors": dict(decode_errors),
    }
    return write_analysis(analysis, out_dir, source=source, figures=figures)


def write_report(records: Iterable[Record], out_dir: str | Path, *, vehicle: str | None = None,
                 source: Mapping[str, object] | None = None, figures: bool = True) -> ReportSummary:
    """Analyse ``(key, decoded message)`` pairs and write the report into ``out_dir``."""
    return write_analysis(analyse(records, vehicle=vehicle), Path(out_dir), source=source, figures=figures)


def write_analysis(analysis: RunAnalysis, out_dir: Path, *, source: Mapping[str, object] | None = None,
                   figures: bool = True) -> ReportSummary:
    out_dir.mkdir(parents=True, exist_ok=True)
    drawn = tuple(_draw(name, analysis, out_dir / file) for name, (file, _t) in FIGURES.items()) if figures else ()
    doc = report_document(analysis, source or {}, figures=figures)
    json_path = out_dir / JSON_NAME
    json_path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    md_path = out_dir / MARKDOWN_NAME
    md_path.write_text(report_markdown(analysis, source or {}, figures=figures), encoding="utf-8")
    return ReportSummary(out_dir=out_dir, markdown=md_path, json=json_path, figures=drawn,
                         table=analysis.table, mission_complete=analysis.mission_complete)


# -- documents -------------------------------------------------------------------------------


def _duration_s(a: RunAnalysis) -> float:
    if a.first_stamp_s is None or a.last_stamp_s is None:
        return 0.0
    return a.last_stamp_s - a.first_stamp_s


def _rel(a: RunAnalysis, stamp_s: float) -> float:
    return stamp_s - (a.first_stamp_s or 0.0)


def timeline_entries(a: RunAnalysis) -> list[dict[str, object]]:
    """Mode changes, alarm changes and navigator events, in time order."""
    entries: list[dict[str, object]] = []
    for change in a.modes:
        entries.append({"t_s": _rel(a, change.stamp_s), "what": "mode", "mode": change.mode.value,
                        "reason": change.reason})
    for change in a.ecu_modes:
        entries.append({"t_s": _rel(a, change.stamp_s), "what": "ecu_mode", "mode": change.mode.value})
    for alarm in a.alarms:
        entries.append({"t_s": _rel(a, alarm.stamp_s), "what": "alarm", "code": alarm.code,
                        "severity": alarm.severity.value, "active": alarm.active, "message": alarm.message})
    for event in a.events:
        entries.append({"t_s": _rel(a, event.stamp_s), "what": "nav_event", "kind": event.kind.value,
                        "row": event.row, "detail": event.detail})
    entries.sort(key=lambda e: float(e["t_s"]))  # type: ignore[arg-type]
    return entries


def report_document(a: RunAnalysis, source: Mapping[str, object], *, figures: bool = True) -> dict[str, object]:
    """The content of report.json."""
    table = a.table.as_dict()
    return {
        "rows": table["rows"],
        "overall": table["overall"],
        "mission_complete": a.mission_complete,
        "distance_m": a.distance_m,
        "duration_s": _duration_s(a),
        "start_stamp_s": a.first_stamp_s,
        "timeline": timeline_entries(a),
        "counts": dict(sorted(a.counts.items())),
        "figures": {name: file for name, (file, _title) in FIGURES.items()} if figures else {},
        "source": dict(source),
    }


def _timeline_line(entry: Mapping[str, object]) -> str:
    t = f"t = {float(entry['t_s']):8.2f} s"  # type: ignore[arg-type]
    what = entry["what"]
    if what == "mode":
        reason = f" ({entry['reason']})" if entry.get("reason") else ""
        return f"{t}: supervisor {entry['mode']}{reason}"
    if what == "ecu_mode":
        return f"{t}: ECU reports {entry['mode']}"
    if what == "alarm":
        state = "raised" if entry["active"] else "cleared"
        return f"{t}: alarm {entry['code']} ({entry['severity']}) {state}: {entry['message']}"
    row = f" row {entry['row']}" if entry.get("row") is not None else ""
    return f"{t}: {entry['kind']}{row}"


def report_markdown(a: RunAnalysis, source: Mapping[str, object], *, figures: bool = True) -> str:
    meta = source.get("metadata") or {}
    assert isinstance(meta, Mapping)
    lines = ["# rowpilot run report", ""]
    if source.get("file"):
        state = "complete" if source.get("complete") else "no footer: the recorder was killed"
        lines += [f"Recording: `{source['file']}` ({state}); vehicle `{meta.get('vehicle', '?')}`, "
                  f"started {meta.get('start_time', '?')}, rowpilot {meta.get('rowpilot_version', '?')}.", ""]
    lines += [
        f"- Mission complete: **{'yes' if a.mission_complete else 'no'}**",
        f"- Distance along the GNSS track: {a.distance_m:.1f} m",
        f"- Duration: {_duration_s(a):.1f} s",
        "",
        "## Lateral error per row",
        "",
        "Signed cross-track error from `nav/state` (`xte_m`, positive when the vehicle is left of",
        "the path), on the rows as the navigator numbered them; headland turns excluded;",
        "std is the population standard deviation.",
        "",
        a.table.markdown() if a.table.rows else "_No row-tracking samples in this recording._",
        "",
    ]
    if figures:
        lines += ["## Figures", ""]
        for _name, (file, title) in FIGURES.items():
            lines += [f"### {title}", "", f"![{title}]({file})", ""]
    entries = timeline_entries(a)
    lines += ["## Timeline", ""]
    lines += [f"- {_timeline_line(e)}" for e in entries[:MAX_TIMELINE_LINES]] or ["_Nothing recorded._"]
    if len(entries) > MAX_TIMELINE_LINES:
        lines.append(f"- ... {len(entries) - MAX_TIMELINE_LINES} more in {JSON_NAME}")
    lines += ["", "## Messages", "", "| key | count |", "| --- | ---: |"]
    lines += [f"| `{k}` | {n} |" for k, n in sorted(a.counts.items())]
    return "\n".join(lines) + "\n"


# -- figures ---------------------------------------------------------------------------------


def _new_figure(rows: int = 1, height_in: float = 4.5) -> "Figure":
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, height_in * rows), layout="constrained")
    FigureCanvasAgg(fig)  # Agg: renders to PNG without a display
    return fig


def _no_data(ax: "Axes", what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in this recording", ha="center", va="center", transform=ax.transAxes)


def _draw(name: str, a: RunAnalysis, path: Path) -> Path:
    draw = {
        "plan_vs_track": _plot_plan_vs_track,
        "xte_distance": _plot_xte_distance,
        "xte_histogram": _plot_xte_histogram,
        "steering": _plot_steering,
        "timeline": _plot_timeline,
    }[name]
    fig = draw(a)
    fig.suptitle(FIGURES[name][1])
    fig.savefig(path, dpi=FIG_DPI)
    return path


def _plot_plan_vs_track(a: RunAnalysis) -> "Figure":
    fig = _new_figure(height_in=6.0)
    ax = fig.add_subplot()
    drawn = False
    if a.plan is not None:
        for i, seg in enumerate(a.plan.segments):
            if not seg.points:
                continue
            east, north = zip(*seg.points)
            is_row = seg.kind == "row"
            ax.plot(east, north, color="0.55", linewidth=2.5 if is_row else 1.2,
                    linestyle="-" if is_row else "--", label="plan" if i == 0 else None)
            drawn = True
    if a.track_en:
        east, north = zip(*a.track_en)
        ax.plot(east, north, color="tab:blue", linewidth=1.0, label="GNSS track")
        drawn = True
    if a.truth_en:
        east, north = zip(*a.truth_en)
        ax.plot(east, north, color="tab:orange", linewidth=0.8, label="simulated truth")
        drawn = True
    if not drawn:
        _no_data(ax, "plan or track")
    else:
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.grid(True, alpha=0.3)
    return fig


def _plot_xte_distance(a: RunAnalysis) -> "Figure":
    fig = _new_figure()
    ax = fig.add_subplot()
    if not a.xte:
        _no_data(ax, "nav/state")
        return fig
    by_distance = a.distance_m > 0.0
    x_of = (lambda p: p.distance_m) if by_distance else (lambda p: _rel(a, p.stamp_s))
    others = [p for p in a.xte if not p.on_row]
    if others:
        ax.plot([x_of(p) for p in others], [p.xte_m for p in others], ".", color="0.7", markersize=2,
                label="turns / not tracking")
    for stats in a.table.rows:
        pts = [p for p in a.xte if p.on_row and p.row == stats.row]
        ax.plot([x_of(p) for p in pts], [p.xte_m for p in pts], ".", markersize=3, label=f"row {stats.row}")
    ax.axhline(0.0, color="k", linewidth=0.6)
    ax.set_xlabel("distance along the track (m)" if by_distance else "time (s)")
    ax.set_ylabel("lateral error (m, + = left)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", markerscale=3)
    return fig


def _plot_xte_histogram(a: RunAnalysis) -> "Figure":
    fig = _new_figure()
    ax = fig.add_subplot()
    values = [p.xte_m for p in a.xte if p.on_row]
    if not values:
        _no_data(ax, "row-tracking samples")
        return fig
    ax.hist(values, bins=min(60, max(10, len(values) // 20)), color="tab:blue", alpha=0.8)
    overall = a.table.overall
    if overall is not None:
        ax.axvline(overall.mean_xte_m, color="k", linewidth=1.0, label=f"mean {overall.mean_xte_m:+.3f} m")
        ax.axvspan(overall.mean_xte_m - overall.std_xte_m, overall.mean_xte_m + overall.std_xte_m,
                   color="0.5", alpha=0.2, label=f"± std {overall.std_xte_m:.3f} m")
        ax.legend(loc="best")
    ax.set_xlabel("lateral error (m, + = left)")
    ax.set_ylabel("samples")
    ax.grid(True, alpha=0.3)
    return fig


def _plot_steering(a: RunAnalysis) -> "Figure":
    fig = _new_figure()
    ax = fig.add_subplot()
    if not a.steer_command_deg and not a.steer_measured_deg:
        _no_data(ax, "steer/command or steer/status")
        return fig
    if a.steer_command_deg:
        ax.plot([_rel(a, v.stamp_s) for v in a.steer_command_deg], [v.value for v in a.steer_command_deg],
                color="tab:red", linewidth=0.9, label="commanded (steer/command target_angle_deg)")
    if a.steer_measured_deg:
        ax.plot([_rel(a, v.stamp_s) for v in a.steer_measured_deg], [v.value for v in a.steer_measured_deg],
                color="tab:blue", linewidth=0.9, label="measured (steer/status wheel_angle_deg)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("angle (deg, + = left)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    return fig


def _plot_timeline(a: RunAnalysis) -> "Figure":
    fig = _new_figure(rows=2, height_in=2.6)
    modes_ax, alarms_ax = fig.subplots(2, 1, sharex=True)
    end = _rel(a, a.last_stamp_s) if a.last_stamp_s is not None else 0.0
    _plot_mode_steps(modes_ax, a, a.modes, end, "supervisor", "tab:green")
    _plot_mode_steps(modes_ax, a, a.ecu_modes, end, "ECU", "tab:purple")
    for event in a.events:
        t = _rel(a, event.stamp_s)
        modes_ax.axvline(t, color="0.6", linewidth=0.6, linestyle=":")
        label = event.kind.value + (f" {event.row}" if event.row is not None else "")
        modes_ax.text(t, 1.15, label, rotation=90, fontsize=6, va="bottom", ha="center")
    modes_ax.set_yticks([0, 1], ["manual", "auto"])
    modes_ax.set_ylim(-0.3, 2.2)
    if a.modes or a.ecu_modes:
        modes_ax.legend(loc="lower right", fontsize=7)
    else:
        _no_data(modes_ax, "supervisor/mode")
    _plot_alarm_bars(alarms_ax, a, end)
    alarms_ax.set_xlabel("time (s)")
    return fig


def _plot_mode_steps(ax: "Axes", a: RunAnalysis, changes: tuple[ModeChange, ...], end_s: float, label: str,
                     color: str) -> None:
    if not changes:
        return
    t = [_rel(a, c.stamp_s) for c in changes] + [end_s]
    level = [1 if c.mode is m.Mode.AUTO else 0 for c in changes]
    ax.step(t, level + level[-1:], where="post", color=color, label=label)


def _plot_alarm_bars(ax: "Axes", a: RunAnalysis, end_s: float) -> None:
    codes: list[str] = []
    spans: dict[str, list[tuple[float, float]]] = {}
    raised: dict[str, float] = {}
    for alarm in a.alarms:
        if alarm.code not in codes:
            codes.append(alarm.code)
        t = _rel(a, alarm.stamp_s)
        if alarm.active:
            raised[alarm.code] = t
        elif alarm.code in raised:
            spans.setdefault(alarm.code, []).append((raised.pop(alarm.code), t))
    for code, t in raised.items():
        spans.setdefault(code, []).append((t, end_s))  # still active at the end
    if not codes:
        _no_data(ax, "alarms")
        return
    for i, code in enumerate(codes):
        bars = [(start, max(stop - start, 1e-3)) for start, stop in spans.get(code, [])]
        ax.broken_barh(bars, (i - 0.35, 0.7), color="tab:red", alpha=0.7)
    ax.set_yticks(range(len(codes)), codes)
    ax.set_ylim(-0.6, len(codes) - 0.4)
    ax.grid(True, axis="x", alpha=0.3)
