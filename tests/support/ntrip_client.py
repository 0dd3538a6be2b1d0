"""Run ``rowpilot ntrip``'s main on a FakeBus against a caster on loopback (tests)."""

from __future__ import annotations

import asyncio
import time

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.ntrip import main as ntrip_main
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import default_vehicle_config, replace_section
from rowpilot.services.runtime.service import serve

FIX = m.GnssFix(stamp=1.0, lat_deg=39.9012345, lon_deg=116.3054321, alt_m=50.2, quality=4, sats=17, hdop=0.7,
                utc_tod_s=3723.5)


async def run_client(caster: CasterEmulator, until, timeout_s: float = 15.0, **ntrip) -> FakeBus:
    """Run the ntrip service on a FakeBus until ``until(bus)`` holds."""
    cfg = default_vehicle_config("nt")
    n = replace_section(cfg.ntrip, **{"caster": f"127.0.0.1:{caster.port}", "gga_interval_s": 0.3,
                                      "stall_timeout_s": 1.0, "backoff_initial_s": 0.1, **ntrip})
    cfg = replace_section(cfg, ntrip=n)
    bus, stop = FakeBus(), asyncio.Event()
    keys = KeySpace("nt")

    async def feed_fixes() -> None:
        pub = bus.publisher(keys.key(Signal.GNSS_FIX))
        while not stop.is_set():
            pub.send(FIX)
            await asyncio.sleep(0.1)

    async def watch() -> None:
        deadline = time.monotonic() + timeout_s
        while not until(bus) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        stop.set()

    await asyncio.gather(serve("ntrip", cfg, ntrip_main.main, bus=bus, stop=stop), feed_fixes(), watch())
    return bus


def published(bus: FakeBus, signal: Signal, kind: type) -> list:
    key = KeySpace("nt").key(signal)
    return [m.decode(p, kind) for k, p in bus.published if k == key]


def frames_of(bus: FakeBus) -> list[bytes]:
    return [f for msg in published(bus, Signal.GNSS_RTCM, m.RtcmFrames) for f in msg.frames]


