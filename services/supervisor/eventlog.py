"""The supervisor's append-only event log: one JSON line per event, on disk.

docs/design.md ("Safety rules"): every mode change and alarm goes to an event log that
survives a kill -9 and a power cut. So:

- :meth:`EventLog.append` writes one line with a single ``os.write`` on an
  ``O_APPEND`` descriptor (no user-space buffer to lose) and ``os.fsync``\\ s it
  before returning; callers announce a change only after ``append`` returns, so
  nothing announced can be missing from the log.
- Rotation by size: ``path`` -> ``path.1`` -> ... -> ``path.<backups>`` (the
  oldest is dropped), a new ``path`` is created and the directory is fsynced, so
  the renames and the new file survive a power cut too.
- A kill mid-write can leave a torn last line. :func:`read_tail` reports it
  (``torn_last_line``) and never raises on content; the next :class:`EventLog`
  starts its first line on a fresh line, never glued onto the torn one.
- A write that fails (a full disk: part of the line may have reached the file)
  is undone: the file is truncated back to where the write began, so a failure
  leaves no torn line behind. After a failure, :meth:`EventLog.reopen_if_lost`
  reopens the path if the descriptor was lost or the file moved away.
- Only a regular file can be the log: :func:`check_path` refuses a device
  (``/dev/full``), a FIFO, a socket or a directory, a parent that is not a
  directory, a path under /proc or /sys and a read-only file system, with an
  :class:`EventLogPathError` (a :class:`ConfigError`) naming the path and why.
  A missing file (and missing directories) is fine: it is created.
- :func:`read_tail` reads at most ``tail_bytes`` from the end of each of the two
  files it looks at, whatever their size: 512 KiB at most by default.

One writer per file (the supervisor); readers may read at any time.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

import msgspec

from rowpilot.protocol.messages import Mode, SupervisorEvent, encode
from rowpilot.services.runtime.errors import ConfigError, ServiceError
from rowpilot.services.supervisor.core import EventKind, LastRun

DEFAULT_TAIL_EVENTS = 100
# How far back read_tail looks in each file (the log and path.1), so the most it
# reads at start is 2 x 256 KiB whatever the log's size (a 1 GB log, a log on a
# device that never ends). The start needs only the last run's end: the last
# events up to a start or a shutdown. An event is 150-600 bytes (an alarm or a
# trip naming every failing rule is the longest), so DEFAULT_TAIL_EVENTS of
# them fit in 60 KiB; 256 KiB leaves four times that.
DEFAULT_TAIL_BYTES = 256 * 1024
# Kernel file systems: a file there is not storage (writes fail or vanish).
_KERNEL_ROOTS = (Path("/proc"), Path("/sys"))


class EventLogError(ServiceError):
    """The event log's path cannot be created, written or read; names the path."""


class EventLogPathError(EventLogError, ConfigError):
    """The path can never hold the event log (not a regular file, a parent that
    is not a directory, /proc, /sys, a read-only file system): a configuration
    error, so the supervisor refuses to start (exit 2). Names the path and why."""


def check_path(path: str | os.PathLike[str]) -> Path:
    """``path`` if it can hold the event log; raises :class:`EventLogPathError`
    naming it and why not. Creates nothing: a missing file and missing
    directories are fine (:class:`EventLog` creates them)."""
    path = Path(path)
    try:
        real = Path(os.path.realpath(path))
    except OSError as err:  # a symlink loop
        raise EventLogPathError(f"{path}: cannot be the event log: {err.strerror or err}") from err
    for root in _KERNEL_ROOTS:
        if real == root or root in real.parents:
            raise EventLogPathError(f"{path}: the event log cannot be under {root} "
                                    "(a kernel file system, not storage)")
    st = _stat(path)
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            raise EventLogPathError(f"{path}: the event log must be a regular file, not {_file_kind(st.st_mode)}")
        _check_writable(path, path, "the event log")
        return path
    for ancestor in path.absolute().parents:  # the nearest one that exists
        st = _stat(ancestor)
        if st is None:
            continue
        if not stat.S_ISDIR(st.st_mode):
            raise EventLogPathError(f"{path}: the event log's parent {ancestor} is not a directory "
                                    f"(it is {_file_kind(st.st_mode)})")
        _check_writable(path, ancestor, "its directory")
        break
    return path


