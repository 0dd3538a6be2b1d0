"""Recording, replay and report: the MCAP layout, a file cut short by a
kill, the replay schedule, the per-row figures, and real processes over Zenoh:
record -> (SIGTERM) -> read back -> replay -> record again -> report, and a
recorder SIGKILLed while a service publishes."""

from __future__ import annotations

import asyncio
import functools
import json
import math
import signal
import statistics
import sys
import time
from pathlib import Path

import msgspec
import pytest
from hypothesis import given, settings, strategies as st
from mcap.reader import make_reader

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot import cli
from rowpilot.services.recorder import analysis, mcapio, replay as replay_mod
from rowpilot.services.recorder.mcapio import RecordingReader, RecordingWriter
from rowpilot.services.recorder.report import write_report
from rowpilot.services.runtime.bus import FakeBus, ZenohBus
from rowpilot.services.runtime.config import ZenohSettings, default_vehicle_config
from rowpilot.services.runtime.service import serve

PROBE = Path(__file__).resolve().parent / "support" / "probe_service.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# -- a synthetic run -------------------------------------------------------------------


def _row_xte(row: int, i: int) -> float:
    return 0.04 * math.sin(0.7 * i + row) + 0.01 * row


def synthetic_run(keys: KeySpace) -> list[tuple[str, bytes]]:
    """A three-row mission as the services would publish it, plus keys rowpilot does
    not type, an empty payload and one that does not decode."""
    out: list[tuple[str, bytes]] = []
    t = 1_765_000_000.0

    def put(sig: Signal, msg: msgspec.Struct) -> None:
        out.append((keys.key(sig), m.encode(msg)))

    put(Signal.NAV_PLAN, m.NavPlan(stamp=t, mission_id="three-rows", segments=[
        m.PlanSegment(kind="row", row=r, points=[(5.0 * r, 0.0), (5.0 * r, 30.0)]) for r in range(3)]))
    put(Signal.SUPERVISOR_MODE, m.SupervisorMode(stamp=t, mode=m.Mode.MANUAL, reason="start"))
    put(Signal.SUPERVISOR_MODE, m.SupervisorMode(stamp=t + 0.1, mode=m.Mode.AUTO, reason="engaged"))
    out.append((f"{keys.prefix}/custom/blob", b"\x00\xffnot json"))
    out.append((f"{keys.prefix}/custom/json", b'{"a": 1}'))
    out.append((f"{keys.prefix}/custom/empty", b""))
    for row in range(3):
        put(Signal.NAV_EVENTS, m.NavEvent(stamp=t, kind=m.NavEventKind.ROW_STARTED, segment=2 * row, row=row))
        for i in range(30):
            t += 0.1
            north = i if row % 2 == 0 else 30 - i
            put(Signal.GNSS_FIX, m.GnssFix(stamp=t, lat_deg=45.0, lon_deg=7.0, alt_m=200.0, quality=4, sats=14,
                                           east_m=5.0 * row + _row_xte(row, i), north_m=float(north)))
            put(Signal.SIM_TRUTH, m.SimTruth(stamp=t, east_m=5.0 * row, north_m=float(north), heading_deg=0.0))
            put(Signal.NAV_STATE, m.NavState(stamp=t, xte_m=_row_xte(row, i), heading_error_deg=0.5, segment=2 * row,
                                             progress=i / 30, done=False, segment_kind="row", row=row))
            put(Signal.STEER_COMMAND, m.SteerCommand(stamp=t, kind=m.VehicleKind.WHEELED, mode=m.Mode.AUTO,
                                                     target_angle_deg=5 * _row_xte(row, i)))
            put(Signal.STEER_STATUS, m.SteerStatus(stamp=t, mode=m.Mode.AUTO, wheel_angle_deg=5 * _row_xte(row, i - 1)))
        # Not row-tracking errors: a sample while not ready, and the headland turn.
        put(Signal.NAV_STATE, m.NavState(stamp=t, xte_m=9.0, heading_error_deg=0.0, segment=2 * row, progress=1.0,
                                         done=False, ready=False, reason="fix lost", segment_kind="row", row=row))
        put(Signal.NAV_EVENTS, m.NavEvent(stamp=t, kind=m.NavEventKind.ROW_FINISHED, segment=2 * row, row=row))
        for j in range(5):
            t += 0.1
            put(Signal.NAV_STATE, m.NavState(stamp=t, xte_m=0.5 + j, heading_error_deg=30.0, segment=2 * row + 1,
                                             progress=j / 5, done=False, segment_kind="turn"))
    put(Signal.SUPERVISOR_ALARM, m.SupervisorAlarm(stamp=t, code="xte", severity=m.Severity.CRITICAL,
                                                   message="|xte| > D0", active=True, latched=True))
    put(Signal.SUPERVISOR_ALARM, m.SupervisorAlarm(stamp=t + 0.5, code="xte", severity=m.Severity.CRITICAL,
                                                   message="|xte| > D0", active=False))
    out.append((keys.key(Signal.NAV_STATE), b"not json at all"))
    put(Signal.NAV_EVENTS, m.NavEvent(stamp=t + 1, kind=m.NavEventKind.MISSION_COMPLETE))
    out.append((f"{keys.prefix}/custom/end", b'"end"'))
    return out


