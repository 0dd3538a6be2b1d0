"""Serial devices (real ports, pseudo-terminals, pyserial URLs) as asyncio byte streams.

One place for the device-handling rules every reader shares: open with pyserial
(``serial_for_url``, so ``/dev/ttyUSB0``, ``/dev/pts/7``, ``socket://host:port``
and ``loop://`` all work), read whatever is available as soon as the descriptor
is readable (no polling delay), and when the device fails or disappears (an
unplugged USB adapter), log once, report the state change, and reopen with
backoff until it is back. Bytes are stamped at receipt on the monotonic clock.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Callable

import serial

from rowpilot.services.runtime.errors import DeviceError

log = logging.getLogger(__name__)

DataHandler = Callable[[bytes, float], None]
StateHandler = Callable[[bool, str], None]


@dataclass(frozen=True)
class SerialSettings:
    port: str
    baud: int
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    read_size: int = 4096


class SerialLink:
    """A serial device kept open: ``run()`` reads until cancelled, reopening on failure."""

    def __init__(self, settings: SerialSettings, on_data: DataHandler,
                 on_state: StateHandler | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._on_data = on_data
        self._on_state = on_state or (lambda _up, _why: None)
        self._clock = clock
        self._port: serial.SerialBase | None = None
        self.connected = False
        self.reconnects = 0
        self.bytes_in = 0
        self.bytes_out = 0

    def _open(self) -> serial.SerialBase:
        try:
            return serial.serial_for_url(self.settings.port, baudrate=self.settings.baud, timeout=0,
                                         write_timeout=0.5, exclusive=None)
        except (serial.SerialException, OSError, ValueError) as err:
            raise DeviceError(f"cannot open {self.settings.port}: {err}") from err

    def write(self, data: bytes) -> None:
        """Write to the device now; raises DeviceError when it is not open or fails."""
        port = self._port
        if port is None:
            raise DeviceError(f"{self.settings.port} is not connected")
        try:
            port.write(data)
        except (serial.SerialException, OSError) as err:
            raise DeviceError(f"write to {self.settings.port} failed: {err}") from err
        self.bytes_out += len(data)

    def out_waiting(self) -> int:
        """Bytes written and not yet sent on the line (0 when unknown or closed)."""
        port = self._port
        if port is None:
            return 0
        try:
            return int(port.out_waiting)
        except (serial.SerialException, OSError, NotImplementedError, AttributeError, TypeError):
            return 0

    async def run(self) -> None:
        delay = self.settings.backoff_initial_s
        logged_down = False
        while True:
            try:
                port = self._open()
            except DeviceError as err:
                if not logged_down:
                    log.warning("%s; retrying with backoff", err)
                    self._on_state(False, str(err))
                    logged_down = True
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, self.settings.backoff_max_s)
                continue
            if logged_down or self.reconnects:
                log.info("%s is back", self.settings.port)
            self._port = port
            self.connected = True
            self._on_state(True, "connected")
            delay = self.settings.backoff_initial_s
            try:
                reason = await self._pump(port)
            finally:
                self._port = None
                self.connected = False
                try:
                    port.close()
                except (serial.SerialException, OSError):
                    pass
            log.warning("%s lost: %s; reopening", self.settings.port, reason)
            self._on_state(False, reason)
            logged_down = True
            self.reconnects += 1
            await asyncio.sleep(delay)

    async def _pump(self, port: serial.SerialBase) -> str:
        """Read until the device fails; returns why."""
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[str] = loop.create_future()
        try:
            fd = port.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException, OSError):
            return await self._pump_polling(port)

        def readable() -> None:
            try:
                waiting = port.in_waiting
                data = port.read(min(max(waiting, 1), self.settings.read_size))
            except (serial.SerialException, OSError, TypeError) as err:
                # pyserial reports a vanished device as "readiness to read but no data"
                if not failed.done():
                    failed.set_result(str(err) or type(err).__name__)
                return
            if data:
                self.bytes_in += len(data)
                self._on_data(data, self._clock())

        loop.add_reader(fd, readable)
        try:
            return await failed
        finally:
            loop.remove_reader(fd)

    async def _pump_polling(self, port: serial.SerialBase) -> str:
        # Devices without a descriptor (pyserial's loop:// for instance).
        while True:
            try:
                data = port.read(self.settings.read_size)
            except (serial.SerialException, OSError) as err:
                return str(err)
            if data:
                self.bytes_in += len(data)
                self._on_data(data, self._clock())
            else:
                await asyncio.sleep(0.002)
