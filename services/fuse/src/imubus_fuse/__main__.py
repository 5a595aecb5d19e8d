"""imubus-fuse: fuse calibrated samples into attitude, live over Zenoh or offline from a CSV file."""

import argparse
import sys
import textwrap

from imubus_contract.csvio import CsvError
from imubus_contract.service import make_parser

from . import filters, offline

DESCRIPTION = ("Fuse calibrated IMU samples into attitude. Live (default): subscribe to "
               "imu/<device>/calibrated and publish imu/<device>/attitude/<algorithm>. "
               "Offline (--input): read a CSV of calibrated samples and write a CSV of attitude.")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the help, and the parameter list in the epilog kept as written."""


def build_parser() -> argparse.ArgumentParser:
    """The imubus-fuse command line: the common service options plus the fusion ones."""
    p = make_parser("fuse", textwrap.fill(DESCRIPTION, 80))
    p.formatter_class = _HelpFormatter
    p.epilog = "algorithm parameters (--param NAME=VALUE):\n" + "\n".join(
        f"  {name}:\n" + "\n".join(f"    {line}" for line in filters.get(name).Params.describe().splitlines())
        for name in filters.names())
    # One line on stderr, no usage dump: errors must be easy to read in logs and scripts.
    p.error = lambda message: p.exit(2, f"{p.prog}: error: {message} (see --help)\n")
    g = p.add_argument_group("fusion")
    g.add_argument("--algorithm", default="starlino", choices=filters.names(),
                   help="fusion algorithm")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an algorithm parameter (repeatable); see the list below")
    g.add_argument("--list-algorithms", action="store_true",
                   help="print the available algorithm names, comma-separated, and exit")
    o = p.add_argument_group("offline", "process a file instead of the bus")
    o.add_argument("--input", metavar="CAL.csv",
                   help="CSV of calibrated samples: columns t,ax,ay,az,gx,gy,gz (s, m/s², rad/s)")
    o.add_argument("--output", metavar="ATT.csv",
                   help="CSV of attitude to write (with --input): columns t,qw,qx,qy,qz,rx,ry,rz")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (0 ok, 2 bad usage or input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list_algorithms:
        print(",".join(filters.names()))
        return 0

    def fail(message: str) -> int:
        print(f"{parser.prog}: error: {message}", file=sys.stderr)
        return 2

    if args.input is None and args.output is not None:
        return fail("--output needs --input (live mode publishes on the bus)")
    try:
        filt = filters.create(args.algorithm, args.param)
    except ValueError as e:
        return fail(f"{args.algorithm}: {e}")
    if args.input is not None:
        if args.output is None:
            return fail("--input needs --output")
        try:
            summary = offline.fuse_file(filt, args.input, args.output)
        except CsvError as e:
            return fail(str(e))
        except OSError as e:
            return fail(f"{args.output}: cannot write: {e.strerror or e}")
        print(f"{parser.prog}: {summary.line()}", file=sys.stderr)
        return 0
    from . import service  # zenoh is only needed live

    return service.serve(args, [filt])


if __name__ == "__main__":
    raise SystemExit(main())