def expected_rows(run: list[tuple[str, bytes]]) -> dict[int, list[float]]:
    """Per-row xte computed straight from the published NavState values."""
    rows: dict[int, list[float]] = {}
    for key, payload in run:
        if key.endswith("/nav/state") and payload.startswith(b"{"):
            s = m.decode(payload, m.NavState)
            if s.segment_kind == "row" and s.ready and not s.done:
                rows.setdefault(s.row, []).append(s.xte_m)
    return rows


def assert_row_figures(doc_rows: list[dict], doc_overall: dict, rows: dict[int, list[float]]) -> None:
    assert [r["row"] for r in doc_rows] == list(rows)
    every = [x for xs in rows.values() for x in xs]
    for got, xs in zip(doc_rows + [doc_overall], list(rows.values()) + [every]):
        want = {"n": len(xs), "max_xte_m": max(xs), "min_xte_m": min(xs), "mean_xte_m": statistics.fmean(xs),
                "std_xte_m": statistics.pstdev(xs), "max_abs_xte_m": max(map(abs, xs)),
                "mean_abs_xte_m": statistics.fmean(map(abs, xs)),
                "rms_xte_m": math.sqrt(statistics.fmean(x * x for x in xs))}
        for name, value in want.items():
            assert got[name] == pytest.approx(value, rel=1e-12, abs=1e-15), name


def _write(path: Path, items: list[tuple[str, bytes]], flush_every: int = 0) -> list[int]:
    """Write a recording; returns the file size after each flush."""
    sizes = []
    with RecordingWriter(path, vehicle="unit", keyexpr="rowpilot/unit/**", start_time_s=1_765_000_000.0) as w:
        for i, (key, payload) in enumerate(items):
            w.add(key, payload, received_s=1_765_000_000.0 + i * 0.01, hlc_s=1_765_000_000.0 + i * 0.01 - 0.001)
            if flush_every and (i + 1) % flush_every == 0:
                w.flush()
                sizes.append(path.stat().st_size)
    return sizes


# -- the file format ---------------------------------------------------------------------


