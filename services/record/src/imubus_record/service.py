"""The record service: every key of a device, and any other key expression asked for, into MCAP.

Zenoh callbacks only enqueue (key, payload bytes, arrival ns, encoding) on a bounded queue; one
writer thread writes, so the file is only ever touched from one thread and a slow disk never holds
up Zenoh's threads. A full queue drops the payload and counts it (dropped_queue_full).
"""

import argparse
import threading
import time
from collections import deque
from pathlib import Path

import zenoh

from imubus_contract import codec, keys
from imubus_contract.recording import COMPRESSIONS, FLUSH_S
from imubus_contract.service import Service, make_parser, positive_float

from .output import Output, check_path
from .recorder import Recorder

DEFAULT_QUEUE = 16384  # payloads: 2 s of an 8 kHz pipeline in batches of 10 with four algorithms
POLL_S = 0.02  # an idle writer thread looks for payloads this often (and flushes on the time bound)
DETAIL_EVERY_S = 0.5  # the status detail is refreshed this often
QUERY_TIMEOUT_S = 5.0
STOP_TIMEOUT_S = 60.0  # the writer thread's time to write what is queued and close the file


def _positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """The imubus-record command line (also `imubus record`, prog naming it)."""
    p = make_parser("record", "Record every key of a device (raw, calibrated, every attitude, truth, status, "
                              "and the calibration in force, asked of its queryable at the start and whenever "
                              "it changes) into an MCAP file: each Zenoh payload byte for byte, on a channel "
                              "named by its key, plus ROS 2 sensor_msgs/msg/Imu messages that Foxglove and "
                              "ROS 2 tools read. docs/recording.md describes the file.")
    if prog:
        p.prog = prog
    p.add_argument("output", metavar="OUT.mcap",
                   help="the recording to create (never over an existing one); with --max-duration or "
                        "--max-size, the parts OUT_0.mcap, OUT_1.mcap, ... as rosbag2 names them")
    p.add_argument("--keys", nargs="+", action="extend", default=[], metavar="EXPR",
                   help="also record these Zenoh key expressions (e.g. 'imu/other/**'), besides imu/<device>/**")
    p.add_argument("--compression", choices=list(COMPRESSIONS), default="zstd", help="how chunks are compressed")
    p.add_argument("--max-duration", type=positive_float, metavar="SECONDS",
                   help="split: begin a new part when the current one spans this long")
    p.add_argument("--max-size", type=_positive_int, metavar="BYTES",
                   help="split: begin a new part when the current one reaches this size on disk (it may "
                        "overrun by one chunk, at most half a second of data, and its summary)")
    p.add_argument("--queue-size", type=_positive_int, default=DEFAULT_QUEUE, metavar="PAYLOADS",
                   help="payloads waiting to be written before new ones are dropped (and counted)")
    return p


def configure(args) -> None:
    """Check that the options go together and the recording can be made; ValueError if not."""
    check_path(Path(args.output), split=args.max_duration is not None or args.max_size is not None)
    for expr in args.keys:
        try:
            zenoh.KeyExpr(expr)
        except zenoh.ZError:
            raise ValueError(f"--keys {expr!r} is not a Zenoh key expression (chunks separated by '/', "
                             "'*' and '**' as whole chunks)") from None


class Inbox:
    """A bounded queue from Zenoh's callback threads to the one writer thread.

    Why not queue.Queue: its lock and condition cost a few µs per payload on Zenoh's threads, thousands
    of times a second. A deque's append and popleft are atomic; the writer polls it when it runs dry.
    """

    def __init__(self, size: int):
        self.size = size
        self._items: deque = deque()
        self.peak = 0  # the most payloads that waited at once

    def put(self, item) -> bool:
        """Queue an item; False, and nothing queued, when the queue is full."""
        # Without a lock, callbacks on several threads may pass this test together: the bound is a guard
        # on memory, overrun by at most that many items, never a reason to block.
        if len(self._items) >= self.size:
            return False
        self._items.append(item)
        return True

    def end(self) -> None:
        """Queue the end (never refused): the writer writes what came before, then stops."""
        self._items.append(None)

    def get(self):
        """The oldest item; IndexError when there is none."""
        self.peak = max(self.peak, len(self._items))
        return self._items.popleft()


