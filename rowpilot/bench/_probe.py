"""A do-nothing service on the real runtime, for liveliness benchmarks."""

import argparse
import asyncio
import sys

from rowpilot.services.runtime.service import add_common_arguments, run_service


async def _main(ctx):
    await asyncio.Event().wait()


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    sys.exit(run_service("probe", parser.parse_args(), _main))
