"""Fusion speed: offline samples/s of every registered algorithm, and the live cost of one sample.

    .venv/bin/python bench/fusion_speed.py [--samples 100000] [--runs 5] [--rate 285.714] [--algorithm NAME ...]

The input is a synthetic recording (a tilted sensor turning and shaking, accelerometer and gyro
noise of a consumer MEMS IMU) at the given rate. For each algorithm:
- offline: imubus_fuse.attitude.run over the whole recording, once to load any compiled code,
  then --runs times; the median samples/s is reported;
- update: µs per sample of Filter.update() called once per sample (the per-sample interface);
- batch 1: µs per sample of attitude.Runner.fuse() given one CALIBRATED record at a time, what the
  live service does with a message holding one sample (median over the samples of --live-samples).
"""

import argparse
import statistics
import sys
import time

import numpy as np
from imubus_contract import messages

from imubus_fuse import attitude, filters


def recording(n: int, rate: float, seed: int = 0):
    """t (ns), gyro (rad/s), acc (m/s²) of a plausible motion: turning about a wandering axis, shaken."""
    rng = np.random.default_rng(seed)
    t = np.round(np.arange(n) * (1e9 / rate)).astype(np.int64)
    s = np.arange(n) / rate
    gyro = np.column_stack([np.sin(0.7 * s), 0.5 * np.cos(0.3 * s), 0.2 * np.sin(1.1 * s)]) + rng.normal(0, 0.002, (n, 3))
    acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.5, (n, 3))
    return t, gyro, acc


def offline_rate(name: str, t, gyro, acc, runs: int) -> float:
    """Median samples/s over runs (after one run that loads compiled code)."""
    filt = filters.create(name)
    attitude.run(filt, t[:1000], gyro[:1000], acc[:1000])
    rates = []
    for _ in range(runs):
        start = time.perf_counter()
        attitude.run(filt, t, gyro, acc)
        rates.append(len(t) / (time.perf_counter() - start))
    return statistics.median(rates)


def update_us(name: str, t, gyro, acc, n: int) -> float:
    """µs per call of update() with one sample (Python floats in, as a caller with one reading has)."""
    filt = filters.create(name)
    dt = np.diff(t, prepend=t[0]) * 1e-9
    g, a, d = gyro[:n].tolist(), acc[:n].tolist(), dt[:n].tolist()
    for i in range(min(n, 200)):  # compiled code loaded, caches warm
        filt.update(g[i], a[i], d[i])
    filt.reset()
    start = time.perf_counter()
    for i in range(n):
        filt.update(g[i], a[i], d[i])
    return (time.perf_counter() - start) / n * 1e6


def batch_one_us(name: str, t, gyro, acc, n: int) -> float:
    """Median µs of Runner.fuse() on one CALIBRATED record: the live path per message."""
    batch = messages.empty(messages.Kind.CALIBRATED, len(t))
    batch["t_sensor_ns"], batch["gyro"], batch["acc"] = t, gyro, acc
    runner = attitude.Runner(filters.create(name))
    for i in range(min(n, 200)):
        runner.fuse(batch[i:i + 1])
    costs = []
    for i in range(200, 200 + n):
        start = time.perf_counter()
        runner.fuse(batch[i:i + 1])
        costs.append(time.perf_counter() - start)
    return statistics.median(costs) * 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000, help="samples in the synthetic recording")
    parser.add_argument("--runs", type=int, default=5, help="timed runs per algorithm; the median is reported")
    parser.add_argument("--rate", type=float, default=285.714, help="Hz; sample rate of the recording")
    parser.add_argument("--live-samples", type=int, default=5000, help="samples fed one at a time for the "
                        "update and batch-1 figures")
    parser.add_argument("--algorithm", action="append", choices=filters.names(),
                        help="algorithm to measure (repeatable; default: every registered one)")
    args = parser.parse_args(argv)
    if args.samples < 1000 or args.runs < 1 or not args.rate > 0 or not 1 <= args.live_samples <= args.samples - 200:
        parser.error("--samples must be >= 1000, --runs >= 1, --rate > 0 and 1 <= --live-samples <= --samples - 200")
    t, gyro, acc = recording(args.samples, args.rate)
    print(f"{args.samples} samples at {args.rate:g} Hz, median of {args.runs} runs; "
          f"update and batch 1 over {args.live_samples} samples")
    print(f"{'algorithm':20s} {'offline samples/s':>18s} {'update µs':>10s} {'batch 1 µs':>11s}")
    for name in args.algorithm or filters.names():
        if getattr(filters.get(name), "offline_only", False):
            rate = offline_rate(name, t, gyro, acc, args.runs)
            print(f"{name:20s} {rate:18,.0f} {'offline':>10s} {'offline':>11s}", flush=True)
            continue
        rate = offline_rate(name, t, gyro, acc, args.runs)
        one = update_us(name, t, gyro, acc, args.live_samples)
        batch = batch_one_us(name, t, gyro, acc, args.live_samples)
        print(f"{name:20s} {rate:18,.0f} {one:10.1f} {batch:11.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