def _stat(path: Path) -> os.stat_result | None:
    """os.stat, None if nothing is there (also when a parent is a file: the
    caller walks up and names it)."""
    try:
        return os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as err:
        raise EventLogPathError(f"{path}: cannot be the event log: {err.strerror or err}") from err


def _check_writable(path: Path, where: Path, what: str) -> None:
    try:
        read_only = bool(os.statvfs(where).f_flag & os.ST_RDONLY)
    except OSError as err:
        raise EventLogPathError(f"{path}: cannot be the event log: {where}: {err.strerror or err}") from err
    if read_only:
        raise EventLogPathError(f"{path}: the event log cannot be written: {what} {where} "
                                "is on a read-only file system")
    if not os.access(where, os.W_OK):
        raise EventLogPathError(f"{path}: the event log cannot be written: {what} {where} "
                                "is not writable (permission denied)")


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISREG, "a regular file"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return name
    return "not a regular file"


@dataclass(frozen=True)
class TailReport:
    """What :func:`read_tail` found at the end of a log (and its first backup)."""

    path: str
    events: tuple[SupervisorEvent, ...]  # the last ones, oldest first
    torn_last_line: bool  # the last line is unterminated or not a valid event
    corrupt_lines: int  # complete lines before the last that did not parse
    last_run: LastRun
    last_mode: Mode | None  # the mode the last run was in when it ended (None: unknown)


class EventLog:
    """Appends :class:`SupervisorEvent` lines to ``path``, fsynced, rotated by size."""

    def __init__(self, path: str | os.PathLike[str], max_bytes: int, backups: int = 5) -> None:
        if max_bytes < 1:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        if backups < 1:
            raise ValueError(f"backups must be at least 1 (rotation must not delete the log), got {backups}")
        self._path = Path(path)
        self._max_bytes = max_bytes
        self._backups = backups
        self._fd: int | None = None
        self._size = 0
        self._needs_newline = False
        self._open()

    @property
    def path(self) -> Path:
        return self._path

    @property
    def is_open(self) -> bool:
        return self._fd is not None

    def append(self, event: SupervisorEvent) -> None:
        """Write ``event`` as one JSON line and fsync it; raises :class:`EventLogError`."""
        self.append_many((event,))

    def append_many(self, events: "tuple[SupervisorEvent, ...] | list[SupervisorEvent]") -> None:
        """Write several events (one line each) with one write and one fsync: the
        events of one decision (a trip: mode change + alarm) cost one disk flush."""
        if not events:
            return
        line = b"".join(encode(event) + b"\n" for event in events)
        if self._fd is None:
            raise EventLogError(f"{self._path}: event log is closed")
        if self._size > 0 and self._size + len(line) > self._max_bytes:
            self._rotate()
        fd = self._fd
        assert fd is not None  # _rotate reopens or raises
        data = b"\n" + line if self._needs_newline else line
        try:
            before = os.fstat(fd).st_size
        except OSError as err:
            raise EventLogError(f"{self._path}: cannot append to the event log: {err}") from err
        try:
            _write_all(fd, data)
            os.fsync(fd)
        except OSError as err:
            self._undo(fd, before)
            raise EventLogError(f"{self._path}: cannot append to the event log: {err}") from err
        self._size = before + len(data)
        self._needs_newline = False

    def free_bytes(self) -> int | None:
        """Room left on the log's file system for this process (None: unknown)."""
        try:
            st = os.fstatvfs(self._fd) if self._fd is not None else os.statvfs(self._path.parent)
        except OSError:
            return None
        # root may use the blocks a file system reserves for it (ext4: 5 %)
        blocks = st.f_bfree if os.geteuid() == 0 else st.f_bavail
        return blocks * st.f_frsize

    def reopen_if_lost(self) -> None:
        """After a failure, before trying again: open ``path`` anew if the
        descriptor was lost (a rotation that could not create the new file) or
        ``path`` now names another file or none (moved or deleted to free space:
        appending to the old descriptor would write into a file nobody reads).
        Raises :class:`EventLogError` if it cannot be opened."""
        if self._fd is None or not self._path_is_ours():
            self.close()
            self._open()

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------

    def _open(self) -> None:
        path = check_path(self._path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            created = not path.exists()
            # O_NONBLOCK: a FIFO put there since the check must not block the open
            # (no effect on a regular file). Read-write for the torn-line check.
            fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC | os.O_NONBLOCK, 0o644)
        except OSError as err:
            raise EventLogError(f"{path}: cannot open the event log for appending: {err}") from err
        self._fd = fd
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                self.close()
                raise EventLogPathError(f"{path}: the event log must be a regular file, "
                                        f"not {_file_kind(st.st_mode)}")
            os.set_blocking(fd, True)
            self._size = st.st_size
            # A torn last line (killed mid-write): never glue the next event onto it.
            self._needs_newline = self._size > 0 and os.pread(fd, 1, self._size - 1) != b"\n"
            if created:
                _fsync_dir(path.parent)
        except OSError as err:
            self.close()
            raise EventLogError(f"{path}: cannot open the event log for appending: {err}") from err

    def _undo(self, fd: int, before: int) -> None:
        """A failed write: cut the file back to ``before`` (a full disk lets part of
        the data through), so no torn line is left. If even that fails, the next
        line starts on a fresh line."""
        try:
            os.ftruncate(fd, before)
            os.fsync(fd)
            self._size = before
        except OSError:
            self._needs_newline = True
            self._size = self._size_on_disk()

    def _path_is_ours(self) -> bool:
        """Whether ``path`` still names the file the descriptor writes to."""
        if self._fd is None:
            return False
        try:
            here, ours = os.stat(self._path), os.fstat(self._fd)
        except OSError:
            return False
        return (here.st_dev, here.st_ino) == (ours.st_dev, ours.st_ino)

    def _rotate(self) -> None:
        """path -> path.1 -> ... -> path.<backups>; then a fresh path."""
        self.close()
        path = self._path
        try:
            for index in range(self._backups - 1, 0, -1):
                older = _backup(path, index)
                if older.exists():
                    os.replace(older, _backup(path, index + 1))
            os.replace(path, _backup(path, 1))
        except OSError as err:
            self._open()  # keep appending to whatever is at path rather than lose events
            raise EventLogError(f"{path}: cannot rotate the event log: {err}") from err
        self._open()  # creates the new file and fsyncs the directory: renames included

    def _size_on_disk(self) -> int:
        try:
            return os.fstat(self._fd).st_size if self._fd is not None else 0
        except OSError:
            return self._size


