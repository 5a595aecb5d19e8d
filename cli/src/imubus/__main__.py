"""The `imubus` command: subcommands that drive the whole pipeline."""

import argparse
import sys

from . import evaluate, up


def main(argv: list[str] | None = None) -> int:
    """Dispatch `imubus <command> ...`; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog="imubus", description="A modular IMU attitude pipeline over Eclipse Zenoh.",
        epilog="Each service is also a command of its own: imubus-acquire, imubus-calibrate, "
               "imubus-fuse, imubus-viz (see their --help).")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    up.add_parser(commands)
    evaluate.add_parser(commands)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv  # the command as typed, for the reports that say how they were made
    if args.command is None:
        parser.print_help()
        return 2
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
