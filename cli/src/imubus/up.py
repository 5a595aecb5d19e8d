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
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh
from imubus_acquire import service as acquire_cli
from imubus_calibrate import cli as calibrate_cli
from imubus_contract import codec, keys, session, stopping
from imubus_contract.secure import SecureError
from imubus_contract.frames import roll_pitch_from_up
from imubus_contract.messages import Kind
from imubus_contract.service import (STATUS_KEY_ENV, HelpFormatter, UsageError, add_device_argument, port_number,
                                     positive_float, raising_errors, signed_by)
from imubus_fuse import cli as fuse_cli
from imubus_record import service as record_cli
from imubus_viz import service as viz_cli

from .rendezvous import bus_for

SERVICES = ("acquire", "calibrate", "fuse", "viz", "record")
CLIS = {"acquire": acquire_cli, "calibrate": calibrate_cli, "fuse": fuse_cli, "viz": viz_cli, "record": record_cli}
# The options of each service's own parser that `up` offers, by dest.
PASSED_ON = {
    "acquire": ("source", "rate", "batch", "port", "baud", "format", "columns", "nominal_rate",
                "input", "streams", "topic", "speed", "loop", "start", "end", "window"),
    "calibrate": ("profile", "profile_option", "calibration", "calibration_dir", "skip_zero_rate"),
    "fuse": ("algorithm", "param"),
    "viz": ("web_port", "grpc_port"),
    "record": ("compression", "max_duration", "max_size"),
}
DEFAULT_ZENOH_PORT = 7447
START_TIMEOUT_S = 30.0  # a cold Python start of four processes on a small board takes a while
STOP_TIMEOUT_S = 10.0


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
    for name in SERVICES:
        group = p.add_argument_group(name, f"passed on to imubus-{name} (see imubus-{name} --help)")
        _borrow(group, CLIS[name].build_parser(), PASSED_ON[name])
    p.set_defaults(run=run)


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
        if (name == "viz" and args.viz == "none") or (name == "record" and not args.record):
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


