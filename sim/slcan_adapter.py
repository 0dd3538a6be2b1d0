"""An slcan (Lawicel) USB-CAN adapter on a pseudo-terminal, for the simulator.

The bridge opens ``can.Bus(interface="slcan", channel=adapter.slave_path,
bitrate=500000)`` in another process; this side holds the pty master and behaves as
the adapter would with the steering ECU on its bus (no vcan needed: this machine has
no CAN kernel modules). The protocol itself is pure and lives in protocol/slcan.py;
this is only the asyncio shell around it:

* ``os.openpty()``, the slave put in raw mode (``tty.setraw``) so CR is not turned
  into LF and nothing is echoed. The adapter keeps its own slave fd open for its whole
  life: with no slave open, Linux makes the master read fail with EIO, and a host that
  closes and reopens the port (python-can after an error) would otherwise see the
  adapter vanish. Like a real USB-serial adapter it cannot tell that the host closed
  the port without sending ``C``; pyserial flushes the pty's input when it opens it,
  so a new host does not read frames queued for the old one.
* Bytes from the host are fed to :class:`SlcanAdapterParser`; each command is answered
  as :class:`SlcanAdapterState` decides; frames for the bus go to
  ``on_frame(arbitration_id, data, now)`` (only standard data frames: the bus has only
  the ECU on it, whose acceptance filter takes standard IDs; other frames are
  acknowledged and counted). With ``extended=True`` (an ISOBUS: 29-bit J1939
  identifiers) it is the other way round, and :meth:`send` sends extended frames.
* :meth:`send` delivers a bus frame to the host while the channel is open at the bus's
  bitrate. Writes never block the loop: what the pty cannot take is buffered up to
  ``max_pending_bytes``, beyond that frames are dropped and the DATA_OVERRUN flag is
  raised, as an adapter whose host stops reading does.
"""

from __future__ import annotations

import asyncio
import errno
import os
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

from rowpilot.protocol.slcan import (
    AdapterIdentity,
    CanFrame,
    Command,
    SlcanAdapterParser,
    SlcanAdapterState,
)

__all__ = ["AdapterStats", "FrameCallback", "SlcanPtyAdapter"]

FrameCallback = Callable[[int, bytes, float], None]

_READ_CHUNK = 4096


@dataclass(frozen=True)
class AdapterStats:
    bytes_in: int = 0
    frames_to_bus: int = 0  # standard data frames handed to on_frame
    frames_ignored: int = 0  # extended or remote frames: acknowledged, nobody listens
    frames_to_host: int = 0
    frames_not_delivered: int = 0  # send() while closed / wrong bitrate
    frames_dropped: int = 0  # host not reading: pending buffer full
    parse_errors: int = 0
    refused_commands: int = 0  # answered with BELL


