"""rowpilot recordings in MCAP: the one place that writes and reads them.

MCAP is the robotics log format Foxglove and others open (https://mcap.dev).
A rowpilot recording (docs/recording.md) holds:

- one channel per Zenoh key; the topic is the key itself
  (``rowpilot/<vehicle>/<domain>/<signal>``);
- message encoding ``"json"`` (the payload bytes exactly as published); for keys
  whose type rowpilot knows, a ``"jsonschema"`` schema generated from the msgspec
  type (``msgspec.json.schema``), so a viewer can list the fields and their units.
  Keys rowpilot does not type get no schema; a payload that is not JSON gets
  the encoding ``"application/octet-stream"``;
- ``log_time``: the Zenoh HLC timestamp of the sample in ns (the publisher's
  time) when the sample carries one, else the receipt time; ``publish_time``: the
  receipt time at the recorder (one clock for the whole file, the one replay
  schedules on); ``sequence``: the index of the sample in the file (mod 2^32);
- a metadata record ``"rowpilot"``: vehicle, key expression, rowpilot version,
  start time;
- derived channels for viewers (:meth:`RecordingWriter.add_derived`; the
  recorder's Foxglove channels, services/recorder/foxglove.py): schema names
  starting with ``foxglove.``, JSON with Foxglove's JSON schemas. The reader skips
  them unless asked (``derived=True``), so replay and report see what was published.

Durability: the mcap ``Writer`` buffers a chunk in memory. Here it writes into an
in-memory sink that reaches the file only on :meth:`RecordingWriter.flush`, which
closes the chunk and hands everything to the OS in one ``write``; the recorder
calls it every ``flush_interval_s`` (0.5 s), so a SIGKILL loses at most that
much, and a torn last write loses at most the last chunk. A file without its
footer (the process was killed) is still read: the reader streams records from
the start and stops at the first incomplete one.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Generator

import msgspec
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from rowpilot.services.recorder.analysis import message_type_for_key
from rowpilot.services.runtime.errors import ServiceError

log = logging.getLogger(__name__)

METADATA_NAME = "rowpilot"
OPAQUE_ENCODING = "application/octet-stream"
# Chunks close on size or on flush, whichever comes first. 256 KiB keeps zstd
# effective at full sensor rates (~60 kB/s) while a flush closes smaller ones.
DEFAULT_CHUNK_SIZE = 256 * 1024
_SEQUENCE_MOD = 2**32
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
# Schemas of channels derived for viewers (not published on Zenoh).
DERIVED_SCHEMA_PREFIX = "foxglove."

# What a record cut short by a kill looks like to the stream reader.
_TAIL_ERRORS = (McapError, struct.error, ValueError, EOFError, zstandard.ZstdError)


class RecordingError(ServiceError):
    """A recording that cannot be created, written or read; the message names the file."""


@dataclass(frozen=True)
class RecordedMessage:
    key: str
    payload: bytes
    log_time_ns: int  # Zenoh HLC time of the sample, else receipt time
    publish_time_ns: int  # receipt time at the recorder
    sequence: int  # index in the file, mod 2^32


def rowpilot_version() -> str:
    try:
        return importlib.metadata.version("rowpilot")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def recording_metadata(vehicle: str, keyexpr: str, start_time_s: float) -> dict[str, str]:
    """The ``rowpilot`` metadata record (MCAP metadata values are strings)."""
    start = datetime.datetime.fromtimestamp(start_time_s, tz=datetime.timezone.utc)
    return {
        "vehicle": vehicle,
        "keyexpr": keyexpr,
        "rowpilot_version": rowpilot_version(),
        "start_time": start.isoformat(),
        "start_time_ns": str(to_ns(start_time_s)),
    }


def to_ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def json_schema(msg_type: type[msgspec.Struct]) -> bytes:
    """JSON Schema of a message type, with the type itself at the root.

    msgspec returns ``{"$ref": "#/$defs/<Type>", "$defs": ...}``; viewers read the
    fields of the root object, so the type's definition is lifted to the root
    (nested types stay under ``$defs``, where the references point).
    """
    doc = msgspec.json.schema(msg_type)
    defs = doc.get("$defs", {})
    root = dict(defs.get(msg_type.__name__, doc))
    root.pop("$ref", None)
    if defs:
        root["$defs"] = defs
    root["$schema"] = JSON_SCHEMA_DIALECT
    return msgspec.json.encode(root)


def _is_json(payload: bytes) -> bool:
    try:
        msgspec.json.decode(payload)
    except (msgspec.DecodeError, RecursionError):  # a payload nested ~1000 deep recurses in msgspec
        return False
    return True


class _BatchingSink:
    """The stream the mcap Writer writes into: bytes wait in memory and reach the
    file in one ``os.write`` per :meth:`flush`, so what is on disk always ends on
    whole records unless the kill lands inside that one write."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._pending = bytearray()
        self._written = 0

    def write(self, data: bytes) -> int:
        self._pending += data
        return len(data)

    def tell(self) -> int:
        return self._written + len(self._pending)

    def flush(self) -> None:
        data = bytes(self._pending)
        self._pending.clear()
        done = 0
        while done < len(data):
            done += os.write(self._fd, data[done:])
        self._written += done