def _die_with_parent() -> None:
    """In the child: its own process group, SIGTERM if the supervisor dies, stop signals held for hold()."""
    os.setsid()
    stopping.block_in_child()
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class Monitor:
    """Watches the pipeline over Zenoh: which services are alive and the latest attitude."""

    def __init__(self, sess: zenoh.Session, device: str, algorithm: str, status_key: bytes):
        self.algorithm = algorithm
        self.status_key = status_key
        self.forged = 0  # status reports not signed by up's own children: ignored
        self.alive: set[str] = set()
        self.latest: dict[str, np.ndarray] = {}
        self.status: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._subs = [
            sess.liveliness().declare_subscriber(keys.alive(device, "*"), self._on_alive, history=True),
            sess.declare_subscriber(keys.attitude(device, algorithm), self._on_data),
            sess.declare_subscriber(keys.truth(device), self._on_data),
            sess.declare_subscriber(keys.status(device, "*"), self._on_status),
        ]

    def _on_alive(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(service)

    def _on_data(self, sample: zenoh.Sample) -> None:
        try:
            kind, batch = codec.decode(codec.payload_of(sample))
        except codec.CodecError:
            return  # the services count malformed payloads; the monitor only displays
        if len(batch):
            with self._lock:
                self.latest[kind.name] = batch[-1]

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            report = json.loads(codec.payload_of(sample))
            if not signed_by(report, self.status_key):
                self.forged += 1  # not from a child of this up: another process may publish anything
                return
            with self._lock:
                self.status[report["service"]] = report
        except (ValueError, KeyError, TypeError, AttributeError):
            pass

    def line(self) -> str:
        """One human line: latest fused roll/pitch against the truth, and the raw sample rate."""
        with self._lock:
            att, truth = self.latest.get(Kind.ATTITUDE.name), self.latest.get(Kind.TRUTH.name)
            acq = self.status.get("acquire", {})
        if att is None:
            return f"waiting for attitude ({self.algorithm})..."
        text = f"{self.algorithm} t={att['t_sensor_ns'] / 1e9:7.2f}s  roll {np.degrees(att['roll']):7.1f}°  " \
               f"pitch {np.degrees(att['pitch']):7.1f}°"
        if truth is not None:
            r, p = roll_pitch_from_up(truth["up"])
            text += f"   (truth roll {np.degrees(r):7.1f}°  pitch {np.degrees(p):7.1f}°)"
        rate = acq.get("rates_hz", {}).get("samples_published")
        text += f"   raw {rate:.0f} Hz" if rate else ""
        detail = acq.get("detail", {})
        if detail.get("source") == "serial" and detail.get("state") != "connected":
            text += f"   serial port {detail.get('state')} for {detail.get('outage_s', 0):.1f} s"
        return text

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _stop(children: list[tuple[str, subprocess.Popen]]) -> dict[str, int]:
    """Stop the processes in pipeline order (SIGINT, then SIGKILL after a timeout); their exit codes."""
    codes = {}
    for name, proc in children:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                print(f"imubus up: {name} did not stop within {STOP_TIMEOUT_S:.0f} s; killing it", file=sys.stderr)
                proc.kill()
                proc.wait()
        codes[name] = proc.returncode
    return codes


def _await(condition, timeout_s: float, stop: threading.Event, children) -> None:
    """Wait until condition() holds, the timeout passes, a stop is asked for or a child dies."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline and not stop.is_set():
        if any(p.poll() is not None for _, p in children):
            return
        stop.wait(0.05)


def _start(procs, monitor: Monitor, stop: threading.Event, children: list, env: dict) -> None:
    """Start the consumers first and the source once they are all subscribed, so nothing is missed."""
    consumers = {name for name, _ in procs if name != "acquire"}
    for name, argv in reversed(procs):
        if name == "acquire":
            _await(lambda: consumers <= monitor.alive, START_TIMEOUT_S, stop, children)
        if stop.is_set():
            return
        command = [sys.executable, "-m", f"imubus_{name}"] + argv
        children.insert(0, (name, subprocess.Popen(command, preexec_fn=_die_with_parent, env=env)))


def _supervise(args, bus, names: list[str], monitor: Monitor, stop: threading.Event, children,
               started: float) -> str | None:
    """Report progress until a stop, --duration, or a failure; returns what failed, if anything."""
    announced = False
    next_print = started + args.print_period
    while not stop.is_set():
        dead = next((n for n, p in children if p.poll() is not None), None)
        if dead == "acquire" and args.source == "replay" and dict(children)[dead].returncode == 0:
            # A replay that reached the end of its input: the pipeline has done its work.
            print(f"imubus up: the replay of {args.input} is done; stopping", flush=True)
            return None
        if dead:
            print(f"imubus up: {dead} exited with code {dict(children)[dead].returncode}; stopping", file=sys.stderr)
            return dead
        now = time.monotonic()
        if not announced and set(names) <= monitor.alive:
            announced = True
            print(f"imubus up: {', '.join(names)} running on device {args.device!r} after {now - started:.1f} s; "
                  f"{bus.describe()}", flush=True)
            if args.rrd:
                print(f"imubus up: recording to {os.path.abspath(args.rrd)}", flush=True)
            if args.record:
                print(f"imubus up: recording to {os.path.abspath(args.record)}", flush=True)
            print("imubus up: Ctrl-C stops everything", flush=True)
        elif not announced and now - started > START_TIMEOUT_S:
            missing = ", ".join(sorted(set(names) - monitor.alive))
            print(f"imubus up: {missing} not up after {START_TIMEOUT_S:.0f} s; stopping", file=sys.stderr)
            return missing
        if args.print_period > 0 and now >= next_print:
            next_print = now + args.print_period
            print(f"imubus up: {monitor.line()}", flush=True)
        if args.duration is not None and now - started >= args.duration:
            return None
        stop.wait(0.1)
    return None


def run(args: argparse.Namespace) -> int:
    """Start the pipeline, report where to look, stop it cleanly; 0 when every service stopped cleanly."""
    stop = threading.Event()
    for sig in stopping.SIGNALS:
        signal.signal(sig, lambda *_: stop.set())
    if stopping.requested():
        stop.set()
    try:
        bus = bus_for(args)
        procs = plan(args, bus.service_argv())
        check(procs, args)
    except (UsageError, SecureError) as e:
        print(f"imubus up: error: {e}", file=sys.stderr)
        return 2
    shown = fuse_cli.algorithm_names(args.algorithm)[0]
    bus.open()
    status_key = secrets.token_bytes(32)  # the children sign their status with it; up trusts no other
    env = {**os.environ, STATUS_KEY_ENV: status_key.hex()}
    monitor = Monitor(bus.session, args.device, shown, status_key)
    children: list[tuple[str, subprocess.Popen]] = []
    started = time.monotonic()
    failed = None
    try:
        _start(procs, monitor, stop, children, env)
        failed = _supervise(args, bus, [n for n, _ in procs], monitor, stop, children, started)
    finally:
        codes = _stop(children)
        monitor.close()
        bus.close()
    if monitor.forged:
        print(f"imubus up: ignored {monitor.forged} status reports that none of its services signed", file=sys.stderr)
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        print(f"imubus up: unclean exit: {bad}", file=sys.stderr)
    else:
        print(f"imubus up: all {len(codes)} services stopped cleanly", flush=True)
    return 1 if failed or bad else 0