def test_recording_round_trip_layout_and_schemas(tmp_path):
    run = synthetic_run(KeySpace("unit"))
    path = tmp_path / "run.mcap"
    _write(path, run)
    reader = RecordingReader(path)
    got = list(reader)
    assert [(r.key, r.payload) for r in got] == run
    assert [r.sequence for r in got] == list(range(len(run)))
    assert all(abs(r.publish_time_ns - r.log_time_ns - 1_000_000) < 1_000 for r in got)  # HLC vs receipt
    assert reader.complete and not reader.truncated
    assert reader.metadata["vehicle"] == "unit" and reader.metadata["keyexpr"] == "rowpilot/unit/**"
    assert mcapio.read_metadata(path)["rowpilot_version"] == mcapio.rowpilot_version()

    # What Foxglove sees: the indexed (seeking) view of the same file.
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(run)
    channels = {c.topic: c for c in summary.channels.values()}
    nav = channels["rowpilot/unit/nav/state"]
    assert nav.message_encoding == "json"
    schema = summary.schemas[nav.schema_id]
    assert (schema.name, schema.encoding) == ("rowpilot.NavState", "jsonschema")
    doc = json.loads(schema.data)
    assert doc["type"] == "object" and {"xte_m", "row", "segment_kind"} <= set(doc["properties"])
    plan_schema = json.loads(summary.schemas[channels["rowpilot/unit/nav/plan"].schema_id].data)
    assert "PlanSegment" in plan_schema["$defs"]  # nested types resolve under $defs
    assert channels["rowpilot/unit/custom/json"].schema_id == 0
    assert channels["rowpilot/unit/custom/json"].message_encoding == "json"
    assert channels["rowpilot/unit/custom/blob"].message_encoding == mcapio.OPAQUE_ENCODING


@settings(max_examples=40, deadline=None)
@given(cut_fraction=st.floats(min_value=0.0, max_value=1.0))
def test_a_file_cut_anywhere_reads_every_flushed_message(tmp_path_factory, cut_fraction):
    tmp = tmp_path_factory.mktemp("cut")
    items = [(f"rowpilot/unit/custom/k{i % 5}", b'{"i": %d}' % i) for i in range(200)]
    full = tmp / "full.mcap"
    sizes = _write(full, items, flush_every=20)
    data = full.read_bytes()
    cut = sizes[0] + int(cut_fraction * (len(data) - sizes[0]))
    part = tmp / "part.mcap"
    part.write_bytes(data[:cut])
    reader = RecordingReader(part)
    got = [(r.key, r.payload) for r in reader]
    flushed = 20 * sum(1 for size in sizes if size <= cut)
    assert got == items[:len(got)]  # a prefix, in order
    assert len(got) >= flushed
    assert reader.complete == (cut >= len(data) - 8)  # the footer sits just before the closing magic


def test_not_a_recording_is_refused(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"hello, not mcap at all")
    with pytest.raises(mcapio.RecordingError, match="not an MCAP recording"):
        list(RecordingReader(bogus))
    assert cli.main(["replay", str(bogus)]) == 2
    assert cli.main(["report", str(bogus), "--out", str(tmp_path / "r")]) == 2


def test_record_refuses_bad_options_before_connecting(tmp_path):
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"")
    assert cli.main(["record", "--out", str(existing)]) == 2
    assert cli.main(["record", "--out", str(tmp_path / "x.mcap"), "rowpilot//bad"]) == 2
    assert cli.main(["record", "--out", str(tmp_path / "x.mcap"), "--flush-interval", "5"]) == 2
    assert not (tmp_path / "x.mcap").exists()


# -- replay schedule and filters -------------------------------------------------------------


@given(steps_ms=st.lists(st.integers(min_value=-50, max_value=2000), min_size=1, max_size=50),
       speed=st.sampled_from([0.0, 0.5, 1.0, 4.0]))
def test_replay_schedule_is_drift_free_and_never_goes_back(steps_ms, speed):
    schedule = replay_mod.ReplaySchedule(speed)
    t_ns = 1_765_000_000 * 10**9
    times = []
    for step in steps_ms:
        t_ns += step * 10**6
        times.append(t_ns)
    dues = [schedule.due_s(t) for t in times]
    assert dues == sorted(dues)
    for t, due in zip(times, dues):
        exact = 0.0 if speed == 0 else (t - times[0]) / 1e9 / speed
        assert due >= exact - 1e-9  # measured from the start: no accumulated error
        if speed and t == max(times[: times.index(t) + 1]):
            assert due == pytest.approx(exact, abs=1e-9)


