"""A bare Zenoh subscriber that only counts, the baseline of the recorder benchmark.

  zenoh_count.py --sub KEY_EXPR [--zenoh-* ...]

Counts the payloads it receives and the records they hold (the u32 at byte 8 of an imubus payload),
and prints "payloads N samples M" when SIGINT or SIGTERM stops it. It opens its session with the
imubus session set-up, so it joins the bus exactly like a service.
"""

import argparse
import sys
import threading

from imubus_contract import session, stopping


def main(argv: list[str] | None = None) -> int:
    """Count until SIGINT/SIGTERM, print the counts; 0 on a clean stop."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sub", required=True, help="key expression to subscribe to")
    session.add_arguments(p)
    args = p.parse_args(argv)
    stop = stopping.set_on_stop(threading.Event())
    counts = {"payloads": 0, "samples": 0}

    def on_sample(sample) -> None:
        payload = sample.payload.to_bytes()  # what any subscriber does: the bytes out of Zenoh
        counts["payloads"] += 1
        counts["samples"] += int.from_bytes(payload[8:12], "little") if payload[:4] == b"IMUB" else 1

    zs = session.open_session(args)
    try:
        sub = zs.declare_subscriber(args.sub, on_sample)
        print("subscribed", flush=True)
        stop.wait()
        sub.undeclare()
    finally:
        zs.close()
    print(f"payloads {counts['payloads']} samples {counts['samples']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
