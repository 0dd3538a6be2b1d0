"""A minimal service on the real runtime (liveliness, diagnostics, signals), for
tests that need a process to kill. Usage: probe_service.py VEHICLE ENDPOINT."""

import argparse
import asyncio
import sys

from rowpilot.services.runtime.service import add_common_arguments, run_service


async def main(ctx):
    pub = ctx.bus.publisher(ctx.keys.prefix + "/probe/beat")
    while True:
        pub.put(b"{}")
        ctx.diag.tick("probe/beat", ctx.clock())
        await asyncio.sleep(0.05)


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    sys.exit(run_service("probe", parser.parse_args(), main))