class SlcanPtyAdapter:
    """The adapter. Create, then :meth:`start` on a running loop (or ``async with``)."""

    def __init__(
        self,
        on_frame: FrameCallback,
        *,
        bus_bitrate: int = 500_000,
        identity: AdapterIdentity | None = None,
        clock: Callable[[], float] = time.monotonic,
        max_pending_bytes: int = 16_384,
        history_length: int = 256,
        extended: bool = False,
    ) -> None:
        self._on_frame = on_frame
        self._extended = extended
        self._clock = clock
        self._max_pending = max_pending_bytes
        self._parser = SlcanAdapterParser()
        self._state = SlcanAdapterState(
            bus_bitrate=bus_bitrate, identity=identity if identity is not None else AdapterIdentity()
        )
        self._history: deque[Command] = deque(maxlen=history_length)
        self._pending = bytearray()
        self._stats = AdapterStats()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._writer_registered = False
        self._channel_open = asyncio.Event()
        self._channel_closed = asyncio.Event()
        self._channel_closed.set()
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master = master
        self._slave = slave
        self.slave_path = os.ttyname(slave)

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        """Start serving the host on the running loop."""
        if self._master < 0:
            raise RuntimeError("adapter is closed")
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._master, self._on_readable)

    def close(self) -> None:
        """Stop and release the pty (the host then reads EOF / errors, as on unplug)."""
        if self._loop is not None and self._master >= 0:
            self._loop.remove_reader(self._master)
            if self._writer_registered:
                self._loop.remove_writer(self._master)
        self._writer_registered = False
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    async def __aenter__(self) -> SlcanPtyAdapter:
        self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()

    # -- read-only view ------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._state.is_open

    @property
    def host_bitrate(self) -> int | None:
        return self._state.host_bitrate

    async def wait_channel(self, is_open: bool = True) -> None:
        """Wait until the host has opened (``O``/``L``) or closed (``C``) the channel."""
        await (self._channel_open if is_open else self._channel_closed).wait()

    @property
    def state(self) -> SlcanAdapterState:
        """The protocol state (bitrate, open, flags); for inspection only."""
        return self._state

    @property
    def history(self) -> tuple[Command, ...]:
        """The last commands the host sent, oldest first."""
        return tuple(self._history)

    @property
    def stats(self) -> AdapterStats:
        return replace(
            self._stats, parse_errors=self._parser.errors, refused_commands=self._state.refused
        )

    # -- host -> bus ---------------------------------------------------------------------

    def poll(self) -> None:
        """Take what the host has written by now (a device loop that was held off
        reads its input before it judges a timeout, as firmware would)."""
        if self._master >= 0:
            self._on_readable()

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, _READ_CHUNK)
        except BlockingIOError:
            return
        except OSError as err:
            if err.errno == errno.EIO:  # no slave open: cannot happen while we hold one
                return
            raise
        self._stats = replace(self._stats, bytes_in=self._stats.bytes_in + len(data))
        now = self._clock()
        for command in self._parser.feed(data):
            self._history.append(command)
            reply = self._state.handle(command)
            self._note_channel()
            self._write(reply.response)
            if reply.to_bus is not None:
                self._deliver(reply.to_bus, now)

    def _note_channel(self) -> None:
        opened, closed = (self._channel_open, self._channel_closed)
        if self._state.is_open and not opened.is_set():
            opened.set()
            closed.clear()
        elif not self._state.is_open and not closed.is_set():
            closed.set()
            opened.clear()

    def _deliver(self, frame: CanFrame, now: float) -> None:
        if frame.extended is not self._extended or frame.remote:
            self._stats = replace(self._stats, frames_ignored=self._stats.frames_ignored + 1)
            return
        self._stats = replace(self._stats, frames_to_bus=self._stats.frames_to_bus + 1)
        self._on_frame(frame.arbitration_id, frame.data, now)

    # -- bus -> host ---------------------------------------------------------------------

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """Deliver a standard data frame from the bus to the host. False when the host
        cannot receive it now (channel closed or at another bitrate) or it was dropped."""
        if self._master < 0:
            return False
        frame = CanFrame(arbitration_id, bytes(data), self._extended)
        line = self._state.frame_to_host(frame, int(self._clock() * 1000.0))
        if line is None:
            self._stats = replace(self._stats, frames_not_delivered=self._stats.frames_not_delivered + 1)
            return False
        if len(self._pending) + len(line) > self._max_pending:
            self._state.note_overrun()
            self._stats = replace(self._stats, frames_dropped=self._stats.frames_dropped + 1)
            return False
        self._write(line)
        self._stats = replace(self._stats, frames_to_host=self._stats.frames_to_host + 1)
        return True

    def _write(self, data: bytes) -> None:
        if self._master < 0 or not data:
            return
        if not self._pending:
            try:
                written = os.write(self._master, data)
            except BlockingIOError:
                written = 0
            data = data[written:]
            if not data:
                return
        self._pending.extend(data)
        if not self._writer_registered and self._loop is not None:
            self._loop.add_writer(self._master, self._on_writable)
            self._writer_registered = True

    def _on_writable(self) -> None:
        try:
            written = os.write(self._master, self._pending)
        except BlockingIOError:
            return
        del self._pending[:written]
        if not self._pending and self._loop is not None:
            self._loop.remove_writer(self._master)
            self._writer_registered = False
