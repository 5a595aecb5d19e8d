"""The recorder's CPU cost per sample, and whether it drops, against a bare subscriber in the same run.

  python bench/record.py [--rates 1000,8000] [--batch 10] [--algorithms 2] [--seconds 10]

For each rate this script publishes a synthetic pipeline from its own Zenoh session: raw, calibrated,
one attitude per algorithm and truth, --batch samples per payload, on an absolute schedule and with
congestion control BLOCK (so nothing is dropped before the subscriber). It does so twice, one
subscriber at a time, each a process of its own subscribed to imu/<device>/**:

- baseline: bench/zenoh_count.py, a bare Zenoh subscriber that only counts payloads and samples;
- record: imubus-record, writing everything (zstd chunks, ROS 2 mirrors) to a temporary file.

CPU = user + system time of the subscriber process (/proc/<pid>/stat, Linux), from just before the
first payload to 1 s after the last; per sample = per IMU sample (one record of each stream).
dropped = the recorder's dropped_* counters; lost = samples published minus samples the subscriber
counted (baseline) or the file holds (record).
"""

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from imubus_contract import codec, keys, messages, recording, session
from imubus_contract.messages import Kind

COUNT_SCRIPT = Path(__file__).resolve().parent / "zenoh_count.py"
DRAIN_S = 1.0  # after the last payload: time for the subscriber to finish, inside the CPU window
STOP_TIMEOUT_S = 30.0