def test_remap_and_filters():
    assert replay_mod.remap_key("rowpilot/a/nav/state", "b") == "rowpilot/b/nav/state"
    assert replay_mod.remap_key("rowpilot/a/nav/state", None) == "rowpilot/a/nav/state"
    assert replay_mod.remap_key("other/a/x", "b") == "other/a/x"
    only = ("rowpilot/*/gnss/**",)
    assert replay_mod.selected("rowpilot/a/gnss/fix", only, ())
    assert not replay_mod.selected("rowpilot/a/nav/state", only, ())
    assert not replay_mod.selected("rowpilot/a/nav/state", (), ("rowpilot/*/nav/**",))
    assert replay_mod.selected("rowpilot/a/gnss/fix", (), ("rowpilot/*/nav/**",))


async def test_replay_keeps_the_original_timing_scaled(tmp_path):
    path = tmp_path / "timed.mcap"
    items = [(f"rowpilot/unit/custom/k{i % 3}", b'{"i": %d}' % i) for i in range(21)]
    _write(path, [(k, p) for k, p in items])  # received 10 ms apart: a 200 ms recording
    bus = FakeBus()
    inbox = bus.subscribe("rowpilot/**", maxsize=100)
    opts = replay_mod.ReplayOptions(path=path, speed=0.4)  # 200 ms / 0.4 = 500 ms
    began = time.monotonic()
    code = await serve("replay", default_vehicle_config("unit"), functools.partial(replay_mod.replay, opts),
                       bus=bus, stop=asyncio.Event())
    assert code == 0
    got = [inbox.get_nowait() for _ in range(len(items))]
    assert [(s.key, s.payload) for s in got] == items
    offsets = [s.received - got[0].received for s in got]
    for i, offset in enumerate(offsets):
        assert offset == pytest.approx(i * 0.025, abs=0.05)  # each on schedule, the last too: no drift
    assert got[0].received - began < 0.5


# -- the figures ---------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(rows=st.dictionaries(st.integers(min_value=0, max_value=20),
                            st.lists(st.floats(min_value=-2.0, max_value=2.0), min_size=1, max_size=30),
                            min_size=1, max_size=5))
def test_row_table_matches_the_navigators_values(rows):
    keys = KeySpace("unit")
    records = []
    for row, xs in rows.items():
        for x in xs:
            records.append((keys.key(Signal.NAV_STATE), m.NavState(
                stamp=1.0, xte_m=x, heading_error_deg=0.0, segment=row, progress=0.5, done=False,
                segment_kind="row", row=row)))
            records.append((keys.key(Signal.NAV_STATE), m.NavState(
                stamp=1.0, xte_m=x + 7, heading_error_deg=0.0, segment=row, progress=0.5, done=False,
                segment_kind="turn", row=row)))
    table = analysis.row_table(records)
    doc = table.as_dict()
    assert_row_figures(doc["rows"], doc["overall"], rows)
    assert table.markdown().count("\n") == len(rows) + 2  # header, rule, rows, "all"
    assert analysis.row_table(records, vehicle="other").rows == ()


def test_report_from_records_in_process(tmp_path):
    run = synthetic_run(KeySpace("unit"))
    records = [(k, d) for k, p in run if p.startswith(b"{")
               for d in [analysis.decode_record(k, p)] if d is not None]
    summary = write_report(records, tmp_path, figures=False)  # figures: the Zenoh test below
    assert summary.mission_complete and summary.figures == ()
    doc = json.loads(summary.json.read_text())
    assert_row_figures(doc["rows"], doc["overall"], expected_rows(run))
    kinds = [e["what"] for e in doc["timeline"]]
    assert kinds.count("alarm") == 2 and kinds.count("mode") == 2 and kinds.count("ecu_mode") == 1
    assert [e["kind"] for e in doc["timeline"] if e["what"] == "nav_event"][-1] == "mission_complete"
    assert doc["distance_m"] == pytest.approx(analysis.analyse(records).distance_m) and doc["distance_m"] > 80
    md = summary.markdown.read_text()
    assert "| all |" in md and "![" not in md


