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

One writer per file (the supervisor); readers may read at any time.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.messages import Mode, SupervisorEvent, decode, encode
from rowpilot.services.runtime.errors import ServiceError
from rowpilot.services.supervisor.core import EventKind, LastRun

DEFAULT_TAIL_EVENTS = 100
# How far back read_tail looks in each file: enough for DEFAULT_TAIL_EVENTS
# ordinary events (a few hundred bytes each) without reading a 10 MB log.
DEFAULT_TAIL_BYTES = 256 * 1024


class EventLogError(ServiceError):
    """The event log's path cannot be created, written or read; names the path."""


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
        data = b"\n" + line if self._needs_newline else line
        try:
            _write_all(self._fd, data)
            os.fsync(self._fd)
        except OSError as err:
            # Part of the line may be on disk: start the next one on a fresh line.
            self._needs_newline = True
            self._size = self._size_on_disk()
            raise EventLogError(f"{self._path}: cannot append to the event log: {err}") from err
        self._size += len(data)
        self._needs_newline = False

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
        path = self._path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            created = not path.exists()
            fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as err:
            raise EventLogError(f"{path}: cannot open the event log for appending: {err}") from err
        self._fd = fd
        try:
            self._size = os.fstat(fd).st_size
            # A torn last line (killed mid-write): never glue the next event onto it.
            self._needs_newline = self._size > 0 and not _ends_with_newline(path, self._size)
            if created:
                _fsync_dir(path.parent)
        except OSError as err:
            self.close()
            raise EventLogError(f"{path}: cannot open the event log for appending: {err}") from err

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


def _parse_line(line: bytes) -> SupervisorEvent | None:
    try:
        return decode(line, SupervisorEvent)
    except MessageDecodeError:
        return None


def _read_end(path: Path, tail_bytes: int) -> tuple[bytes, bool] | None:
    """The last ``tail_bytes`` of ``path`` and whether that is the whole file; None if absent."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            start = max(0, size - tail_bytes)
            f.seek(start)
            return f.read(), start == 0
    except FileNotFoundError:
        return None
    except OSError as err:
        raise EventLogError(f"{path}: cannot read the event log: {err}") from err


def _ends_with_newline(path: Path, size: int) -> bool:
    with open(path, "rb") as f:
        f.seek(size - 1)
        return f.read(1) == b"\n"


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
