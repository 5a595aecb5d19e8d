"""`imubus ls`, `echo`, `hz`, `latency` and `check`: looking at a live bus, as `ros2 topic` and `ros2 node` do.

Each opens its own Zenoh session with the usual --zenoh-* options (a secured deployment's
monitor.json5 works: they only subscribe and follow liveliness). Zenoh's callbacks only queue
what arrives; the main thread decodes, prints and stops on Ctrl-C, SIGTERM or --seconds. What the
commands compute is in roster.py, streams.py and check.py, apart from this I/O.
"""

import argparse
import json
import os
import queue
import sys
import threading
import time

import zenoh

from imubus_contract import codec, keys, session, stopping
from imubus_contract.service import HelpFormatter, positive_float

from . import check as contract_check
from . import roster, streams

QUEUE_PAYLOADS = 100_000  # payloads waiting for the main thread before new ones are dropped (and said so)
LS_WAIT_S = 2.0  # a status report comes about once a second: long enough for every service's
LS_SETTLE_S = 0.3  # ... and at least this long, for tokens and reports already on their way
CLEAR = "\x1b[H\x1b[2J"  # cursor home, clear screen: what `top` does between refreshes


class BusError(Exception):
    """A command that cannot run: one line for the user."""


def _key_expr(text: str) -> str:
    """An argparse type: a Zenoh key expression (wildcards allowed)."""
    try:
        return str(zenoh.KeyExpr(text))
    except zenoh.ZError as e:
        reason = str(e).split(" at /")[0]  # Zenoh appends where in its Rust source it failed
        raise argparse.ArgumentTypeError(f"{text!r} is not a key expression: {reason}") from None


def _device(text: str) -> str:
    try:
        return keys.check_name(text, "device")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _stop_event() -> threading.Event:
    """Set by SIGINT or SIGTERM (also one that arrived while the command was still importing)."""
    return stopping.set_on_stop(threading.Event())


def _open(args) -> zenoh.Session:
    try:
        return session.open_session(args)
    except (zenoh.ZError, ValueError) as e:
        raise BusError(f"cannot open the Zenoh session: {str(e).split(' at /')[0]}") from None


