"""Offline fusion speed: samples/s of every registered algorithm through the batch path the offline command uses.

    .venv/bin/python bench/fusion_speed.py [--samples 100000] [--runs 5] [--rate 285.714] [--algorithm NAME ...]

The input is a synthetic recording (a tilted sensor turning and shaking, accelerometer and gyro
noise of a consumer MEMS IMU) at the given rate; each algorithm fuses it with
imubus_fuse.attitude.run (its run_batch when it has one, update() per sample otherwise), once to
load any compiled code, then --runs times; the median is reported, with the path used.
"""

import argparse
import statistics
import sys
import time

import numpy as np

from imubus_fuse import attitude, filters


def recording(n: int, rate: float, seed: int = 0):
    """t (ns), gyro (rad/s), acc (m/s²) of a plausible motion: turning about a wandering axis, shaken."""
    rng = np.random.default_rng(seed)
    t = np.round(np.arange(n) * (1e9 / rate)).astype(np.int64)
    s = np.arange(n) / rate
    gyro = np.column_stack([np.sin(0.7 * s), 0.5 * np.cos(0.3 * s), 0.2 * np.sin(1.1 * s)]) + rng.normal(0, 0.002, (n, 3))
    acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.5, (n, 3))
    return t, gyro, acc


def measure(name: str, t, gyro, acc, runs: int) -> float:
    """Median samples/s over runs (after one run that loads compiled code)."""
    filt = filters.create(name)
    attitude.run(filt, t[:1000], gyro[:1000], acc[:1000])
    rates = []
    for _ in range(runs):
        start = time.perf_counter()
        attitude.run(filt, t, gyro, acc)
        rates.append(len(t) / (time.perf_counter() - start))
    return statistics.median(rates)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000, help="samples in the synthetic recording")
    parser.add_argument("--runs", type=int, default=5, help="timed runs per algorithm; the median is reported")
    parser.add_argument("--rate", type=float, default=285.714, help="Hz; sample rate of the recording")
    parser.add_argument("--algorithm", action="append", choices=filters.names(),
                        help="algorithm to measure (repeatable; default: every registered one)")
    args = parser.parse_args(argv)
    if args.samples < 1000 or args.runs < 1 or not args.rate > 0:
        parser.error("--samples must be >= 1000, --runs >= 1 and --rate > 0")
    t, gyro, acc = recording(args.samples, args.rate)
    print(f"{args.samples} samples at {args.rate:g} Hz, median of {args.runs} runs")
    for name in args.algorithm or filters.names():
        path = "run_batch" if hasattr(filters.get(name), "run_batch") else "update loop"
        rate = measure(name, t, gyro, acc, args.runs)
        print(f"{name:20s} {rate:12,.0f} samples/s  ({path})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