def read_tail(path: str | os.PathLike[str], max_events: int = DEFAULT_TAIL_EVENTS,
              tail_bytes: int = DEFAULT_TAIL_BYTES) -> TailReport:
    """The last ``max_events`` events of the log at ``path`` and how its last run ended.

    Looks into ``path.1`` too when ``path`` holds fewer events (just rotated, or
    the supervisor died between rotating and writing). Never raises on content;
    raises :class:`EventLogError` only when an existing file cannot be read.
    """
    path = Path(path)
    primary = _read_end(path, tail_bytes)
    events, torn, corrupt = _parse(primary) if primary is not None else ([], False, 0)
    backup = None
    if len(events) < max_events:
        backup = _read_end(_backup(path, 1), tail_bytes)
        if backup is not None:
            older, _older_torn, older_corrupt = _parse(backup)
            # A torn line in a rotated file was followed by a fresh line: corrupt, not last.
            corrupt += older_corrupt + int(_older_torn)
            events = older + events
    events = events[-max_events:] if max_events > 0 else []
    # The rotation writes the new file's first line right after creating it; an
    # empty primary next to a backup means the run died in between.
    rotated_then_died = primary is not None and not primary[0] and backup is not None
    last_run = _last_run(events, torn or rotated_then_died)
    return TailReport(path=str(path), events=tuple(events), torn_last_line=torn, corrupt_lines=corrupt,
                      last_run=last_run, last_mode=_last_mode(events))


def _last_run(events: list[SupervisorEvent], died_mid_write: bool) -> LastRun:
    """A clean run's last line is its shutdown event; anything else is a crash."""
    if not events:
        return LastRun.CRASH if died_mid_write else LastRun.NONE
    if events[-1].kind == EventKind.SHUTDOWN.value and not died_mid_write:
        return LastRun.CLEAN
    return LastRun.CRASH