def _emit(text: str) -> None:
    """Print a line; a closed pipe (`| head`) ends the command quietly."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        raise SystemExit(0) from None


class Listener:
    """One subscription whose samples the main thread takes in arrival order: (key, payload or None, arrival ns, size).

    A payload over codec.MAX_PAYLOAD_BYTES is not read: it comes as None with its size.
    """

    def __init__(self, sess: zenoh.Session, key: str):
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_PAYLOADS)
        self.dropped = 0
        self.received = 0
        self._sub = sess.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        size = len(sample.payload)
        payload = sample.payload.to_bytes() if size <= codec.MAX_PAYLOAD_BYTES else None
        try:
            self.queue.put_nowait((str(sample.key_expr), payload, time.time_ns(), size))
        except queue.Full:
            self.dropped += 1

    def take(self, timeout: float):
        """The next item, or None after timeout seconds."""
        try:
            item = self.queue.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None
        self.received += 1
        return item

    def close(self) -> None:
        self._sub.undeclare()


def _listen(args, handle, tick=None, period: float | None = None) -> Listener:
    """Subscribe to args.key and hand each item to handle(...) until a stop, --seconds or handle() returns False;
    tick() every period seconds. Returns the listener (closed) for its counts."""
    stop = _stop_event()
    sess = _open(args)
    listener = Listener(sess, args.key)
    start = time.monotonic()
    deadline = start + args.seconds if args.seconds else None
    next_tick = start + period if period else None
    try:
        while not stop.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if next_tick is not None and now >= next_tick:
                tick()
                next_tick += period * max(1, int((now - next_tick) / period) + 1)
            wake = min(t for t in (deadline, next_tick, now + 0.1) if t is not None)
            item = listener.take(wake - now)
            if item is not None and handle(*item) is False:
                break
    finally:
        listener.close()
        sess.close()
    if listener.dropped:
        print(f"imubus {args.command}: {listener.dropped} payloads arrived faster than they could be handled and "
              "were skipped", file=sys.stderr)
    return listener


def _nothing(args, listener: Listener) -> int:
    """Exit code and message when nothing arrived on the key."""
    if listener.received:
        return 0
    print(f"imubus {args.command}: nothing received on {args.key}"
          + (f" in {args.seconds:g} s" if args.seconds else ""), file=sys.stderr)
    return 1


# -- echo --------------------------------------------------------------------------------------
def run_echo(args) -> int:
    """Print every sample on the key expression, one line each (or one JSON object each)."""
    printed = 0

    def handle(key, payload, arrival_ns, size):
        nonlocal printed
        if payload is None:
            _emit(json.dumps({"key": key, "error": f"{size} bytes, over the {codec.MAX_PAYLOAD_BYTES}-byte limit"})
                  if args.json else f"{key}  {size} bytes, over the {codec.MAX_PAYLOAD_BYTES}-byte limit: not read")
            return True
        d = streams.decode(payload)
        if d.batch is not None:
            for record in d.batch:
                _emit(json.dumps(streams.sample_json(key, d.kind, record)) if args.json
                      else streams.sample_line(key, d.kind, record, arrival_ns))
                printed += 1
                if args.count and printed >= args.count:
                    return False
            return True
        if d.error is not None:
            _emit(json.dumps({"key": key, "error": d.error}) if args.json else f"{key}  {d.error}")
        else:
            _emit(json.dumps({"key": key, "document": d.document}) if args.json
                  else f"{key}  {json.dumps(d.document, separators=(',', ':'))}")
        printed += 1
        return not (args.count and printed >= args.count)

    return _nothing(args, _listen(args, handle))


# -- hz ----------------------------------------------------------------------------------------
def run_hz(args) -> int:
    """Print each key's rate and jitter every --period seconds."""
    rates: dict[str, streams.Rate] = {}
    fresh: set[str] = set()

    def handle(key, payload, arrival_ns, size):
        d = streams.decode(payload) if payload is not None else streams.Decoded(error="too large")
        rate = rates.setdefault(key, streams.Rate(args.window))
        if d.batch is not None and len(d.batch):
            rate.add(arrival_ns, len(d.batch), int(d.batch["t_sensor_ns"][-1]))
        else:
            rate.add(arrival_ns)
        fresh.add(key)

    def tick():
        for key in sorted(rates):
            s = rates[key].summary()
            if key not in fresh:
                _emit(f"{key}: no new payloads")
            elif s is not None:
                _emit(streams.rate_line(key, s))
        fresh.clear()

    return _nothing(args, _listen(args, handle, tick, args.period))


# -- latency -----------------------------------------------------------------------------------
def run_latency(args) -> int:
    """Print each key's end-to-end latency (now - t_host_ns) every --period seconds, and over the whole run."""
    found: dict[str, streams.Latency] = {}
    skipped = 0

    def handle(key, payload, arrival_ns, size):
        nonlocal skipped
        d = streams.decode(payload) if payload is not None else streams.Decoded(error="too large")
        if d.batch is None:
            skipped += 1  # a status report, or a payload without samples
            return
        found.setdefault(key, streams.Latency()).add(arrival_ns, d.batch["t_host_ns"])

    def tick():
        for key in sorted(found):
            d = found[key].take_period()
            _emit(streams.latency_line(key, d) if d else f"{key}: no new samples")

    listener = _listen(args, handle, tick, args.period)
    for key in sorted(found):
        d = found[key].whole_run()
        if d:
            _emit(f"over the run: {streams.latency_line(key, d)}")
    if listener.received and not found:
        print(f"imubus latency: no samples on {args.key}, only {skipped} payloads without sample times",
              file=sys.stderr)
        return 1
    return _nothing(args, listener)


