"""Tests for the supervisor's event log (services/supervisor/eventlog.py).

The acceptance test kills a real appending process with SIGKILL, in the middle of
a line, several times over the same log: after each kill every acknowledged line
is there and parses, the torn last line is reported (not fatal), and the next
writer starts on a fresh line. Also: fsync before append returns, rotation by
size (with the directory fsynced), reading the tail across a rotation, how the
last run ended, corrupt content never raising, unwritable paths named.

Bounded reads and refused paths: the tail of a 200 MB sparse file costs at most
``tail_bytes`` of reads (counted by the kernel, /proc/self/io), /dev/full, a
FIFO, a socket, a directory, a parent that is a file, /proc and /sys are
refused with an EventLogPathError (a ConfigError) naming the path. A failed
write (a real full tmpfs, or an injected short write + ENOSPC) leaves the file
as it was, rotation included.
"""

from __future__ import annotations

import errno
import os
import signal
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rowpilot.protocol.messages import Mode, SupervisorEvent, decode, encode
from rowpilot.services.runtime.errors import ConfigError, ServiceError
from rowpilot.services.supervisor.core import EventKind, LastRun
from rowpilot.services.supervisor.eventlog import (
    DEFAULT_TAIL_BYTES,
    EventLog,
    EventLogError,
    EventLogPathError,
    TailReport,
    check_path,
    read_tail,
)

REPO = Path(__file__).resolve().parents[1]


def ev(i: int, kind: EventKind = EventKind.MODE, **detail: object) -> SupervisorEvent:
    return SupervisorEvent(stamp=1_700_000_000.0 + i, kind=kind.value, detail={"seq": i, **detail})


def seqs(report: TailReport) -> list[int]:
    return [e.detail["seq"] for e in report.events]


# -- append and read back ---------------------------------------------------------------


def test_append_then_read_tail_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=1_000_000) as log:
        for i in range(10):
            log.append(ev(i, to="auto" if i % 2 else "manual"))
    lines = path.read_bytes().split(b"\n")
    assert lines[-1] == b"" and len(lines) == 11
    assert [decode(line, SupervisorEvent).detail["seq"] for line in lines[:-1]] == list(range(10))
    report = read_tail(path, max_events=4)
    assert seqs(report) == [6, 7, 8, 9]
    assert not report.torn_last_line and report.corrupt_lines == 0
    assert report.last_run is LastRun.CRASH  # no shutdown event: the run did not end cleanly
    assert report.last_mode is Mode.AUTO


def test_clean_shutdown_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=1_000_000) as log:
        log.append(ev(0, EventKind.START))
        log.append(ev(1, to="auto"))
        log.append(ev(2, to="manual"))
        log.append(ev(3, EventKind.SHUTDOWN))
    report = read_tail(path)
    assert report.last_run is LastRun.CLEAN and report.last_mode is Mode.MANUAL
    assert report.path == str(path)


def test_missing_log_is_a_first_run(tmp_path: Path) -> None:
    report = read_tail(tmp_path / "nothing.jsonl")
    assert report.events == () and report.last_run is LastRun.NONE and report.last_mode is None
    assert not report.torn_last_line


def test_a_new_run_after_a_shutdown_is_not_clean(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=1_000_000) as log:
        log.append(ev(0, EventKind.SHUTDOWN))
    with EventLog(path, max_bytes=1_000_000) as log:  # started again, then killed
        log.append(ev(1, EventKind.START))
        log.append(ev(2, to="auto"))
    report = read_tail(path)
    assert report.last_run is LastRun.CRASH and report.last_mode is Mode.AUTO


def test_append_fsyncs_each_line_before_returning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "events.jsonl"
    log = EventLog(path, max_bytes=1_000_000)
    calls: list[tuple[str, bool]] = []
    real_write, real_fsync = os.write, os.fsync

    def write(fd: int, data: bytes) -> int:
        calls.append(("write", stat.S_ISDIR(os.fstat(fd).st_mode)))
        return real_write(fd, data)

    def fsync(fd: int) -> None:
        calls.append(("fsync", stat.S_ISDIR(os.fstat(fd).st_mode)))
        real_fsync(fd)

    monkeypatch.setattr(os, "write", write)
    monkeypatch.setattr(os, "fsync", fsync)
    for i in range(3):
        log.append(ev(i))
        assert calls[-1] == ("fsync", False), "append returned before its fsync"
        assert path.read_bytes().count(b"\n") == i + 1
    assert calls == [("write", False), ("fsync", False)] * 3
    log.close()