# -- real processes over Zenoh -------------------------------------------------------------------


async def _connect(endpoint: str) -> ZenohBus:
    return await ZenohBus.connect(ZenohSettings(connect=(endpoint,)))


def _recorder(processes, endpoint: str, vehicle: str, out: Path):
    return processes.rowpilot("record", "--vehicle", vehicle, "--connect", endpoint, "--out", str(out),
                              "--log-level", "WARNING")


async def _until_recorded(diag, path: Path, last_key: str, deadline: float) -> None:
    """Wait (on the recorder's once-a-second diagnostics) until ``last_key`` is in the file."""
    while time.monotonic() < deadline:
        await asyncio.wait_for(diag.get(), max(0.1, deadline - time.monotonic()))
        if path.exists() and any(r.key == last_key for r in RecordingReader(path)):
            return
    raise AssertionError(f"{last_key} not recorded in time")


def _not_diag(items):
    return [(k, p) for k, p in items if "/diag/" not in k]


async def test_record_replay_record_report_over_zenoh(router_endpoint, processes, tmp_path):
    keys, again = KeySpace("rec"), KeySpace("rec2")
    run = synthetic_run(keys)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    rec1 = _recorder(processes, router_endpoint, keys.vehicle, first)
    rec2 = _recorder(processes, router_endpoint, again.vehicle, second)
    # Blocking publishers: a burst this size would otherwise be dropped in part by
    # Zenoh itself (congestion control "drop"), before any recorder sees it.
    pub_bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    obs_bus = await _connect(router_endpoint)
    try:
        observed = obs_bus.subscribe(keys.everything(), maxsize=4096)
        replayed = obs_bus.subscribe(again.everything(), maxsize=4096)
        diag1 = obs_bus.subscribe(keys.diagnostics("recorder"), maxsize=4)
        diag2 = obs_bus.subscribe(again.diagnostics("recorder"), maxsize=4)
        deadline = time.monotonic() + 25.0
        await asyncio.wait_for(diag1.get(), 20.0)  # recorder 1 is subscribed
        await asyncio.wait_for(diag2.get(), 20.0)
        pubs: dict[str, object] = {}
        for key, payload in run:
            pubs.setdefault(key, pub_bus.publisher(key, block=True)).put(payload)
        await _until_recorded(diag1, first, run[-1][0], deadline)
        rec1.send_signal(signal.SIGTERM)
        assert await asyncio.to_thread(rec1.wait, 10) == 0

        # Read back: every sample, in order, bytes unchanged, with the publisher's HLC time.
        reader = RecordingReader(first)
        recorded = list(reader)
        assert reader.complete and reader.metadata["vehicle"] == "rec"
        assert [r.sequence for r in recorded] == list(range(len(recorded)))
        ours = [r for r in recorded if "/diag/" not in r.key]
        assert [(r.key, r.payload) for r in ours] == run
        assert all(a.log_time_ns <= b.log_time_ns for a, b in zip(ours, ours[1:]))
        seen = [s for s in (observed.get_nowait() for _ in range(len(observed))) if "/diag/" not in s.key]
        assert [s.key for s in seen] == [k for k, _ in run]
        assert [r.log_time_ns for r in ours] == [mcapio.to_ns(s.timestamp) for s in seen]

        # Replay as fast as possible under another vehicle id, into a subscriber and recorder 2.
        # (in-process, on a worker thread: the same command line, without a process start)
        replay_args = ["replay", str(first), "--speed", "0", "--remap-vehicle", again.vehicle,
                       "--connect", router_endpoint, "--log-level", "WARNING"]
        assert await asyncio.to_thread(cli.main, replay_args) == 0
        want = [(k.replace("rowpilot/rec/", "rowpilot/rec2/", 1), p) for k, p in run]
        got: list[tuple[str, bytes]] = []
        while len(got) < len(want) and time.monotonic() < deadline:
            sample = await asyncio.wait_for(replayed.get(), max(0.1, deadline - time.monotonic()))
            if "/diag/" not in sample.key:
                got.append((sample.key, sample.payload))
        assert got == want
        await _until_recorded(diag2, second, want[-1][0], deadline + 10)
        rec2.send_signal(signal.SIGTERM)
        assert await asyncio.to_thread(rec2.wait, 10) == 0
        assert _not_diag((r.key, r.payload) for r in RecordingReader(second)) == want
    finally:
        pub_bus.close()
        obs_bus.close()

    # The report equals the navigator's own figures, and the replayed run's report equals it.
    assert cli.main(["report", str(first), "--out", str(tmp_path / "r1")]) == 0
    assert cli.main(["report", str(second), "--out", str(tmp_path / "r2"), "--no-figures"]) == 0
    doc1 = json.loads((tmp_path / "r1" / "report.json").read_text())
    doc2 = json.loads((tmp_path / "r2" / "report.json").read_text())
    assert_row_figures(doc1["rows"], doc1["overall"], expected_rows(run))
    assert doc1["mission_complete"] is True
    assert doc1["source"]["decode_errors"] == {"rowpilot/rec/nav/state": 1}
    for field in ("rows", "overall", "mission_complete", "distance_m", "timeline"):
        assert doc2[field] == doc1[field], field
    for name in doc1["figures"].values():
        assert (tmp_path / "r1" / name).read_bytes()[:8] == PNG_MAGIC
    assert "| all |" in (tmp_path / "r1" / "report.md").read_text()


