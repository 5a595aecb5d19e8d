"""What one message costs a stage hot (back to back) and woken (after a pause, as a live service runs it).

    .venv/bin/python bench/wake.py [--messages 3000] [--pause-ms 1]

A live service at 1 kHz, batch 1, sleeps between messages: each message is handled by a thread that
has just woken, with its caches cold from the other processes that ran meanwhile. A tight loop over
the same work measures it hot. For each piece of per-message work of the calibrate and fuse stages
(one sample per message, the simulator's data), this prints the median CPU time of the handling
thread (µs) hot and woken after --pause-ms, and their ratio. "call" is an empty Python function call:
what waking alone adds. The bare relay of bench/latency.py does none of this work; the gap between the
stages' cost in latency.py and the relay's is what these pieces cost woken.
"""

import argparse
import statistics
import time

from imubus_acquire.sim import Simulator
from imubus_calibrate.bias import BiasTracker
from imubus_calibrate.convert import Conversion
from imubus_calibrate.profiles import load_profile
from imubus_contract import codec
from imubus_contract.messages import Kind
from imubus_contract.sequence import SeqWatch
from imubus_fuse import attitude, filters


def pieces(n: int):
    """(name, function of the message index) for each piece of per-message work, on n messages of one sample."""
    raw, _ = Simulator(1000.0, 0).next_batch(n, 0)
    raw["t_host_ns"] = raw["t_sensor_ns"]
    conversion = Conversion(load_profile("acc_gyro"))
    tracker, seqs = BiasTracker(), SeqWatch()
    raw_payloads = [codec.encode(Kind.RAW, raw[i:i + 1]) for i in range(n)]
    calibrated = [conversion.calibrate(raw[i:i + 1])[0] for i in range(n)]
    cal_payloads = [codec.encode(Kind.CALIBRATED, c) for c in calibrated]
    runners = {name: attitude.Runner(filters.create(name)) for name in ("inertial", "vqf")}

    def convert_and_track(i):  # as the live service calls it: payload to payload, no array made
        *_, rest = conversion.fill_and_track(raw_payloads[i], codec.new_payload(Kind.CALIBRATED, 1), 0, tracker,
                                             seqs.state)
        if rest is not None:  # (the service calls it once the payload is sent)
            rest()

    def fuse(name):  # as the live service calls it: payload to payload
        return lambda i: runners[name].fuse(cal_payloads[i], codec.new_payload(Kind.ATTITUDE, 1))

    return [
        ("call", lambda i: None),
        ("check RAW", lambda i: codec.check(raw_payloads[i], Kind.RAW)),
        ("view RAW", lambda i: codec.view(raw_payloads[i], expected=Kind.RAW)),
        ("convert + bias tracker", convert_and_track),
        ("decode CALIBRATED", lambda i: codec.decode(cal_payloads[i], expected=Kind.CALIBRATED)),
        ("fuse (inertial), Runner.fuse", fuse("inertial")),
        ("fuse (vqf), Runner.fuse", fuse("vqf")),
    ]


def cost_us(work, n: int, pause_s: float) -> float:
    """Median thread CPU time of work(i) over n calls, µs, each after a sleep of pause_s (0: back to back)."""
    clock, times = time.thread_time_ns, []
    for i in range(n):
        if pause_s:
            time.sleep(pause_s)
        t0 = clock()
        work(i)
        times.append(clock() - t0)
    return statistics.median(times) / 1e3


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--messages", type=int, default=3000, help="messages per measurement")
    p.add_argument("--pause-ms", type=float, default=1.0, help="sleep before each woken message, ms")
    args = p.parse_args()
    if args.messages < 10 or not args.pause_ms > 0:
        p.error("--messages must be at least 10 and --pause-ms positive")
    print(f"{'work per message':28s} {'hot us':>8s} {'woken us':>9s} {'ratio':>6s}")
    for name, work in pieces(args.messages):
        cost_us(work, min(args.messages, 200), 0.0)  # loads compiled code and warms the allocator
        hot, woken = cost_us(work, args.messages, 0.0), cost_us(work, args.messages, args.pause_ms / 1e3)
        print(f"{name:28s} {hot:8.1f} {woken:9.1f} {woken / hot if hot else float('nan'):6.1f}")
    print(f"woken: each call after a {args.pause_ms:g} ms sleep; CPU time of this thread (user + system), median")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