def test_creating_the_log_fsyncs_its_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[bool] = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(stat.S_ISDIR(os.fstat(fd).st_mode)), real_fsync(fd)))
    with EventLog(tmp_path / "sub" / "dir" / "events.jsonl", max_bytes=1000):
        pass
    assert synced == [True]
    assert (tmp_path / "sub" / "dir" / "events.jsonl").exists()


# -- rotation -----------------------------------------------------------------------------


def test_rotation_by_size_keeps_every_recent_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "events.jsonl"
    line_len = len(encode(ev(100))) + 1
    max_bytes = line_len * 10 + 5  # ten lines per file
    dir_syncs = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        if stat.S_ISDIR(os.fstat(fd).st_mode):
            dir_syncs.append(fd)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    with EventLog(path, max_bytes=max_bytes, backups=3) as log:
        for i in range(100, 145):
            log.append(ev(i))
    files = [path, *(path.with_name(f"events.jsonl.{k}") for k in (1, 2, 3))]
    assert all(f.exists() for f in files) and not path.with_name("events.jsonl.4").exists()
    assert all(f.stat().st_size <= max_bytes for f in files)
    # Oldest first: .3, .2, .1, then the live file; contiguous up to the last line.
    got = [decode(line, SupervisorEvent).detail["seq"]
           for f in reversed(files) for line in f.read_bytes().splitlines()]
    assert got == list(range(145 - len(got), 145)) and len(got) == 35
    assert len(dir_syncs) == 1 + 4  # the creation and each of the four rotations


def test_read_tail_reaches_into_the_rotated_file(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=500, backups=2) as log:
        for i in range(100, 120):
            log.append(ev(i))
    report = read_tail(path, max_events=8)
    assert seqs(report) == list(range(112, 120))
    assert len(read_tail(path, max_events=1000).events) < 20  # the oldest were rotated out


def test_died_between_rotating_and_writing_is_a_crash(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=1_000_000) as log:
        log.append(ev(0, EventKind.SHUTDOWN))
    os.replace(path, path.with_name("events.jsonl.1"))
    path.touch()  # the rotation's fresh file, its first line never written
    report = read_tail(path)
    assert seqs(report) == [0] and report.last_run is LastRun.CRASH


def test_oversized_line_goes_into_a_file_of_its_own(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=200, backups=2) as log:
        log.append(ev(1))
        log.append(ev(2, pad="x" * 1000))
        log.append(ev(3))
    assert [decode(x, SupervisorEvent).detail["seq"] for x in path.read_bytes().splitlines()] == [3]
    assert b'"pad"' in path.with_name("events.jsonl.1").read_bytes()


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="backups"):
        EventLog(tmp_path / "e.jsonl", max_bytes=100, backups=0)
    with pytest.raises(ValueError, match="max_bytes"):
        EventLog(tmp_path / "e.jsonl", max_bytes=0)


# -- torn and corrupt content ------------------------------------------------------------------


