"""`imubus up`: run acquire -> calibrate -> fuse -> viz (and record) as supervised processes on one machine.

The supervisor holds the Zenoh rendezvous (a peer listening on loopback, multicast off); every
service is a peer that connects to it, and gossip over those links lets the services reach each
other directly. Services run in their own process groups so that Ctrl-C reaches only the
supervisor, which then stops them in pipeline order (sources first, viz and the recorder last, so
the viewer, the .rrd file and the recording receive everything that was produced).

The options `up` passes on to a service are that service's own (the same argparse actions, so
the same defaults, checks and help), and every child's command line is checked by the child's
own parser and configure() before anything starts.
"""

import argparse
import ctypes
import json
import os
import secrets
import shlex
import shutil
import signal
import sys
import threading
import time

import zenoh
from imubus_acquire import service as acquire_cli
from imubus_calibrate import cli as calibrate_cli
from imubus_contract import keys, session, stopping
from imubus_contract.secure import SecureError
from imubus_contract.service import (STATUS_KEY_ENV, HelpFormatter, UsageError, add_device_argument, port_number,
                                     positive_float, raising_errors, sign)
from imubus_fuse import cli as fuse_cli
from imubus_record import service as record_cli
from imubus_viz import service as viz_cli

from .monitor import WATCH_S, Monitor
from .rendezvous import bus_for
from .supervise import Backoff, Child, environment_for, exit_reason

SERVICES = ("acquire", "calibrate", "fuse", "viz", "record")
CLIS = {"acquire": acquire_cli, "calibrate": calibrate_cli, "fuse": fuse_cli, "viz": viz_cli, "record": record_cli}
# The options of each service's own parser that `up` offers, by dest.
PASSED_ON = {
    "acquire": ("source", "rate", "batch", "port", "baud", "format", "columns", "nominal_rate",
                "input", "streams", "topic", "speed", "loop", "start", "end", "window"),
    "calibrate": ("profile", "profile_option", "calibration", "calibration_dir", "skip_zero_rate"),
    "fuse": ("algorithm", "param"),
    "viz": ("web_port", "grpc_port", "foxglove_port", "display_rate", "rrd_rate", "viewer_history", "plot_window"),
    "record": ("compression", "max_duration", "max_size"),
}
DEFAULT_ZENOH_PORT = 7447
START_TIMEOUT_S = 30.0  # a cold Python start of four processes on a small board takes a while


