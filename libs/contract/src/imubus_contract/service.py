"""Service runtime: session, liveliness token, status reports, counted errors, clean shutdown."""

import argparse
import gc
import hashlib
import hmac
import json
import logging
import math
import os
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

import numpy as np
import zenoh

from . import keys, session, stopping

DEFAULT_DEVICE = "imu0"
STATUS_KEY_ENV = "IMUBUS_STATUS_KEY"  # hex; a supervisor's secret that its children sign their status with
_LOG_EVERY_S = 5.0  # repeated errors of one reason are logged at most this often
_LATENCY_BATCHES = 4096  # the latency figures of a status cover at most this many latest batches
# How long a thread holding the GIL keeps it from a thread that waits for it, s: the stream's thread,
# woken for a sample, waited up to Python's default 5 ms while the status thread built a report.
SWITCH_INTERVAL_S = 0.0005


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default appended once: not when it is unset (None) or the help already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default in (None, False, [], argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


class UsageError(ValueError):
    """A command line that cannot run: one line, exit code 2."""


class ArgumentParser(argparse.ArgumentParser):
    """Errors in one line on stderr (no usage dump), exit code 2: easy to read in logs and scripts."""

    def error(self, message):
        self.exit(self.fail(message))

    def fail(self, message: str) -> int:
        """Print the one-line error; return the exit code 2 (for a main() that returns its code)."""
        self._print_message(f"{self.prog}: error: {message} (see --help)\n", sys.stderr)
        return 2


def raising_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make the parser raise UsageError instead of exiting, to check a command line in-process."""
    def fail(message):
        raise UsageError(message)
    parser.error = fail
    return parser


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def port_number(text: str) -> int:
    """An argparse type: a TCP port, 1..65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port number lies in 1..65535, got {value}")
    return value


def device_name(text: str) -> str:
    """An argparse type: one key chunk of letters, digits, '_', '-' or '.' (no wildcard)."""
    if text == keys.ANY:
        raise argparse.ArgumentTypeError("a service needs a concrete device name, not a wildcard")
    try:
        return keys.check_name(text, "device")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_device_argument(parser) -> None:
    """--device NAME, defaulting to $IMUBUS_DEVICE, else imu0."""
    parser.add_argument("--device", type=device_name, default=os.environ.get("IMUBUS_DEVICE", DEFAULT_DEVICE),
                        help="device name, the <device> in imu/<device>/... (env IMUBUS_DEVICE; "
                             "default %(default)s)")


def make_parser(service: str, description: str) -> argparse.ArgumentParser:
    """An argument parser with the options every service shares (device, duration, logging, zenoh)."""
    p = ArgumentParser(prog=f"imubus-{service}", description=description, formatter_class=HelpFormatter)
    add_device_argument(p)
    p.add_argument("--duration", type=positive_float, default=None, metavar="SECONDS",
                   help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--status-period", type=positive_float, default=1.0, metavar="SECONDS",
                   help="period of the JSON status report on imu/<device>/status/<service>")
    p.add_argument("--log-level", default=os.environ.get("IMUBUS_LOG_LEVEL", "INFO"),
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log level (env IMUBUS_LOG_LEVEL)")
    session.add_arguments(p)
    return p


def setup_logging(service: str, level: str = "INFO") -> logging.Logger:
    """Log lines 'time level service: message' on stderr."""
    logging.basicConfig(level=level, format=f"%(asctime)s %(levelname)s {service}: %(message)s")
    return logging.getLogger(f"imubus.{service}")


class Service:
    """One running service: use as a context manager, then call wait()."""

    def __init__(self, name: str, args: argparse.Namespace):
        self.name = name
        if args.device == keys.ANY:
            raise ValueError("a service needs a concrete --device name, not a wildcard")
        self.device = keys.check_name(args.device, "device")
        self.args = args
        self.log = setup_logging(name, args.log_level)
        self.counters: Counter[str] = Counter()
        self.state = "starting"
        # The status detail: a dict, or a function that builds it when a status is published (so a
        # service does not rebuild it for every message).
        self.detail: dict | Callable[[], dict] = {}
        self.stop_event = threading.Event()
        self.session: zenoh.Session | None = None
        self._lock = threading.Lock()
        # Latencies (ns) since the last status: of batches of one sample, and arrays of the others' samples.
        self._latency: deque[int] = deque(maxlen=_LATENCY_BATCHES)
        self._latency_batches: deque[np.ndarray] = deque(maxlen=_LATENCY_BATCHES)
        self._last_logged: dict[str, float] = {}
        self._started = time.monotonic()
        self._prev = (self._started, Counter())
        self._thread: threading.Thread | None = None
        self._status_key = bytes.fromhex(os.environ.get(STATUS_KEY_ENV, ""))

    # -- lifetime -------------------------------------------------------------------------------
    def __enter__(self) -> "Service":
        stopping.set_on_stop(self.stop_event)  # set at once if asked to stop while still starting
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        try:
            self.session = session.open_session(self.args)
        except (zenoh.ZError, ValueError) as e:
            raise SystemExit(f"imubus-{self.name}: cannot open the Zenoh session: {e}") from None
        self._token = None
        self._status_pub = self.session.declare_publisher(keys.status(self.device, self.name))
        self._thread = threading.Thread(target=self._report_loop, name=f"{self.name}-status", daemon=True)
        self._thread.start()
        self.log.info("started on device %r (zenoh id %s)", self.device, self.session.zid())
        return self

    def ready(self) -> None:
        """Declare the service running: its liveliness token tells others its subscriptions are in place."""
        self.state = "running"
        if self._token is None:
            # What start-up made (modules, compiled code: 110,000 objects in fuse) lives as long as the
            # service: frozen, the garbage collector's full passes no longer go through it (53 ms each,
            # a stall of the stream every few tens of seconds).
            gc.freeze()
            self._token = self.session.liveliness().declare_token(keys.alive(self.device, self.name))

    def wait(self) -> None:
        """Mark the service ready, then block until SIGINT/SIGTERM, stop() or --duration elapses."""
        self.ready()
        self.stop_event.wait(self.args.duration)
        self.stop_event.set()

    def stop(self) -> None:
        """Ask the service to stop (from any thread)."""
        self.stop_event.set()

    def __exit__(self, *exc) -> None:
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.args.status_period + 1)
        self.state = "stopped"
        try:
            self._publish_status()
            if self._token is not None:
                self._token.undeclare()
        finally:
            self.session.close()  # a process that exits without closing its session can hang
        self.log.info("stopped: %s", dict(self.counters))

    # -- reporting ------------------------------------------------------------------------------
    def count(self, name: str, n: int = 1) -> None:
        """Add n to a named counter reported in the status."""
        with self._lock:
            self.counters[name] += n

    def drop(self, reason: str, message: str, n: int = 1) -> None:
        """Count n dropped inputs under `reason` and log it, rate-limited per reason."""
        self.count(f"dropped_{reason}", n)
        now = time.monotonic()
        if now - self._last_logged.get(reason, -1e9) >= _LOG_EVERY_S:
            self._last_logged[reason] = now
            self.log.warning("dropped (%s, %d so far): %s", reason, self.counters[f"dropped_{reason}"], message)

    def count_seen(self, seen) -> None:
        """Count what an input's seq showed (a sequence.Seen): samples missing before it, and restarts."""
        if seen.missing:
            self.count("input_missing", seen.missing)
        if seen.restarts:
            self.count("input_restarts", seen.restarts)

    def observe_latency(self, t_host_ns: np.ndarray | int, counts: tuple[tuple[str, int], ...] = ()) -> None:
        """Record end-to-end latency from the samples' host receive times (ns; an int for one) to now (ms in the
        status), and add counts, (counter name, n) pairs, to the counters: a stage's bookkeeping of a message in
        one call and one lock (each call costs a live stage a few us woken, and keyword counts about 5 more)."""
        now = time.time_ns()
        one = isinstance(t_host_ns, int) or len(t_host_ns) == 1
        if one:
            # An int for one sample, not a view that would keep the whole message alive until the next report (a
            # message's memory is then used again by the next, still in the caches).
            latency = now - (t_host_ns if isinstance(t_host_ns, int) else int(t_host_ns[0]))
        else:
            latency = now - np.asarray(t_host_ns, dtype=np.int64)
        with self._lock:
            (self._latency if one else self._latency_batches).append(latency)
            for name, n in counts:
                self.counters[name] += n

    def status(self) -> dict:
        """The current status report as a dict."""
        with self._lock:
            ones = np.fromiter(self._latency, dtype=np.int64, count=len(self._latency))
            batches = list(self._latency_batches)
            self._latency.clear()
            self._latency_batches.clear()
            counters = dict(self.counters)
        now, (then, before) = time.monotonic(), self._prev
        self._prev = (now, Counter(counters))
        rates = {k: round((v - before[k]) / max(now - then, 1e-9), 2) for k, v in counters.items()}
        # Built after the counters are read: what it says about the samples counted is already in.
        detail = self.detail() if callable(self.detail) else self.detail
        report = {
            "service": self.name, "device": self.device, "pid": os.getpid(), "state": self.state,
            "uptime_s": round(time.monotonic() - self._started, 3), "time_ns": time.time_ns(),
            "counters": counters, "rates_hz": rates, "detail": detail,
        }
        # A few numpy calls for all the batches, not one each: this thread holds the GIL meanwhile, and the
        # stream's waits for it (a report of 1000 batches of one sample took 1.6 ms, 0.4 ms now).
        lat = np.concatenate([ones, *batches]) / 1e6
        if lat.size:
            p50, p99 = np.percentile(lat, [50, 99]).tolist()
            report["latency_ms"] = {"p50": p50, "p99": p99, "n": int(lat.size)}
        return report

    def _publish_status(self) -> None:
        report = self.status()
        if self._status_key:
            report = sign(report, self._status_key)
        self._status_pub.put(json.dumps(report), encoding=zenoh.Encoding.APPLICATION_JSON)

    def _report_loop(self) -> None:
        while not self.stop_event.wait(self.args.status_period):
            try:
                self._publish_status()
            except Exception as e:  # a failed report must not take the service down
                self.log.warning("status report failed: %s", e)


def _digest(report: dict, key: bytes) -> str:
    body = json.dumps({k: v for k, v in report.items() if k != "signature"}, sort_keys=True, separators=(",", ":"))
    return hmac.new(key, body.encode(), hashlib.sha256).hexdigest()


def sign(report: dict, key: bytes) -> dict:
    """The report with a "signature": HMAC-SHA256 of its canonical JSON under key."""
    return {**report, "signature": _digest(report, key)}


def signed_by(report: dict, key: bytes) -> bool:
    """Whether the report carries a valid signature under key (a forged status does not)."""
    signature = report.get("signature")
    return isinstance(signature, str) and hmac.compare_digest(signature, _digest(report, key))
