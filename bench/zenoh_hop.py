"""Bare Zenoh hops for the latency benchmark: a timestamp source and an unchanged pass-through.

  zenoh_hop.py source --key KEY --rate HZ [--batch N] [--zenoh-* ...]
  zenoh_hop.py relay --sub KEY --pub KEY [--zenoh-* ...]

Every batch/rate seconds the source publishes one payload of `batch` packed little-endian
(seq u64, t_host_ns i64) records stamped with time.time_ns(), on the same absolute schedule and
with the same publisher options as the imubus acquire service; the relay republishes every
payload it receives, byte for byte. Both open their session with the imubus session set-up
(imubus_contract.session), so they join the bus exactly like a service.
"""

import argparse
import sys
import threading
import time

import numpy as np
import zenoh

from imubus_contract import session, stopping

STAMP = np.dtype([("seq", "<u8"), ("t_host_ns", "<i8")])


def decode(payload: bytes) -> np.ndarray:
    """The records of one source payload; ValueError if its size is not a whole number of records."""
    if len(payload) % STAMP.itemsize:
        raise ValueError(f"payload of {len(payload)} bytes is not a whole number of {STAMP.itemsize}-byte records")
    return np.frombuffer(payload, dtype=STAMP)


def run_source(zs, stop: threading.Event, key: str, rate_hz: float, batch: int) -> None:
    """Publish `batch` samples every batch/rate_hz seconds until stop is set."""
    pub = zs.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    records = np.zeros(batch, dtype=STAMP)
    period = batch / rate_hz
    start = time.monotonic()
    sent = 0
    try:
        while not stop.is_set():
            delay = start + (sent + 1) * period - time.monotonic()  # absolute schedule: late is caught up
            if delay > 0:
                stop.wait(delay)
                continue
            # Like the imubus acquire service: every sample of a batch is stamped when it is published.
            records["seq"] = np.arange(sent * batch, (sent + 1) * batch)
            records["t_host_ns"] = time.time_ns()
            pub.put(records.tobytes())
            sent += 1
    finally:
        pub.undeclare()


def run_relay(zs, stop: threading.Event, sub_key: str, pub_key: str) -> None:
    """Republish every payload from sub_key on pub_key unchanged, until stop is set."""
    pub = zs.declare_publisher(pub_key, congestion_control=zenoh.CongestionControl.BLOCK)
    busy = threading.Lock()  # held while a payload is republished: the publisher is undeclared between two
    closed = False

    def republish(sample) -> None:
        with busy:
            if not closed:
                pub.put(sample.payload)

    sub = zs.declare_subscriber(sub_key, republish)
    try:
        while not stop.wait(0.5):  # a timed wait: a SIGINT during an untimed one was seen left unserved
            pass
    finally:
        sub.undeclare()
        with busy:  # a payload still queued for the callback would be put on an undeclared publisher
            closed = True
        pub.undeclare()


def make_parser() -> argparse.ArgumentParser:
    """The command line of both roles."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    roles = p.add_subparsers(dest="role", required=True)
    src = roles.add_parser("source", help="publish stamped samples at a fixed rate",
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    src.add_argument("--key", required=True, help="key expression to publish on")
    src.add_argument("--rate", type=float, default=200.0, metavar="HZ", help="sample rate")
    src.add_argument("--batch", type=int, default=1, metavar="N", help="samples per published payload")
    relay = roles.add_parser("relay", help="republish one key's payloads unchanged on another key",
                             formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    relay.add_argument("--sub", required=True, help="key expression to subscribe to")
    relay.add_argument("--pub", required=True, help="key expression to republish on")
    for sub in (src, relay):
        session.add_arguments(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one role until SIGINT/SIGTERM; 0 on a clean stop."""
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.role == "source" and not (args.rate > 0 and args.batch >= 1):
        parser.error("--rate must be > 0 and --batch >= 1")
    stop = stopping.set_on_stop(threading.Event())
    zs = session.open_session(args)
    try:
        if args.role == "source":
            run_source(zs, stop, args.key, args.rate, args.batch)
        else:
            run_relay(zs, stop, args.sub, args.pub)
    finally:
        zs.close()  # an unclosed session can keep the process from exiting
    return 0


if __name__ == "__main__":
    sys.exit(main())