def _work(inbox: Inbox, recorder: Recorder, svc: Service) -> None:
    """The writer thread: write what is queued until the end, then close the file."""
    next_detail = 0.0

    def report() -> None:
        recorder.sync_counters()
        svc.detail = {**recorder.detail(), "queue_peak": inbox.peak}  # replaced whole: the status thread reads it

    while True:
        try:
            item = inbox.get()
        except IndexError:
            item = ()
        if item is None:
            break
        try:
            if item:
                recorder.handle(*item)
            else:
                recorder.idle()
                time.sleep(POLL_S)
        except Exception as e:  # one unusable payload must not end the recording
            svc.drop("internal", f"{type(e).__name__}: {e}")
        now = time.monotonic()
        if now >= next_detail:
            next_detail = now + DETAIL_EVERY_S
            report()
    try:
        recorder.close()
    except Exception as e:  # never a traceback: say what is left
        svc.log.error("closing %s failed (%s: %s); it may lack its summary", recorder.output.writer.path,
                      type(e).__name__, e)
    report()


def run(args: argparse.Namespace) -> int:
    """Record until SIGINT/SIGTERM, --duration, or a write failure; returns the exit code."""
    with Service("record", args) as svc:
        try:
            output = Output(args.output, args.compression, args.max_duration, args.max_size, flush_s=FLUSH_S)
        except OSError as e:
            svc.log.error("cannot create %s: %s", args.output, e.strerror or e)
            return 1
        inbox = Inbox(args.queue_size)
        cal_key = keys.calibration(svc.device)

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is None:
                svc.count("calibration_query_errors")
                return
            sample = reply.ok
            try:
                payload = codec.payload_of(sample)
            except codec.CodecError as e:
                svc.drop("oversized", str(e))
                return
            if not inbox.put((str(sample.key_expr), payload, time.time_ns(), sample.encoding)):
                svc.drop("queue_full", "calibration reply: the queue is full")

        def ask_calibration() -> None:
            try:
                svc.session.get(cal_key, on_reply, timeout=QUERY_TIMEOUT_S)
            except zenoh.ZError as e:
                svc.count("calibration_query_errors")
                svc.log.warning("cannot ask %s for the calibration in force: %s", cal_key, e)

        def enqueue(sample: zenoh.Sample) -> None:
            arrival = time.time_ns()
            try:
                payload = codec.payload_of(sample)
            except codec.CodecError as e:
                svc.drop("oversized", str(e))
                return
            if not inbox.put((str(sample.key_expr), payload, arrival, sample.encoding)):
                svc.drop("queue_full", f"writing falls behind; the queue of {args.queue_size} payloads is full")

        def only_new(earlier: list[zenoh.KeyExpr]):
            # A key matched by several expressions arrives once per subscriber: record it once.
            def on_sample(sample: zenoh.Sample) -> None:
                if not any(e.includes(sample.key_expr) for e in earlier):
                    enqueue(sample)
            return on_sample

        recorder = Recorder(output, svc, ask_calibration)
        # A daemon: should it hang on a dead disk, the process still ends (the file without its summary).
        worker = threading.Thread(target=_work, args=(inbox, recorder, svc), name="record-writer", daemon=True)
        worker.start()
        exprs = [f"{keys.ROOT}/{svc.device}/**", *args.keys]
        subs = []
        try:
            for i, expr in enumerate(exprs):
                callback = enqueue if i == 0 else only_new([zenoh.KeyExpr(e) for e in exprs[:i]])
                subs.append(svc.session.declare_subscriber(expr, callback))
            svc.count("calibration_queries")
            ask_calibration()  # the calibration in force at the start
            svc.log.info("recording %s to %s (%s%s)", ", ".join(exprs), args.output, args.compression,
                         f", split into {Path(args.output).stem}_<n>.mcap" if output.split else "")
            svc.wait()  # ready: the subscribers are in place, so a source started now loses nothing
        finally:
            for sub in subs:
                sub.undeclare()
            inbox.end()  # the writer drains the queue (it always does, also after a failure), then closes
            worker.join(timeout=STOP_TIMEOUT_S)
            if worker.is_alive():
                svc.log.error("the writer did not finish within %.0f s; %s may lack its summary",
                              STOP_TIMEOUT_S, output.writer.path)
        if recorder.failure is not None:
            return 1
        svc.log.info("recorded %d payloads (%d messages) in %s", sum(recorder.by_key.values()), output.messages,
                     ", ".join(str(p) for p in output.paths))
    return 0


def start(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Check the parsed command line, then record; a bad one gets its one-line error and exit code 2."""
    try:
        configure(args)
    except ValueError as e:
        return parser.fail(str(e))
    return run(args)


def main(argv=None, prog: str | None = None) -> int:
    """Run imubus-record; returns the exit code (0 on a clean stop)."""
    parser = build_parser(prog)
    return start(parser.parse_args(argv), parser)
