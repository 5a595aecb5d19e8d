"""The `imubus` command: subcommands that drive the whole pipeline."""

import sys

from imubus_contract import secure as secure_cli
from imubus_contract.service import ArgumentParser

from imubus_record import service as record

from . import evaluate, info, introspect, precompile, up


def build_parser() -> ArgumentParser:
    """The imubus command line, with a subcommand each."""
    parser = ArgumentParser(
        prog="imubus", description="A modular IMU attitude pipeline over Eclipse Zenoh.",
        epilog="Each service is also a command of its own: imubus-acquire, imubus-calibrate, "
               "imubus-fuse, imubus-viz, imubus-record; imubus-vdev is a virtual serial IMU on a pseudo-terminal "
               "(see their --help).")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=ArgumentParser)
    up.add_parser(commands)
    _add_record(commands)
    info.add_parser(commands)
    evaluate.add_parser(commands)
    introspect.add_parsers(commands)
    precompile.add_parser(commands)
    # Listed here; its command line is secure_cli's own (see main).
    commands.add_parser("secure", help="write a secured deployment: CA, certificates, credentials, Zenoh configs "
                        "per role (imubus secure init --help)", add_help=False)
    return parser


def _add_record(commands) -> None:
    """`imubus record`: imubus-record itself (its own parser, checks and main), as a subcommand."""
    own = record.build_parser()
    p = commands.add_parser("record", parents=[own], add_help=False, description=own.description,
                            formatter_class=own.formatter_class,
                            help="record every key of a device into an MCAP file (as imubus-record)")
    p.set_defaults(run=lambda args: record.start(args, p))


def main(argv: list[str] | None = None) -> int:
    """Dispatch `imubus <command> ...`; returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["secure"]:
        return secure_cli.main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = argv  # the command as typed, for the reports that say how they were made
    if args.command is None:
        parser.print_help()
        return 2
    return args.run(args)