class RecordingWriter:
    """Writes one recording. Use as a context manager; :meth:`close` writes the footer."""

    def __init__(self, path: str | os.PathLike[str], *, vehicle: str, keyexpr: str,
                 start_time_s: float, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 overwrite: bool = False) -> None:
        self.path = Path(path)
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            self._fd = os.open(self.path, flags, 0o644)
        except OSError as err:
            raise RecordingError(f"cannot create {self.path}: {err.strerror or err}") from err
        self._sink = _BatchingSink(self._fd)
        self._writer = Writer(self._sink, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._channels: dict[str, int] = {}
        self._schemas: dict[type[msgspec.Struct], int] = {}
        self._derived_channels: dict[str, int] = {}
        self._derived_schemas: dict[str, int] = {}
        self._closed = False
        self.samples = 0
        self.derived = 0
        self.payload_bytes = 0
        self._writer.start(profile="", library=f"rowpilot/{rowpilot_version()} {LIBRARY_IDENTIFIER}")
        self._writer.add_metadata(METADATA_NAME, recording_metadata(vehicle, keyexpr, start_time_s))
        self.flush()  # header and metadata on disk at once: a file killed early still opens

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def add(self, key: str, payload: bytes, *, received_s: float, hlc_s: float | None = None) -> None:
        """Append one sample (``hlc_s``: its Zenoh timestamp, UNIX seconds)."""
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channels[key] = self._register(key, payload)
        received_ns = to_ns(received_s)
        self._writer.add_message(
            channel_id=channel,
            log_time=to_ns(hlc_s) if hlc_s is not None else received_ns,
            data=payload,
            publish_time=received_ns,
            sequence=self.samples % _SEQUENCE_MOD,
        )
        self.samples += 1
        self.payload_bytes += len(payload)

    def add_derived(self, topic: str, schema_name: str, schema_data: bytes, payload: bytes, *,
                    log_time_s: float, received_s: float) -> None:
        """Append a message of a channel derived for viewers (JSON, JSON Schema
        ``schema_data`` named ``schema_name``, e.g. ``foxglove.LocationFix``). It
        counts apart from the samples (``derived``) and has its own sequence."""
        channel = self._derived_channels.get(topic)
        if channel is None:
            schema_id = self._derived_schemas.get(schema_name)
            if schema_id is None:
                schema_id = self._derived_schemas[schema_name] = self._writer.register_schema(
                    name=schema_name, encoding=SchemaEncoding.JSONSchema, data=schema_data)
            channel = self._derived_channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id)
        self._writer.add_message(channel_id=channel, log_time=to_ns(log_time_s), data=payload,
                                 publish_time=to_ns(received_s), sequence=self.derived % _SEQUENCE_MOD)
        self.derived += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (survives a kill)."""
        try:
            self._writer.flush()
        except OSError as err:
            raise RecordingError(f"cannot write {self.path}: {err.strerror or err}") from err

    def sync(self) -> None:
        """fsync what :meth:`flush` wrote (survives a power cut). Safe from a worker thread."""
        try:
            os.fsync(self._fd)
        except OSError as err:
            raise RecordingError(f"cannot sync {self.path}: {err.strerror or err}") from err

    def close(self) -> None:
        """Write the summary and footer, sync and close. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._sink.flush()
            os.fsync(self._fd)
        except OSError as err:
            raise RecordingError(f"cannot finish {self.path}: {err.strerror or err}") from err
        finally:
            os.close(self._fd)

    def _register(self, key: str, payload: bytes) -> int:
        msg_type = message_type_for_key(key)
        if msg_type is not None:
            schema_id, encoding = self._schema_id(msg_type), MessageEncoding.JSON
        elif _is_json(payload):
            schema_id, encoding = 0, MessageEncoding.JSON
        else:
            schema_id, encoding = 0, OPAQUE_ENCODING
        return self._writer.register_channel(topic=key, message_encoding=encoding, schema_id=schema_id)

    def _schema_id(self, msg_type: type[msgspec.Struct]) -> int:
        schema_id = self._schemas.get(msg_type)
        if schema_id is None:
            schema_id = self._schemas[msg_type] = self._writer.register_schema(
                name=f"rowpilot.{msg_type.__name__}", encoding=SchemaEncoding.JSONSchema,
                data=json_schema(msg_type))
        return schema_id