def _last_mode(events: list[SupervisorEvent]) -> Mode | None:
    """The mode at the end: the last mode change's target; a start or a shutdown
    means manual (a run starts in manual, a shutdown drops to manual)."""
    for event in reversed(events):
        if event.kind in (EventKind.START.value, EventKind.SHUTDOWN.value):
            return Mode.MANUAL
        if event.kind == EventKind.MODE.value:
            try:
                return Mode(event.detail.get("to"))
            except ValueError:
                continue
    return None


def _parse(chunk: tuple[bytes, bool]) -> tuple[list[SupervisorEvent], bool, int]:
    """(events, torn last line, corrupt earlier lines) of a file's end. Blank lines
    are ignored; the last line is torn if it is unterminated or not an event."""
    data, from_start = chunk
    pieces = data.split(b"\n")
    if not from_start:
        if len(pieces) == 1:
            return [], True, 0  # the whole chunk lies inside one unterminated line
        pieces = pieces[1:]  # the first piece starts mid-line
    unterminated = pieces.pop()  # b"" when the data ends with a newline
    events: list[SupervisorEvent] = []
    corrupt = 0
    last_bad = False
    for line in pieces:
        if not line.strip():
            continue
        event = _parse_line(line)
        last_bad = event is None
        if event is None:
            corrupt += 1
        else:
            events.append(event)
    if unterminated.strip():
        return events, True, corrupt
    if last_bad:
        return events, True, corrupt - 1
    return events, False, corrupt


# The log's lines are read back with the log's own decoder, not protocol.decode:
# decode is for payloads off the network and refuses one over its per-type cap
# (a SupervisorEvent over 64 KiB), but a line the writer acknowledged must read
# back whatever its size, or read_tail would count it corrupt and drop it (an
# acknowledged event lost to the start). The reader bounds itself: a line is at
# most the tail_bytes read_tail reads from the file.
_LINE_DECODER = msgspec.json.Decoder(SupervisorEvent)


def _parse_line(line: bytes) -> SupervisorEvent | None:
    """The event on ``line``; None if it is not one (never raises on content)."""
    try:
        return _LINE_DECODER.decode(line)
    except Exception:  # noqa: BLE001 - not JSON, not an event, nested too deep (RecursionError), ...
        return None


def _read_end(path: Path, tail_bytes: int) -> tuple[bytes, bool] | None:
    """The last ``tail_bytes`` of ``path`` (never more, even if it grows meanwhile)
    and whether that is the whole file; None if absent. Only a regular file: a
    device such as /dev/full has no end and would be read forever."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    except OSError as err:
        raise EventLogError(f"{path}: cannot read the event log: {err}") from err
    if not stat.S_ISREG(st.st_mode):
        raise EventLogPathError(f"{path}: the event log must be a regular file, not {_file_kind(st.st_mode)}")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
    except FileNotFoundError:
        return None
    except OSError as err:
        raise EventLogError(f"{path}: cannot read the event log: {err}") from err
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # replaced since the stat
            raise EventLogPathError(f"{path}: the event log must be a regular file, "
                                    f"not {_file_kind(st.st_mode)}")
        start = max(0, st.st_size - max(0, tail_bytes))
        return _pread_all(fd, st.st_size - start, start), start == 0
    except OSError as err:
        raise EventLogError(f"{path}: cannot read the event log: {err}") from err
    finally:
        os.close(fd)


def _pread_all(fd: int, count: int, offset: int) -> bytes:
    """``count`` bytes at ``offset`` (fewer if the file is shorter): never more."""
    chunks: list[bytes] = []
    while count > 0:
        chunk = os.pread(fd, min(count, 1 << 20), offset)
        if not chunk:
            break
        chunks.append(chunk)
        count -= len(chunk)
        offset += len(chunk)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def _fsync_dir(directory: Path) -> None:
    """Make renames and new entries in ``directory`` durable (POSIX)."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _backup(path: Path, index: int) -> Path:
    return path.with_name(f"{path.name}.{index}")
