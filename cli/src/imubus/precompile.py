"""`imubus precompile`: compile the calibrate and fuse kernels once, ahead of the services' first start.

numba compiles a kernel the first time it runs on a machine and keeps it in its cache (beside the
sources). Without this step a fresh install pays that at the first start: fuse up to 20 s for an
algorithm before its first attitude, calibrate about 5 s. `make` runs it once after installing.
"""

import argparse
import sys
import time

from imubus_contract import stopping


def add_parser(commands) -> None:
    """Register the `precompile` subcommand."""
    p = commands.add_parser(
        "precompile", help="compile the calibrate and fuse kernels once, so no service compiles at its first start",
        description=__doc__.split("\n\n", 1)[1].replace("\n", " "))
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Compile every kernel, saying which and how long each took; 0."""
    stopping.release()  # offline work: Ctrl-C interrupts it
    # Imported here: the other commands need none of this.
    from imubus_calibrate import service as calibrate_service
    from imubus_calibrate.convert import Conversion
    from imubus_calibrate.profiles import load_profile
    from imubus_calibrate.stillness import StillLimits
    from imubus_fuse import filters
    from imubus_fuse.service import warm

    def calibrate():
        calibrate_service.warm(Conversion(load_profile("acc_gyro")), StillLimits())

    steps = [("calibrate: conversion, bias tracking and rest test", calibrate)]
    steps += [(f"fuse: {name}", lambda name=name: warm(filters.create(name))) for name in filters.names()]
    started = time.monotonic()
    for k, (what, step) in enumerate(steps, 1):
        t0 = time.monotonic()
        step()
        print(f"imubus precompile: {what} ({k}/{len(steps)}) {time.monotonic() - t0:.1f} s", file=sys.stderr,
              flush=True)
    print(f"imubus precompile: done in {time.monotonic() - started:.0f} s", file=sys.stderr)
    return 0