# -- check -------------------------------------------------------------------------------------
def run_check(args) -> int:
    """Check every data payload on the key expression for --seconds; one line per kind of violation; 1 on any."""
    checker = contract_check.Checker()
    status = 0

    def handle(key, payload, arrival_ns, size):
        nonlocal status
        try:
            if keys.parse(key)[1] == "status":
                status += 1  # JSON status reports are not a data stream
                return
        except ValueError:
            pass  # not even an imubus key: the checker says so
        if payload is None:
            checker.oversized(key)
        else:
            checker.feed(key, payload)

    listener = _listen(args, handle)
    if not checker.streams:
        print(f"imubus check: nothing to check on {args.key} in {args.seconds:g} s"
              + (f" ({status} status reports only)" if status else ""), file=sys.stderr)
        return 1
    for line in checker.lines():
        _emit(line)
    if listener.dropped:
        _emit(f"imubus check: {listener.dropped} payloads arrived faster than they could be checked and were "
              "skipped: the seq holes they leave are not the stream's")
    return 0 if checker.ok else 1


# -- ls ----------------------------------------------------------------------------------------
def run_ls(args) -> int:
    """List the services alive on the bus (once, or refreshed like top with --watch)."""
    stop = _stop_event()
    sess = _open(args)
    book, lock, changed = roster.Roster(), threading.Lock(), threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        try:
            device, _, service = keys.parse(str(sample.key_expr))
        except ValueError:
            return
        with lock:
            book.token(device, service or "?", sample.kind == zenoh.SampleKind.PUT, time.monotonic())
        changed.set()  # someone came or went: redraw at once

    def on_status(sample: zenoh.Sample) -> None:
        try:
            device, _, service = keys.parse(str(sample.key_expr))
        except ValueError:
            return
        try:
            report = json.loads(codec.payload_of(sample))
        except (ValueError, codec.CodecError):
            report = None  # listed, as a service whose report cannot be read
        with lock:
            book.status(device, service or "?", report, time.monotonic())

    subs = [sess.liveliness().declare_subscriber(keys.alive(args.device, "*"), on_token, history=True),
            sess.declare_subscriber(keys.status(args.device, "*"), on_status)]
    try:
        if args.watch:
            _watch(args, book, lock, changed, stop)
        else:
            _once(args, book, lock, stop)
    finally:
        for s in subs:
            s.undeclare()
        sess.close()
    return 0


def _render(args, book: roster.Roster, lock, clear: bool) -> None:
    with lock:
        rows = book.rows(time.monotonic())
    if args.json:
        _emit(json.dumps(rows))
        return
    head = f"imubus ls  {time.strftime('%H:%M:%S')}  {roster.headline(rows)}"
    _emit((CLEAR if clear else "") + head + "\n" + roster.table(rows) + ("" if clear else "\n"))


def _settle(args, book: roster.Roster, lock, stop: threading.Event) -> None:
    """Wait until every service known by its token has reported its status, or --wait has passed."""
    start = time.monotonic()
    while not stop.is_set():
        elapsed = time.monotonic() - start
        with lock:
            settled = elapsed >= LS_SETTLE_S and book.entries and not book.pending()
        if settled or elapsed >= args.wait:
            return
        stop.wait(0.05)


def _once(args, book: roster.Roster, lock, stop: threading.Event) -> None:
    _settle(args, book, lock, stop)
    with lock:
        rows = book.rows(time.monotonic())
    if not rows and not args.json:
        print(f"imubus ls: no imubus service on the bus (waited {args.wait:g} s)", file=sys.stderr)
        return
    _emit(json.dumps(rows) if args.json else roster.table(rows))


def _watch(args, book: roster.Roster, lock, changed: threading.Event, stop: threading.Event) -> None:
    clear = sys.stdout.isatty() and not args.json
    deadline = time.monotonic() + args.seconds if args.seconds else None
    _settle(args, book, lock, stop)  # the first picture with the reports of the services already there
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        changed.clear()
        _render(args, book, lock, clear)
        wait = args.interval if deadline is None else min(args.interval, max(deadline - time.monotonic(), 0))
        changed.wait(wait)  # a token came or went: redraw now