class RecordingReader:
    """Streams the messages of a recording in file (receipt) order.

    Works on a file without summary or footer (recorder killed): records are read
    from the start and reading stops at the first incomplete one. After
    iterating, ``complete`` says whether the footer was there and ``truncated``
    whether an incomplete tail was dropped. ``metadata`` is the ``rowpilot``
    metadata record (read before the first message). ``derived``: also yield the
    messages of derived channels (schema names starting ``foxglove.``), which are
    not what was published and are skipped by default.
    """

    def __init__(self, path: str | os.PathLike[str], *, derived: bool = False) -> None:
        self.path = Path(path)
        self.derived = derived
        self.metadata: dict[str, str] = {}
        self.complete = False
        self.truncated = False

    def __iter__(self) -> Generator[RecordedMessage, None, None]:
        try:
            stream = open(self.path, "rb")
        except OSError as err:
            raise RecordingError(f"cannot open {self.path}: {err.strerror or err}") from err
        with stream:
            yield from self._messages(StreamReader(stream, validate_crcs=True))

    def _messages(self, reader: StreamReader) -> Generator[RecordedMessage, None, None]:
        topics: dict[int, str] = {}
        derived_schemas: set[int] = set()
        skipped: set[int] = set()
        started = False
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except _TAIL_ERRORS as err:
                if not started:
                    reason = str(err) or "too short"
                    raise RecordingError(f"{self.path} is not an MCAP recording: {reason}") from err
                if self.complete:
                    return  # only the closing magic after the footer is missing
                self.truncated = True
                log.warning("%s ends in an incomplete record (recorder killed?); read up to it",
                            self.path)
                return
            if isinstance(record, Header):
                started = True
            elif isinstance(record, Schema):
                if record.name.startswith(DERIVED_SCHEMA_PREFIX):
                    derived_schemas.add(record.id)
            elif isinstance(record, Channel):
                topics[record.id] = record.topic
                if record.schema_id in derived_schemas and not self.derived:
                    skipped.add(record.id)
            elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                self.metadata = dict(record.metadata)
            elif isinstance(record, Message):
                if record.channel_id in skipped:
                    continue
                topic = topics.get(record.channel_id)
                if topic is None:
                    raise RecordingError(f"{self.path}: message on undeclared channel {record.channel_id}")
                yield RecordedMessage(topic, bytes(record.data), record.log_time, record.publish_time,
                                      record.sequence)
            elif isinstance(record, Footer):
                self.complete = True


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``rowpilot`` metadata of a recording (reads only up to the first message)."""
    reader = RecordingReader(path)
    messages = iter(reader)
    try:
        next(messages, None)
    finally:
        messages.close()
    return reader.metadata