def test_torn_last_line_is_reported_and_the_next_append_starts_fresh(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=1_000_000) as log:
        log.append(ev(0))
        log.append(ev(1, to="auto"))
    whole = encode(ev(2)) + b"\n"
    with open(path, "ab") as f:
        f.write(whole[: len(whole) // 2])  # killed mid-write
    report = read_tail(path)
    assert report.torn_last_line and seqs(report) == [0, 1] and report.corrupt_lines == 0
    assert report.last_run is LastRun.CRASH and report.last_mode is Mode.AUTO
    with EventLog(path, max_bytes=1_000_000) as log:
        log.append(ev(3))
    report = read_tail(path)
    assert not report.torn_last_line and report.corrupt_lines == 1 and seqs(report) == [0, 1, 3]
    lines = path.read_bytes().splitlines()
    assert lines[-1] == encode(ev(3)), "glued onto the torn line"


def test_a_large_acknowledged_line_after_a_torn_one_reads_back(tmp_path: Path) -> None:
    # The log's own lines are not wire payloads: an event over the network decode
    # cap (64 KiB for a SupervisorEvent) that append acknowledged must read back,
    # not count as corrupt (the SIGKILL test's 8 MiB events, deterministically).
    path = tmp_path / "events.jsonl"
    big = ev(2, to="auto", pad="x" * (1 << 20))
    with EventLog(path, max_bytes=1 << 30) as log:
        log.append(ev(0))
        log.append(ev(1, to="auto"))
    with open(path, "ab") as f:
        f.write((encode(big) + b"\n")[: 70_000])  # killed mid-write
    with EventLog(path, max_bytes=1 << 30) as log:
        log.append(big)
        log.append(ev(3, to="auto"))
    report = read_tail(path, max_events=1000, tail_bytes=1 << 30)
    assert seqs(report) == [0, 1, 2, 3] and report.events[2] == big
    assert report.corrupt_lines == 1 and not report.torn_last_line
    report = read_tail(path)  # the default window ends inside the big line: skipped as a partial piece
    assert seqs(report) == [3] and report.corrupt_lines == 0 and not report.torn_last_line


def test_unterminated_but_complete_json_counts_as_torn(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_bytes(encode(ev(0)) + b"\n" + encode(ev(1)))
    report = read_tail(path)
    assert report.torn_last_line and seqs(report) == [0]


def test_terminated_garbage_last_line_counts_as_torn(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_bytes(encode(ev(0)) + b"\n" + b"\x00" * 4096 + b"\n")  # a zero-filled block after a power cut
    report = read_tail(path)
    assert report.torn_last_line and seqs(report) == [0] and report.corrupt_lines == 0


def test_corrupt_lines_in_the_middle_are_counted_and_skipped(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_bytes(b"\n".join([encode(ev(0)), b"{not json", b"\xff\xfe", b'{"stamp": -1, "kind": "x"}',
                                 b"", encode(ev(1))]) + b"\n")
    report = read_tail(path)
    assert seqs(report) == [0, 1] and report.corrupt_lines == 3 and not report.torn_last_line


def test_tail_window_starting_mid_line_skips_that_piece(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, max_bytes=1_000_000) as log:
        for i in range(50):
            log.append(ev(i))
    report = read_tail(path, max_events=1000, tail_bytes=1000)
    assert 0 < len(report.events) < 50 and seqs(report)[-1] == 49 and report.corrupt_lines == 0
    huge = tmp_path / "huge.jsonl"
    huge.write_bytes(b"x" * 5000)
    assert read_tail(huge, tail_bytes=1000).torn_last_line


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=600), st.booleans())
def test_any_content_never_raises_and_appends_stay_readable(tmp_path: Path, junk: bytes, small_window: bool) -> None:
    path = tmp_path / "fuzz.jsonl"
    path.write_bytes(junk)
    report = read_tail(path, tail_bytes=64 if small_window else 1 << 16)
    assert isinstance(report.last_run, LastRun)
    with EventLog(path, max_bytes=1_000_000) as log:
        log.append(ev(7))
    after = read_tail(path)
    assert not after.torn_last_line and after.events[-1] == ev(7)
    assert path.read_bytes().startswith(junk)  # nothing before the append was altered


# -- unwritable paths ---------------------------------------------------------------------------


def test_unwritable_path_raises_a_service_error_naming_it(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    bad = blocker / "events.jsonl"
    with pytest.raises(EventLogError, match="a_file/events.jsonl") as info:
        EventLog(bad, max_bytes=1000)
    assert isinstance(info.value, ServiceError)
    with pytest.raises(EventLogError, match=str(tmp_path)):
        EventLog(tmp_path, max_bytes=1000)  # a directory


def test_unreadable_log_raises_a_service_error_naming_it(tmp_path: Path) -> None:
    (tmp_path / "dir.jsonl").mkdir()
    with pytest.raises(EventLogError, match="dir.jsonl"):
        read_tail(tmp_path / "dir.jsonl")


def test_append_after_close_raises(tmp_path: Path) -> None:
    log = EventLog(tmp_path / "e.jsonl", max_bytes=1000)
    log.close()
    log.close()  # idempotent
    with pytest.raises(EventLogError, match="closed"):
        log.append(ev(0))


# -- bounded reads, refused paths ------------------------------------------------------------------


def _rchar() -> int:
    """Bytes this process has read through read(2)/pread(2) so far (the kernel's
    count; reading /proc/self/io itself adds a few hundred bytes)."""
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise AssertionError("no rchar in /proc/self/io")


MEASURE_SLACK = 1024  # the bytes of /proc/self/io read by _rchar itself


def test_the_tail_of_a_200_mb_sparse_log_reads_at_most_tail_bytes(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with open(path, "wb"):
        pass
    os.truncate(path, 200 * 1024 * 1024)  # as truncate(1) makes it: a hole, no newline
    backup = path.with_name("events.jsonl.1")
    with open(backup, "wb"):
        pass
    os.truncate(backup, 200 * 1024 * 1024)
    before = _rchar()
    with EventLog(path, max_bytes=1 << 40) as log:  # reads one byte: does the file end in a newline?
        for i in range(3):
            log.append(ev(i))
    opened = _rchar() - before
    before = _rchar()
    report = read_tail(path, max_events=100)
    read = _rchar() - before
    assert seqs(report) == [0, 1, 2] and not report.torn_last_line
    # The log holds 3 events, so the backup is read too: two windows at most.
    assert read <= 2 * DEFAULT_TAIL_BYTES + MEASURE_SLACK, read
    assert opened <= MEASURE_SLACK, opened
    before = _rchar()
    small = read_tail(path, max_events=2, tail_bytes=4096)
    assert _rchar() - before <= 4096 + MEASURE_SLACK and seqs(small) == [1, 2]  # enough events: no backup read


# A child with its address space capped at 1 GiB: reading /dev/full whole would
# hit the cap (MemoryError) instead of the OOM killer.
_DEV_FULL_CHILD = """
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
from rowpilot.services.supervisor.eventlog import EventLog, EventLogPathError, check_path, read_tail
for call in (lambda: read_tail("/dev/full"), lambda: EventLog("/dev/full", max_bytes=4096),
             lambda: check_path("/dev/full")):
    try:
        call()
    except EventLogPathError as err:
        print(err)
    else:
        sys.exit("accepted /dev/full")
"""


def test_dev_full_is_refused_without_reading_it() -> None:
    done = subprocess.run([sys.executable, "-c", _DEV_FULL_CHILD], capture_output=True, text=True, timeout=60,
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert lines == ["/dev/full: the event log must be a regular file, not a character device"] * 3


@pytest.mark.timeout(20)  # a FIFO opened without O_NONBLOCK would block forever
def test_a_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "events.fifo"
    os.mkfifo(fifo)
    for call in (lambda: read_tail(fifo), lambda: EventLog(fifo, max_bytes=4096), lambda: check_path(fifo)):
        with pytest.raises(EventLogPathError, match=f"{fifo}: the event log must be a regular file, not a FIFO"):
            call()


def test_a_directory_and_a_socket_are_refused(tmp_path: Path) -> None:
    directory = tmp_path / "events.d"
    directory.mkdir()
    sock_path = Path(f"/tmp/rowpilot-evlog-{os.getpid()}.sock")  # AF_UNIX paths are short
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(str(sock_path))
    try:
        for path, kind in ((directory, "a directory"), (sock_path, "a socket")):
            for call in (lambda: read_tail(path), lambda: EventLog(path, max_bytes=4096), lambda: check_path(path)):
                with pytest.raises(EventLogPathError, match=f"{path}: the event log must be a regular file, not {kind}"):
                    call()
    finally:
        sock.close()
        sock_path.unlink()


def test_a_symlink_to_a_device_is_refused(tmp_path: Path) -> None:
    link = tmp_path / "events.jsonl"
    link.symlink_to("/dev/null")
    with pytest.raises(EventLogPathError, match="not a character device"):
        EventLog(link, max_bytes=4096)
    with pytest.raises(EventLogPathError, match="not a character device"):
        read_tail(link)


def test_a_parent_that_is_a_file_is_refused_naming_it(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    for bad in (blocker / "events.jsonl", blocker / "deeper" / "events.jsonl"):
        with pytest.raises(EventLogPathError) as info:
            check_path(bad)
        assert str(info.value) == f"{bad}: the event log's parent {blocker} is not a directory (it is a regular file)"
        assert isinstance(info.value, ConfigError) and isinstance(info.value, EventLogError)
        with pytest.raises(EventLogPathError, match="is not a directory"):
            EventLog(bad, max_bytes=4096)
    assert blocker.read_text() == "not a directory"


@pytest.mark.parametrize("path", ["/proc/rowpilot-events.jsonl", "/proc/self/events.jsonl", "/proc",
                                  "/sys/rowpilot/events.jsonl", "/sys/kernel/events.jsonl"])
def test_kernel_file_systems_are_refused(path: str) -> None:
    root = "/" + path.split("/")[1]
    with pytest.raises(EventLogPathError, match=f"^{path}: the event log cannot be under {root} "):
        check_path(path)
    with pytest.raises(EventLogPathError, match=f"^{path}: the event log cannot be under {root} "):
        EventLog(path, max_bytes=4096)


def test_a_symlink_into_proc_is_refused(tmp_path: Path) -> None:
    link = tmp_path / "events.jsonl"
    link.symlink_to("/proc/version")  # a "regular file" there
    with pytest.raises(EventLogPathError, match="cannot be under /proc"):
        check_path(link)


def test_a_missing_file_and_missing_directories_are_fine_and_not_created(tmp_path: Path) -> None:
    path = tmp_path / "new" / "dir" / "events.jsonl"
    assert check_path(path) == path
    assert not (tmp_path / "new").exists()
    with EventLog(path, max_bytes=4096) as log:
        log.append(ev(0))
    assert check_path(path) == path  # an existing regular file


def test_a_read_only_file_system_is_refused(tmp_path: Path) -> None:
    mnt = tmp_path / "ro"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k,ro", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here: {done.stderr.strip()}")
    try:
        with pytest.raises(EventLogPathError, match=f"its directory {mnt} is on a read-only file system"):
            check_path(mnt / "events.jsonl")
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


# -- a failed write leaves nothing behind ------------------------------------------------------------


def _short_write_then_enospc(monkeypatch: pytest.MonkeyPatch, failing: dict[str, bool]) -> None:
    """os.write as on a disk that fills mid-line: half the data goes through, then ENOSPC."""
    real_write = os.write

    def write(fd: int, data: bytes) -> int:
        if not failing["on"]:
            return real_write(fd, data)
        if failing.setdefault("short_done", False):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        failing["short_done"] = True
        return real_write(fd, bytes(data[: max(1, len(data) // 2)]))

    monkeypatch.setattr(os, "write", write)


def test_a_short_write_then_enospc_is_undone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "events.jsonl"
    log = EventLog(path, max_bytes=1_000_000)
    log.append(ev(0))
    before = path.read_bytes()
    failing = {"on": True}
    _short_write_then_enospc(monkeypatch, failing)
    with pytest.raises(EventLogError, match="No space left on device"):
        log.append_many([ev(1), ev(2, pad="x" * 500)])
    assert path.read_bytes() == before, "a torn line was left behind"
    report = read_tail(path)
    assert not report.torn_last_line and report.corrupt_lines == 0 and seqs(report) == [0]
    failing["on"] = False
    log.append(ev(3))
    assert path.read_bytes() == before + encode(ev(3)) + b"\n"
    log.close()


def test_after_an_undo_that_fails_the_next_line_starts_fresh(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "events.jsonl"
    log = EventLog(path, max_bytes=1_000_000)
    log.append(ev(0))
    failing = {"on": True}
    _short_write_then_enospc(monkeypatch, failing)

    def no_truncate(fd: int, length: int) -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(os, "ftruncate", no_truncate)
    with pytest.raises(EventLogError):
        log.append(ev(1, pad="y" * 300))
    assert read_tail(path).torn_last_line  # the torn half is on disk
    failing["on"] = False
    log.append(ev(2))
    report = read_tail(path)
    assert seqs(report) == [0, 2] and report.corrupt_lines == 1 and not report.torn_last_line
    log.close()


def test_a_lost_descriptor_and_a_deleted_file_are_reopened(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "events.jsonl"
    line_len = len(encode(ev(0))) + 1
    log = EventLog(path, max_bytes=line_len * 2, backups=2)
    log.append(ev(0))
    log.append(ev(1))
    real_open = os.open
    calls = {"n": 0}

    def open_fails_once(p, flags, *args):  # the rotation's new file cannot be created
        if str(p) == str(path) and calls["n"] == 0:
            calls["n"] += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_open(p, flags, *args)

    monkeypatch.setattr(os, "open", open_fails_once)
    with pytest.raises(EventLogError, match="No space left"):
        log.append(ev(2))
    assert not log.is_open
    with pytest.raises(EventLogError, match="closed"):
        log.append(ev(3))
    log.reopen_if_lost()
    log.append(ev(4))
    assert seqs(read_tail(path)) == [0, 1, 4]
    path.unlink()  # deleted (to make room): appending to the old descriptor would go nowhere
    log.reopen_if_lost()
    log.append(ev(5))
    assert [decode(x, SupervisorEvent).detail["seq"] for x in path.read_bytes().splitlines()] == [5]
    log.reopen_if_lost()  # still the same file: nothing reopened, nothing lost
    log.append(ev(6))
    assert [decode(x, SupervisorEvent).detail["seq"] for x in path.read_bytes().splitlines()] == [5, 6]
    log.close()


@pytest.fixture
def tiny_tmpfs(tmp_path: Path):
    """A 64 KiB tmpfs (a disk that really fills); skipped where mount is not
    permitted (the injected short write + ENOSPC above covers the same code)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip()}); "
                    "test_a_short_write_then_enospc_is_undone covers the undo with an injected ENOSPC")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def _fill(directory: Path) -> Path:
    """Write zeros to a filler file until the file system is full."""
    filler = directory / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        while True:
            try:
                if os.write(fd, bytes(4096)) == 0:
                    break
            except OSError as err:
                assert err.errno == errno.ENOSPC
                break
    finally:
        os.close(fd)
    return filler


def test_a_really_full_disk_fails_cleanly_and_rotation_survives_it(tiny_tmpfs: Path) -> None:
    path = tiny_tmpfs / "events.jsonl"
    line_len = len(encode(ev(100, pad="p" * 100))) + 1
    log = EventLog(path, max_bytes=line_len * 6, backups=2)  # a rotation every six lines
    acked: list[int] = []
    for i in range(100, 110):
        log.append(ev(i, pad="p" * 100))
        acked.append(i)
    filler = _fill(tiny_tmpfs)
    failed = 0
    i = 110
    files = [path.with_name(f"events.jsonl.{k}") for k in (2, 1)] + [path]

    def on_disk() -> list[bytes]:
        return [line for f in files if f.exists() for line in f.read_bytes().splitlines(keepends=True)]

    try:
        while failed < 3:  # the last page of the live file fills, then every write fails
            before = on_disk()
            try:
                log.append(ev(i, pad="p" * 100))
                acked.append(i)
            except EventLogError as err:
                assert "No space left on device" in str(err) and str(path) in str(err)
                failed += 1
                # Nothing torn, nothing lost (a rotation may have moved the oldest file out).
                after = on_disk()
                assert after == before[len(before) - len(after):], "a failed write changed the log"
                assert all(line.endswith(b"\n") for line in after)
                log.reopen_if_lost()  # a rotation may have lost the descriptor
            i += 1
            assert i < 1000, "the disk never filled"
        filler.unlink()
        for j in range(i, i + 20):  # space is back: appends and rotations work again
            log.append(ev(j, pad="p" * 100))
            acked.append(j)
    finally:
        log.close()
    got = [decode(line, SupervisorEvent).detail["seq"] for line in on_disk()]
    assert got == acked[-len(got):] and len(got) >= 12  # contiguous up to the last acknowledged line
    assert all(f.exists() and f.stat().st_size <= line_len * 6 for f in files)
    report = read_tail(path, max_events=1000)
    assert report.corrupt_lines == 0 and not report.torn_last_line


# -- the acceptance test: SIGKILL mid-write --------------------------------------------------------

# Appends forever; acknowledges each event on stdout only after append returned
# (what the supervisor does before it announces a change). Every BIG-th event is
# large, so that a write takes long enough to be cut by a kill.
CHILD = """
import os, sys
from rowpilot.protocol.messages import SupervisorEvent
from rowpilot.services.supervisor.eventlog import EventLog
path, first, big_every, big_bytes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
log = EventLog(path, max_bytes=1 << 40, backups=1)
i = first
while True:
    pad = "x" * (big_bytes if i % big_every == big_every - 1 else 10)
    log.append(SupervisorEvent(stamp=1.0 + i, kind="mode", detail={"seq": i, "to": "auto", "pad": pad}))
    os.write(1, b"%d\\n" % i)
    i += 1
"""
BIG_EVERY = 4
BIG_BYTES = 8 << 20


def _start_child(path: Path, first: int) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(first), str(BIG_EVERY), str(BIG_BYTES)],
                            stdout=subprocess.PIPE, cwd=REPO, env=env)


def _kill_mid_big_write(child: subprocess.Popen[bytes], path: Path) -> int:
    """Wait for the acknowledgement just before a big event, watch the file grow
    past it (the write has begun) and SIGKILL. Returns the last acknowledged seq."""
    assert child.stdout is not None
    while True:
        line = child.stdout.readline()
        assert line, "the writer died on its own"
        acked = int(line)
        if acked % BIG_EVERY == BIG_EVERY - 2:  # the next event is big
            break
    size_at_ack = path.stat().st_size
    while path.stat().st_size == size_at_ack:  # busy-watch: the big write starts
        if child.poll() is not None:
            break
    child.send_signal(signal.SIGKILL)
    child.wait()
    # Acknowledgements already in the pipe count too (appended before the kill).
    rest = child.stdout.read()
    child.stdout.close()
    return max([acked, *(int(x) for x in rest.split())])


def test_sigkill_mid_write_loses_no_acknowledged_line(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    acked_all: list[int] = []
    tears = 0
    first = 0
    rounds = 0
    while rounds < 3 or (tears == 0 and rounds < 12):
        rounds += 1
        child = _start_child(path, first)
        last_acked = _kill_mid_big_write(child, path)
        acked_all.extend(range(first, last_acked + 1))
        data = path.read_bytes()
        torn_on_disk = not data.endswith(b"\n")
        tears += torn_on_disk

        report = read_tail(path, max_events=10**6, tail_bytes=1 << 30)  # the whole file
        assert report.torn_last_line == torn_on_disk
        assert report.last_run is LastRun.CRASH and report.last_mode is Mode.AUTO
        found = seqs(report)
        # Every acknowledged event is there, in order, exactly once; at most the
        # one event being written at the kill is there beyond them (a completed write).
        assert found[: len(acked_all)] == acked_all
        assert len(found) - len(acked_all) in (0, 1)
        # Every complete line parses, except the torn ones a restart left in the middle.
        assert report.corrupt_lines == tears - int(torn_on_disk)
        acked_all = found  # a completed but unacknowledged line is on disk too
        first = found[-1] + 1
    assert tears >= 1, "no kill landed mid-write"
    # A writer after the last kill starts on a fresh line.
    with EventLog(path, max_bytes=1 << 40) as log:
        log.append(ev(first, EventKind.START))
    report = read_tail(path, max_events=3, tail_bytes=1 << 30)
    assert not report.torn_last_line and report.events[-1] == ev(first, EventKind.START)
    path.unlink()  # tens of MB
