"""SerialLink on real pseudo-terminals: data, unplug, replug without a restart."""

import asyncio

import pytest

from rowpilot.services.runtime.serial_link import SerialLink, SerialSettings
from support.pty_device import PtyDevice


async def test_reads_and_survives_replug(tmp_path):
    dev = PtyDevice(tmp_path / "ttyGNSS")
    got: asyncio.Queue[bytes] = asyncio.Queue()
    states: asyncio.Queue[bool] = asyncio.Queue()
    link = SerialLink(SerialSettings(str(dev.link), 115200, backoff_initial_s=0.02, backoff_max_s=0.1),
                      lambda data, _t: got.put_nowait(data), lambda up, _why: states.put_nowait(up))
    task = asyncio.create_task(link.run())
    try:
        assert await asyncio.wait_for(states.get(), 5) is True
        dev.write(b"hello\r\n")
        data = b""
        while b"hello\r\n" not in data:
            data += await asyncio.wait_for(got.get(), 5)
        dev.unplug()
        assert await asyncio.wait_for(states.get(), 5) is False
        dev.plug()
        # the link may log more failures before the new device is found
        while not await asyncio.wait_for(states.get(), 5):
            pass
        dev.write(b"again\r\n")
        data = b""
        while b"again\r\n" not in data:
            data += await asyncio.wait_for(got.get(), 5)
        assert link.reconnects >= 1
        link.write(b"up")
        assert await asyncio.wait_for(asyncio.to_thread(_read_until, dev, b"up"), 5)
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        dev.close()


def _read_until(dev: PtyDevice, want: bytes) -> bool:
    import time

    buf = b""
    deadline = time.monotonic() + 5
    while want not in buf and time.monotonic() < deadline:
        buf += dev.read_available()
        time.sleep(0.01)
    return want in buf


async def test_missing_device_reports_down_then_connects(tmp_path):
    states: asyncio.Queue[tuple[bool, str]] = asyncio.Queue()
    link = SerialLink(SerialSettings(str(tmp_path / "absent"), 9600, backoff_initial_s=0.02, backoff_max_s=0.05),
                      lambda *_: None, lambda up, why: states.put_nowait((up, why)))
    task = asyncio.create_task(link.run())
    try:
        up, why = await asyncio.wait_for(states.get(), 5)
        assert up is False and "absent" in why
        dev = PtyDevice(tmp_path / "absent")
        up, _ = await asyncio.wait_for(states.get(), 5)
        assert up is True
        dev.close()
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