async def test_sigkill_loses_at_most_the_last_second(router_endpoint, processes, tmp_path):
    keys = KeySpace("kill")
    beat_key = f"{keys.prefix}/probe/beat"
    path = tmp_path / "killed.mcap"
    bus = await _connect(router_endpoint)
    try:
        beats = bus.subscribe(beat_key, maxsize=1024)
        diag = bus.subscribe(keys.diagnostics("recorder"), maxsize=4)
        recorder = _recorder(processes, router_endpoint, keys.vehicle, path)
        # A real service publishing at 20 Hz (tests/support/probe_service.py).
        processes.start([sys.executable, str(PROBE), "--vehicle", keys.vehicle, "--connect", router_endpoint,
                         "--log-level", "WARNING"])
        await asyncio.wait_for(diag.get(), 20.0)  # the recorder is subscribed from here on
        ready_at = time.monotonic()
        seen = [await asyncio.wait_for(beats.get(), 20.0)]
        while seen[-1].received - ready_at < 1.6:
            seen.append(await asyncio.wait_for(beats.get(), 5.0))
        recorder.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        assert await asyncio.to_thread(recorder.wait, 10) == -signal.SIGKILL
        seen += [s for s in (beats.get_nowait() for _ in range(len(beats))) if s.received <= killed_at]
    finally:
        bus.close()
    reader = RecordingReader(path)
    stamps = [mcapio.to_ns(s.timestamp) for s in seen]
    recorded = [r.log_time_ns for r in reader if r.key == beat_key and r.log_time_ns >= stamps[0]]
    assert not reader.complete  # no footer: the process never got to write it
    assert len(recorded) >= 10  # a second of beats made it to disk
    first = stamps.index(recorded[0])
    assert all(s.received < ready_at for s in seen[:first])  # recorded from when it was subscribed
    assert recorded == stamps[first:first + len(recorded)]  # gap-free, in order
    lost = seen[first + len(recorded):]
    # Everything received more than a second before the kill is in the file.
    assert all(s.received > killed_at - 1.0 for s in lost), (killed_at, [s.received for s in lost])