def _addresses(text: str) -> list[str]:
    """--listen: a comma list of addresses."""
    items = [a.strip() for a in text.split(",") if a.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected one or more addresses, e.g. 127.0.0.1,198.18.0.1")
    return items


def _borrow(group, parser: argparse.ArgumentParser, dests) -> None:
    """Offer the parser's options named by dests in group: the same actions, so one declaration."""
    actions = {a.dest: a for a in parser._actions}
    for dest in dests:
        group._add_action(actions[dest])  # what ArgumentParser(parents=...) does, for chosen options


def add_parser(commands) -> None:
    """Register the `up` subcommand."""
    p = commands.add_parser(
        "up", help="run the whole pipeline (acquire, calibrate, fuse, viz) on this machine",
        description="Start acquire, calibrate, fuse and viz (and, with --record, imubus-record) as separate "
                    "processes talking over Zenoh "
                    "(peers on loopback, multicast off) and stop them all cleanly on Ctrl-C or after "
                    "--duration. The options of each group are the service's own: see its --help.",
        formatter_class=HelpFormatter)
    add_device_argument(p)
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="stop after this many seconds (default: run until Ctrl-C or SIGTERM)")
    p.add_argument("--zenoh-port", type=port_number, default=DEFAULT_ZENOH_PORT, metavar="PORT",
                   help="port of the Zenoh rendezvous (loopback TCP), or of the router with --secure (TLS)")
    sec = p.add_argument_group("secure deployment", "a router with TLS, credentials and access control by "
                               "role (docs/deployment.md)")
    sec.add_argument("--secure", metavar="DIR",
                     help="the deployment written by `imubus secure init DIR`: the router listens on TLS at "
                          "--zenoh-port and the services join it with the pipeline role")
    sec.add_argument("--listen", type=_addresses, default=["127.0.0.1"], metavar="ADDR[,ADDR...]",
                     help="with --secure: the addresses the router listens on, e.g. the robot's address on "
                          "the network its monitors come from (its certificate must name it: "
                          "imubus secure init --host) (default: 127.0.0.1)")
    sec.add_argument("--zenohd", nargs="?", const="zenohd", metavar="PATH",
                     help="with --secure: run the router as zenohd (PATH, or found on the PATH) instead of "
                          "eclipse-zenoh's own router in this process")
    p.add_argument("--viz-bind", default="127.0.0.1", metavar="ADDR",
                   help="address the web viewer and its gRPC server listen on; 0.0.0.0 opens them to the network "
                        "(they have no authentication: prefer viz on the laptop as a monitor, docs/deployment.md)")
    p.add_argument("--print-period", type=float, default=2.0, metavar="SECONDS",
                   help="how often to print the latest attitude (0: never)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="log level of every service")
    p.add_argument("--viz", choices=[*viz_cli.MODES, "none"], default="auto",
                   help="the viewer, viz's --mode: auto = a local viewer where there is a display, else the "
                        "web viewer; save = only the --rrd file; none = no viz service")
    p.add_argument("--rrd", metavar="PATH", help="also save everything viz receives to this .rrd file")
    p.add_argument("--record", metavar="OUT.mcap",
                   help="also record every key of the device, from the first sample, into this MCAP file "
                        "(imubus-record, a consumer like viz: acquire waits for it)")
    sup = p.add_argument_group("supervision", "a service that exits unexpectedly is started again, after "
                               "0.5 s doubling to 10 s (back to 0.5 s after a minute of health)")
    sup.add_argument("--max-restarts", type=_non_negative_int, default=Backoff.max_restarts, metavar="N",
                     help="give up on a service after N restarts within --restart-window")
    sup.add_argument("--restart-window", type=positive_float, default=Backoff.window_s, metavar="SECONDS",
                     help="the window --max-restarts counts in")
    sup.add_argument("--on-give-up", choices=["stop", "keep"], default="stop",
                     help="when a service is given up on: stop everything, or keep the others running")
    sup.add_argument("--remeasure-on-restart", action="store_true",
                     help="a restarted calibrate measures the gyro zero again (the device must be still) instead "
                          "of reloading the calibration in force")
    ext = p.add_argument_group("foreign fusion", "fusion services of your own, run under the same supervision "
                               "(docs/operations.md)")
    ext.add_argument("--fuse-command", action="append", default=[], metavar="CMD",
                     help="run this command beside the built-in fuse (repeatable), with the device and Zenoh "
                          "settings in its environment (IMUBUS_DEVICE, IMUBUS_ZENOH_*)")
    ext.add_argument("--no-fuse", action="store_true",
                     help="do not run the built-in fuse (a --fuse-command takes its place)")
    for name in SERVICES:
        group = p.add_argument_group(name, f"passed on to imubus-{name} (see imubus-{name} --help)")
        _borrow(group, CLIS[name].build_parser(), PASSED_ON[name])
    p.set_defaults(run=run)


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {value}")
    return value


def _to_argv(action: argparse.Action, value) -> list[str]:
    """The command-line words that give `value` to `action`."""
    flag = max(action.option_strings, key=len)
    if action.nargs == 0:  # store_true and the like
        return [flag]
    items = value if isinstance(action, argparse._AppendAction) else [value]
    return [word for item in items for word in (flag, str(item))]


def plan(args: argparse.Namespace, zenoh_argv: list[str] | None = None,
         parser_of=lambda name: CLIS[name].build_parser()) -> list[tuple[str, list[str]]]:
    """The (service, argv after `python -m imubus_<service>`) of every process to start, in pipeline order.

    zenoh_argv joins them to the bus (default: the plain rendezvous at --zenoh-port).
    """
    if zenoh_argv is None:
        zenoh_argv = session.zenoh_argv(mode="peer", connect=[f"tcp/127.0.0.1:{args.zenoh_port}"],
                                        listen=["tcp/127.0.0.1:0"])
    common = ["--device", args.device, "--log-level", args.log_level] + zenoh_argv
    procs = []
    for name in SERVICES:
        if (name == "viz" and args.viz == "none") or (name == "record" and not args.record) \
                or (name == "fuse" and args.no_fuse):
            continue
        actions = {a.dest: a for a in parser_of(name)._actions}
        argv = [word for dest in PASSED_ON[name] if getattr(args, dest) != actions[dest].default
                for word in _to_argv(actions[dest], getattr(args, dest))]
        if name == "viz":
            argv += ["--mode", args.viz, "--bind", args.viz_bind] + (
                ["--rrd", os.path.abspath(args.rrd)] if args.rrd else [])
        if name == "record":
            argv.append(os.path.abspath(args.record))
        procs.append((name, argv + common))
    return procs


def check(procs, given: argparse.Namespace | None = None) -> None:
    """Each child's command line through that service's own parser and configure(); UsageError naming it.

    given (up's own arguments): the recorder's options need --record.
    """
    if given is not None and not given.record:
        defaults = record_cli.build_parser()
        needless = [f"--{dest.replace('_', '-')}" for dest in PASSED_ON["record"]
                    if getattr(given, dest) != defaults.get_default(dest)]
        if needless:
            raise UsageError(f"{', '.join(needless)} needs --record OUT.mcap")
    for name, argv in procs:
        try:
            args = raising_errors(CLIS[name].build_parser()).parse_args(argv)
            CLIS[name].configure(args)
        except (UsageError, ValueError) as e:
            raise UsageError(f"{name}: {e}") from None
    for command in given.fuse_command if given is not None else ():
        try:
            words = shlex.split(command)
        except ValueError as e:
            raise UsageError(f"--fuse-command {command!r}: {e}") from None
        if not words or shutil.which(words[0]) is None:
            raise UsageError(f"--fuse-command {command!r}: {words[0] if words else 'nothing'} is not a program "
                             "found on the PATH")


def _die_with_parent() -> None:
    """In the child: its own process group, SIGTERM if the supervisor dies, stop signals held for hold()."""
    os.setsid()
    stopping.block_in_child()
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def children_of(procs, args, zenoh_argv: list[str], env: dict) -> list[Child]:
    """The supervised children: the services, then any --fuse-command (the device and Zenoh settings in
    its environment)."""
    children = [Child(name, [sys.executable, "-m", f"imubus_{name}", *argv], env, _die_with_parent)
                for name, argv in procs]
    foreign_env = environment_for(zenoh_argv, args.device, env)
    for i, command in enumerate(args.fuse_command, 1):
        children.append(Child(f"fuse-command-{i}", shlex.split(command), foreign_env, _die_with_parent))
    return children


def restart_command(child: Child, monitor: Monitor, args) -> list[str]:
    """The command a child restarts with: calibrate reloads the calibration in force rather than
    measure a new zero while the device may be moving (unless --remeasure-on-restart)."""
    if child.name != "calibrate" or args.remeasure_on_restart:
        return child.command
    detail = monitor.status.get("calibrate", {}).get("detail", {})
    extra = ["--calibration", detail["calibration_file"]] if detail.get("calibration_file") else []
    if extra or detail.get("zero_rate") != "measuring":
        extra.append("--skip-zero-rate")
    return child.command + extra


def _start(children: list[Child], monitor: Monitor, stop: threading.Event) -> None:
    """Start the consumers first and the source once every service among them is subscribed."""
    consumers = {c.name for c in children if c.name in SERVICES and c.name != "acquire"}
    deadline = time.monotonic() + START_TIMEOUT_S
    for child in sorted(children, key=lambda c: c.name == "acquire"):
        if child.name == "acquire":
            while not stop.is_set() and time.monotonic() < deadline and not consumers <= monitor.alive \
                    and not any(c.exited() for c in children):
                stop.wait(0.05)
        if stop.is_set():
            return
        child.start(time.monotonic())


class Supervisor:
    """Keeps up's children running: restarts with back-off, gives up after too many, reports on status/up."""

    def __init__(self, args, bus, children: list[Child], monitor: Monitor, status_key: bytes):
        self.args, self.bus, self.children, self.monitor = args, bus, children, monitor
        self.policy = Backoff(max_restarts=args.max_restarts, window_s=args.restart_window)
        self.status_key = status_key
        self.started = time.monotonic()
        self._pub = bus.session.declare_publisher(keys.status(args.device, "up"))
        # Like every service that reports a status: without its token, `imubus ls` calls up's reports untrusted.
        self._token = bus.session.liveliness().declare_token(keys.alive(args.device, "up"))
        self._next_report = 0.0
        self.finished = ""  # why the run is over though nothing failed (a replay reached its end)

    def _report(self, now: float, state: str = "running") -> None:
        """up's own status report: each child's state and restarts (signed like its children's)."""
        self._next_report = now + 1.0
        report = {"service": "up", "device": self.args.device, "pid": os.getpid(), "state": state,
                  "uptime_s": round(now - self.started, 3), "time_ns": time.time_ns(),
                  "counters": {f"restarts_{c.name}": c.total_restarts for c in self.children},
                  "rates_hz": {}, "detail": {"services": {c.name: c.report() for c in self.children},
                                             "forged_status_ignored": self.monitor.forged}}
        self._pub.put(json.dumps(sign(report, self.status_key)), encoding=zenoh.Encoding.APPLICATION_JSON)

    def step(self, now: float) -> str | None:
        """Restart what exited, start what is due; the name of a child given up on that ends the run."""
        for child in self.children:
            if child.exited() and child.name == "acquire" and self.args.source == "replay" \
                    and child.proc.returncode == 0:
                child.state = "stopped"
                self.finished = f"the replay of {self.args.input} is done"  # the pipeline has done its work
            elif child.exited():
                if not child.schedule(now, self.policy):
                    keep = self.args.on_give_up == "keep"
                    print(f"imubus up: giving up on {child.name}: {exit_reason(child.last_exit)}, after "
                          f"{len(child.restarts)} restarts within {self.policy.window_s:g} s; "
                          f"{'the others carry on' if keep else 'stopping everything'}", file=sys.stderr, flush=True)
                    if not keep:
                        return child.name
                    continue
                print(f"imubus up: {child.name} {exit_reason(child.last_exit)}; restarting it in "
                      f"{child.delay_s:g} s (restart {len(child.restarts) + 1}, at most {self.policy.max_restarts} "
                      f"within {self.policy.window_s:g} s)", file=sys.stderr, flush=True)
            elif child.due(now):
                child.command = restart_command(child, self.monitor, self.args)
                child.restart(now)
                print(f"imubus up: {child.name} started again (pid {child.proc.pid})", file=sys.stderr, flush=True)
        if now >= self._next_report:
            self._report(now)
        if all(c.state == "gave_up" for c in self.children):
            return "everything"
        return None

    def gone(self) -> list[str]:
        """The services whose liveliness token is not there (dead, restarting or given up on)."""
        return [c.name for c in self.children if c.name in SERVICES and not self.monitor.is_alive(c.name)]

    def close(self) -> None:
        """The last report (stopped), then the token and publisher withdrawn: a clean end, not a crash."""
        self._report(time.monotonic(), "stopped")
        self._token.undeclare()
        self._pub.undeclare()


def _supervise(args, supervisor: Supervisor, stop: threading.Event) -> str | None:
    """Report progress and keep the children running until a stop, --duration or a give-up; what failed."""
    announced = False
    names = [c.name for c in supervisor.children if c.name in SERVICES]
    started = supervisor.started
    next_print = started + args.print_period
    monitor = supervisor.monitor
    while not stop.is_set():
        now = time.monotonic()
        failed = supervisor.step(now)
        if failed:
            return failed
        if supervisor.finished:
            print(f"imubus up: {supervisor.finished}; stopping", flush=True)
            return None
        if not announced and set(names) <= monitor.alive:
            announced = True
            print(f"imubus up: {', '.join(names)} running on device {args.device!r} after {now - started:.1f} s; "
                  f"{supervisor.bus.describe()}", flush=True)
            if args.rrd:
                print(f"imubus up: recording to {os.path.abspath(args.rrd)}", flush=True)
            if args.record:
                print(f"imubus up: recording to {os.path.abspath(args.record)}", flush=True)
            print("imubus up: Ctrl-C stops everything", flush=True)
        elif not announced and now - started > START_TIMEOUT_S:
            missing = ", ".join(sorted(set(names) - monitor.alive))
            print(f"imubus up: {missing} not up after {START_TIMEOUT_S:.0f} s; stopping", file=sys.stderr)
            return missing
        if args.print_period > 0 and now >= next_print - WATCH_S:
            monitor.watch()  # follow the data only for the moment before a line
        if args.print_period > 0 and now >= next_print:
            next_print = now + args.print_period
            line = monitor.line(supervisor.gone() if announced else [], keep_watching=args.print_period <= WATCH_S)
            print(f"imubus up: {line}", flush=True)
        if args.duration is not None and now - started >= args.duration:
            return None
        stop.wait(0.1)
    return None


def run(args: argparse.Namespace) -> int:
    """Start the pipeline, report where to look, keep it running, stop it cleanly; 0 when all stopped cleanly."""
    stop = stopping.set_on_stop(threading.Event())
    try:
        bus = bus_for(args)
        procs = plan(args, bus.service_argv())
        check(procs, args)
    except (UsageError, SecureError) as e:
        print(f"imubus up: error: {e}", file=sys.stderr)
        return 2
    shown = fuse_cli.algorithm_names(args.algorithm)[0] if not args.no_fuse else None
    bus.open()
    status_key = secrets.token_bytes(32)  # the children sign their status with it; up trusts no other
    env = {**os.environ, STATUS_KEY_ENV: status_key.hex()}
    monitor = Monitor(bus.session, args.device, shown, status_key)
    children = children_of(procs, args, bus.service_argv(), env)
    supervisor = Supervisor(args, bus, children, monitor, status_key)
    failed = None
    try:
        _start(children, monitor, stop)
        failed = _supervise(args, supervisor, stop)
    finally:
        codes = {c.name: c.stop() for c in children}  # in pipeline order: the sources first
        supervisor.close()
        monitor.close()
        bus.close()
    if monitor.forged:
        print(f"imubus up: ignored {monitor.forged} status reports that none of its services signed", file=sys.stderr)
    restarts = {c.name: c.total_restarts for c in children if c.total_restarts}
    if restarts:
        print(f"imubus up: restarts: {', '.join(f'{n} {k}' for n, k in restarts.items())}", file=sys.stderr)
    bad = {n: c for n, c in codes.items() if c not in (0, None)}
    if bad:
        print(f"imubus up: unclean exit: {bad}", file=sys.stderr)
    else:
        print(f"imubus up: all {len(children)} services stopped cleanly", flush=True)
    return 1 if failed or bad else 0
