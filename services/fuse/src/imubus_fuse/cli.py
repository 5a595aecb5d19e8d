"""imubus-fuse: fuse calibrated samples into attitude, live over Zenoh or offline from a CSV file."""

import argparse
import sys
import textwrap

from imubus_contract import stopping
from imubus_contract.csvio import CsvError
from imubus_contract.service import HelpFormatter, make_parser

from . import filters, offline

DESCRIPTION = ("Fuse calibrated IMU samples into attitude. Live (default): subscribe to "
               "imu/<device>/calibrated and publish imu/<device>/attitude/<algorithm> for each algorithm "
               "of --algorithm, side by side, each in its own worker with its own queue (a single "
               "algorithm runs in the subscriber's thread). "
               "Offline (--input): read a CSV of calibrated samples and write a CSV of attitude "
               "with one algorithm (run once per algorithm, or use `imubus eval` to compare several).")
ALL = "all"
DEFAULT_ALGORITHM = "inertial"  # the recommended one: see docs/fusion.md


class _HelpFormatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the help, and the parameter list in the epilog kept as written."""


def build_parser() -> argparse.ArgumentParser:
    """The imubus-fuse command line: the common service options plus the fusion ones."""
    p = make_parser("fuse", textwrap.fill(DESCRIPTION, 80))
    p.formatter_class = _HelpFormatter
    p.epilog = "algorithm parameters (--param NAME=VALUE):\n" + "\n".join(
        f"  {name}:\n" + "\n".join(f"    {line}" for line in filters.get(name).Params.describe().splitlines())
        for name in filters.names())
    g = p.add_argument_group("fusion")
    g.add_argument("--algorithm", default=DEFAULT_ALGORITHM, metavar="NAME[,NAME...]",
                   help=f"fusion algorithm, a comma-separated list of them, or '{ALL}' "
                        f"(available: {', '.join(filters.names())}; offline only, with --input: "
                        f"{', '.join(offline_only()) or 'none'})")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an algorithm parameter (repeatable); with several algorithms write "
                        "ALG.NAME=VALUE; see the list below")
    g.add_argument("--queue-batches", type=_positive_int, default=256, metavar="N",
                   help="live, with several algorithms: batches each may have waiting; when it falls further "
                        "behind, its oldest queued batch is dropped (counted) so the others are not held up")
    g.add_argument("--max-failures", type=_non_negative_int, default=10, metavar="N",
                   help="live: an algorithm that raises is restarted from reset; after N failures it is "
                        "disabled for the rest of the run (0: never disabled)")
    g.add_argument("--list-algorithms", action="store_true",
                   help="print the available algorithm names, comma-separated, and exit")
    o = p.add_argument_group("offline", "process a file instead of the bus")
    o.add_argument("--input", metavar="CAL.csv",
                   help="CSV of calibrated samples: columns t,ax,ay,az,gx,gy,gz (s, m/s², rad/s)")
    o.add_argument("--output", metavar="ATT.csv",
                   help="CSV of attitude to write (with --input): columns t,qw,qx,qy,qz,rx,ry,rz")
    return p


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must not be negative")
    return value


def offline_only() -> list[str]:
    """The algorithms that need a whole recording (imubus-fuse --input, imubus eval), not a live stream."""
    return [n for n in filters.names() if filters.get(n).offline_only]


def algorithm_names(text: str, offline: bool = False) -> list[str]:
    """The names in an --algorithm value ('all': every one the mode can run); ValueError naming the valid ones."""
    available = filters.names()
    if text.strip() == ALL:
        return [n for n in available if offline or n not in offline_only()]
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in available]
    if not names or unknown:
        shown = ", ".join(repr(n) for n in unknown) or repr(text)
        raise ValueError(f"argument --algorithm: invalid choice: {shown} (choose from {', '.join(available)}, "
                         f"'{ALL}', or a comma-separated list)")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"argument --algorithm: {', '.join(repeated)} given twice (one key per algorithm)")
    return names


def create_filters(names: list[str], assignments: list[str]) -> list[filters.Filter]:
    """One filter per name; 'ALG.NAME=VALUE' goes to ALG, a bare 'NAME=VALUE' needs a single algorithm."""
    per_algorithm: dict[str, list[str]] = {n: [] for n in names}
    for item in assignments:
        lhs, sep, _ = item.partition("=")
        algorithm, dot, param = lhs.strip().rpartition(".")
        if sep and dot:
            if algorithm not in per_algorithm:
                raise ValueError(f"--param {item}: {algorithm!r} is not among the algorithms run "
                                 f"({', '.join(names)})")
            per_algorithm[algorithm].append(item.strip()[len(algorithm) + 1:])
        elif len(names) == 1:
            per_algorithm[names[0]].append(item)
        else:
            raise ValueError(f"--param {item}: with several algorithms, name the one it is for: ALG.NAME=VALUE")
    made = []
    for name, items in per_algorithm.items():
        try:
            made.append(filters.create(name, items))
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from None
    return made


def configure(args: argparse.Namespace) -> list[filters.Filter]:
    """The filters the options describe; ValueError if the options do not go together."""
    if args.input is None and args.output is not None:
        raise ValueError("--output needs --input (live mode publishes on the bus)")
    offline = args.input is not None
    chosen = create_filters(algorithm_names(args.algorithm, offline), args.param)
    smoothing = [f.name for f in chosen if f.offline_only]
    if smoothing and not offline:
        raise ValueError(f"{', '.join(smoothing)}: offline only (it estimates each sample from the whole recording, "
                         "before and after it, so it cannot run on a live stream); run it on a file with "
                         "imubus-fuse --input CAL.csv --output ATT.csv, or compare it with imubus eval")
    if offline:
        if args.output is None:
            raise ValueError("--input needs --output")
        if len(chosen) != 1:
            raise ValueError("offline fusion runs one algorithm per file: give one --algorithm "
                             "(or compare several with `imubus eval`)")
    return chosen


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (0 ok, 2 bad usage or input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list_algorithms:
        print(",".join(filters.names()))
        return 0
    try:
        chosen = configure(args)
    except ValueError as e:
        return parser.fail(str(e))
    if args.input is not None:
        stopping.release()  # offline: Ctrl-C interrupts
        try:
            summary = offline.fuse_file(chosen[0], args.input, args.output)
        except (CsvError, OSError) as e:
            message = f"{args.output}: cannot write: {e.strerror or e}" if isinstance(e, OSError) else e
            print(f"{parser.prog}: error: {message}", file=sys.stderr)
            return 2
        print(f"{parser.prog}: {summary.line()}", file=sys.stderr)
        return 0
    from . import service  # zenoh is only needed live

    return service.serve(args, chosen)