def log(message: str) -> None:
    """A progress line on stderr."""
    print(f"[bench {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (all its threads), s."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Source:
    """A synthetic pipeline's payloads, batch after batch: raw, calibrated, attitude per algorithm, truth."""

    def __init__(self, device: str, batch: int, algorithms: int, rate: float):
        self.period_ns = int(1e9 / rate)
        streams = [(keys.raw(device), Kind.RAW), (keys.calibrated(device), Kind.CALIBRATED),
                   *[(keys.attitude(device, f"alg{i}"), Kind.ATTITUDE) for i in range(algorithms)],
                   (keys.truth(device), Kind.TRUTH)]
        self.streams = []
        for key, kind in streams:
            b = messages.empty(kind, batch)
            if kind == Kind.CALIBRATED:
                b["acc"] = [0.0, 0.0, 9.81]
            if kind in (Kind.ATTITUDE, Kind.TRUTH):
                b["q"] = [1.0, 0.0, 0.0, 0.0]
            self.streams.append((key, kind, b))
        self.batch = batch

    def payloads(self, n: int, t0_ns: int) -> list[tuple[str, bytes]]:
        """The payloads of batch n."""
        seqs = np.arange(n * self.batch, (n + 1) * self.batch)
        out = []
        for key, kind, b in self.streams:
            b["seq"] = seqs
            b["t_host_ns"] = t0_ns + seqs * self.period_ns
            b["flags"] = messages.RESTART * (seqs == 0)
            out.append((key, codec.encode(kind, b)))
        return out


@dataclass
class Result:
    rate: float
    who: str
    samples: int = 0  # IMU samples published
    cpu_s: float = float("nan")
    dropped: int = 0
    lost: int = 0
    queue_peak: int | None = None
    late_s: float = 0.0  # how far the publisher fell behind its schedule
    error: str | None = None

    @property
    def us_per_sample(self) -> float:
        return self.cpu_s / self.samples * 1e6 if self.samples else float("nan")


def _publish(zs: zenoh.Session, source: Source, rate: float, seconds: float) -> tuple[int, float]:
    """Publish for `seconds`; (batches published, seconds behind schedule at the end)."""
    pubs = {key: zs.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for key, _, _ in source.streams}
    period = source.batch / rate
    n_batches = int(seconds * rate / source.batch)
    t0_ns, start = time.time_ns(), time.monotonic()
    for n in range(n_batches):  # an absolute schedule: a late batch is caught up at once
        delay = start + n * period - time.monotonic()
        if delay > 0.001:
            time.sleep(delay)
        for key, payload in source.payloads(n, t0_ns):
            pubs[key].put(payload)
    late = time.monotonic() - start - n_batches * period
    for p in pubs.values():
        p.undeclare()
    return n_batches, max(0.0, late)


def _wait_matched(zs: zenoh.Session, source: Source, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """Until every stream's publisher has the subscriber (so nothing published is missed)."""
    pubs = [zs.declare_publisher(key) for key, _, _ in source.streams]
    try:
        deadline = time.monotonic() + timeout
        while not all(p.matching_status.matching for p in pubs):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the subscriber is not there (exit {proc.poll()})")
            time.sleep(0.05)
    finally:
        for p in pubs:
            p.undeclare()


def _stop(proc: subprocess.Popen) -> tuple[int, str, str]:
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def measure(who: str, rate: float, args, tmp: Path) -> Result:
    """One subscriber at one rate, against a fresh rendezvous of this script's own session."""
    rendezvous = f"tcp/127.0.0.1:{free_port()}"
    zs = session.open_session(argparse.Namespace(zenoh_mode="peer", zenoh_connect="none", zenoh_listen=rendezvous,
                                                 zenoh_multicast=None, zenoh_config=None))
    flags = session.zenoh_argv("peer", connect=[rendezvous], listen=["tcp/127.0.0.1:0"])
    source = Source(args.device, args.batch, args.algorithms, rate)
    out = tmp / f"{who}-{rate:g}.mcap"
    statuses: list[dict] = []
    status_sub = zs.declare_subscriber(keys.status(args.device, "record"),
                                       lambda s: statuses.append(json.loads(s.payload.to_bytes())))
    if who == "baseline":
        argv = [sys.executable, str(COUNT_SCRIPT), "--sub", f"imu/{args.device}/**", *flags]
    else:
        argv = [sys.executable, "-m", "imubus_record", str(out), "--device", args.device, *flags]
    env = {k: v for k, v in os.environ.items() if not k.startswith("IMUBUS_")}  # flags say it all
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    result = Result(rate, who)
    try:
        _wait_matched(zs, source, proc)
        time.sleep(0.5)  # past the start-up's own work (imports done, first status sent)
        cpu0 = cpu_seconds(proc.pid)
        batches, result.late_s = _publish(zs, source, rate, args.seconds)
        time.sleep(DRAIN_S)
        result.cpu_s = cpu_seconds(proc.pid) - cpu0
        result.samples = batches * args.batch
    except RuntimeError as e:
        result.error = str(e)
    finally:
        code, stdout, stderr = _stop(proc)
        time.sleep(0.2)  # the recorder's last status
        status_sub.undeclare()
        zs.close()
    if result.error:
        return result
    if code != 0:
        result.error = f"exit {code}: {stderr.strip().splitlines()[-1:] or ''}"
        return result
    expected = result.samples * len(source.streams)
    if who == "baseline":
        counted = int(stdout.split("samples")[1].split()[0])
        result.lost = expected - counted
    else:
        final = statuses[-1] if statuses else {}
        counters = final.get("counters", {})
        result.dropped = sum(v for k, v in counters.items() if k.startswith("dropped_"))
        result.queue_peak = final.get("detail", {}).get("queue_peak")
        kept = sum(len(codec.decode(e.data)[1]) for e in recording.read(out) if e.encoding == recording.IMUBUS_ENCODING)
        result.lost = expected - kept
        log(f"record at {rate:g} Hz: {os.path.getsize(out) / 2**20:.1f} MiB for {args.seconds:g} s")
        out.unlink()
    return result


def table(results: list[Result], args) -> str:
    """The results as a small text table, with the record/baseline ratio per rate."""
    lines = [f"batch {args.batch}; raw, calibrated, truth and {args.algorithms} attitude stream(s); "
             f"{args.seconds:g} s per run; CPU per IMU sample",
             f"{'rate Hz':>8}  {'subscriber':<10}{'samples':>9}{'cpu µs/sample':>15}{'cpu %':>7}{'dropped':>9}"
             f"{'lost':>6}{'queue peak':>12}"]
    for r in results:
        if r.error:
            lines.append(f"{r.rate:>8g}  {r.who:<10}  failed: {r.error}")
            continue
        peak = "-" if r.queue_peak is None else str(r.queue_peak)
        lines.append(f"{r.rate:>8g}  {r.who:<10}{r.samples:>9}{r.us_per_sample:>15.2f}"
                     f"{100 * r.cpu_s / (args.seconds + DRAIN_S):>7.1f}{r.dropped:>9}{r.lost:>6}{peak:>12}"
                     + (f"   (publisher {r.late_s:.2f} s late)" if r.late_s > 0.1 else ""))
    for rate in args.rates:
        pair = {r.who: r for r in results if r.rate == rate and not r.error}
        if {"baseline", "record"} <= pair.keys():
            lines.append(f"{rate:>8g}  ratio     {pair['record'].us_per_sample / pair['baseline'].us_per_sample:>24.1f}x"
                         "  (record / baseline)")
    return "\n".join(lines)


def _rates(text: str) -> list[float]:
    try:
        rates = [float(r) for r in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected rates such as 1000,8000, got {text!r}") from None
    if not rates or any(r <= 0 for r in rates):
        raise argparse.ArgumentTypeError(f"rates must be positive, got {text!r}")
    return rates


def main(argv: list[str] | None = None) -> int:
    """Measure both subscribers at every rate, print the table; 1 if a run failed."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--rates", type=_rates, default=[1000.0, 8000.0], metavar="HZ,HZ", help="sample rates")
    p.add_argument("--batch", type=int, default=10, metavar="N", help="samples per payload")
    p.add_argument("--algorithms", type=int, default=2, metavar="N", help="attitude streams (one per algorithm)")
    p.add_argument("--seconds", type=float, default=10.0, help="publishing time per run")
    p.add_argument("--device", default="benchrec", help="device name")
    p.add_argument("--only", choices=["baseline", "record"], help="run one subscriber only; both when not given")
    args = p.parse_args(argv)
    if not (args.batch >= 1 and args.algorithms >= 0 and args.seconds > 0):
        p.error("--batch must be >= 1, --algorithms >= 0, --seconds > 0")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    results = []
    with tempfile.TemporaryDirectory(prefix="imubus-bench-record-") as tmp:
        for rate in args.rates:
            for who in ("baseline", "record"):
                if args.only in (None, who):
                    log(f"{who} at {rate:g} Hz, batch {args.batch}, {args.seconds:g} s")
                    results.append(measure(who, rate, args, Path(tmp)))
    print(table(results, args))
    return 1 if any(r.error for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