# -- the command lines -------------------------------------------------------------------------
def _parser(commands, name: str, help: str, description: str, run, key: bool = True):
    p = commands.add_parser(name, help=help, description=description, formatter_class=HelpFormatter)
    if key:
        p.add_argument("key", type=_key_expr, metavar="KEY",
                       help="a key expression, wildcards allowed: imu/imu0/raw, imu/*/attitude/*, imu/**")
    p.set_defaults(run=lambda args: _guarded(name, run, args))
    return p


def _guarded(name: str, run, args) -> int:
    try:
        return run(args)
    except BusError as e:
        print(f"imubus {name}: error: {e}", file=sys.stderr)
        return 1


def _seconds(p, default=None, what="stop after this many seconds (default: run until Ctrl-C)") -> None:
    p.add_argument("--seconds", type=positive_float, default=default, metavar="S", help=what)


def add_parsers(commands) -> None:
    """Register ls, echo, hz, latency and check."""
    p = _parser(commands, "ls", "the devices and services alive on the bus, with their health",
                "List every service whose liveliness token is on the bus (imu/<device>/alive/<service>), with "
                "the state, uptime, main rate, drops and latency of its latest status report. A service whose "
                "token is withdrawn (it crashed, was killed, lost its link) is shown gone at once, whatever its "
                "last report said.", run_ls, key=False)
    p.add_argument("--device", type=_device, default=keys.ANY, help="only this device (default: every device)")
    p.add_argument("--watch", action="store_true", help="refresh like top, at once when a service comes or goes")
    p.add_argument("--interval", type=positive_float, default=1.0, metavar="S", help="--watch: refresh period")
    p.add_argument("--wait", type=positive_float, default=LS_WAIT_S, metavar="S",
                   help="how long at most to wait for the status reports of the services found, before the "
                        "(first) table")
    p.add_argument("--json", action="store_true", help="the rows as a JSON array (one per refresh with --watch)")
    _seconds(p, what="--watch: stop after this many seconds (default: until Ctrl-C)")
    session.add_arguments(p)

    p = _parser(commands, "echo", "print the samples on a key, decoded, one line each",
                "Print every sample that arrives on KEY, decoded: one line per sample (seq, sensor time, its age "
                "now - t_host_ns, the values, the flags by name), status reports as their JSON, anything else as "
                "what is wrong with it.", run_echo)
    p.add_argument("--json", action="store_true", help="one JSON object per sample, every field (NaN as null)")
    p.add_argument("--count", type=_count, metavar="N", help="stop after N samples")
    _seconds(p)
    session.add_arguments(p)

    p = _parser(commands, "hz", "the rate of a key's samples and its jitter",
                "Every --period seconds, per key: samples per second, payloads per second, the interval "
                "between payloads and its jitter (standard deviation), min and max, over the last --window "
                "payloads; and the rate of the samples' own sensor clock.", run_hz)
    p.add_argument("--period", type=positive_float, default=1.0, metavar="S", help="how often to print")
    p.add_argument("--window", type=_count, default=10_000, metavar="N", help="payloads the figures are taken over")
    _seconds(p)
    session.add_arguments(p)

    p = _parser(commands, "latency", "the end-to-end latency of a key's samples",
                "Every --period seconds, per key: the distribution of now - t_host_ns of the samples received "
                "in that period (min, p50, p90, p99, p99.9, max, mean, ms), and over the whole run at the end. "
                "t_host_ns is set when acquire received the sample: across hosts, their clocks must agree.",
                run_latency)
    p.add_argument("--period", type=positive_float, default=1.0, metavar="S", help="how often to print")
    _seconds(p)
    session.add_arguments(p)

    p = _parser(commands, "check", "check a stream against the wire contract",
                "Subscribe to KEY for --seconds and check every payload against docs/contract.md: magic, version, "
                "kind, record size and length; seq increasing without repeats and times monotonic (a RESTART "
                "may begin them again); finite values; unit quaternions and up vectors; only documented flags; "
                "rest consistent with q and the angles with rest. One line per kind of violation with its count "
                "and first offending seq, one line per key; exit code 1 on any violation or if nothing arrived.",
                run_check)
    _seconds(p, default=5.0, what="how long to check")
    session.add_arguments(p)
