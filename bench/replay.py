"""How fast `--speed max` replays a recording through calibrate and fuse, and whether any sample is lost.

  python bench/replay.py [--seconds 60] [--rate 1000] [--batch 1 10] [--algorithm inertial]

For each --batch: a recording of the simulator (--seconds at --rate, --batch samples per message,
as imubus-acquire --source sim --batch N publishes them) is written with RecordingWriter, then
replayed by imubus-acquire --source replay --speed max into imubus-calibrate and imubus-fuse,
each a real process, on loopback with multicast off. This script subscribes to the raw stream and
to every fused stream. Time = first raw sample here to the last attitude sample here; lost = the
samples of the recording missing from a fused stream (must be 0); dropped = what fuse counted
as dropped.
"""

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from imubus_acquire.sim import Simulator
from imubus_contract import codec, keys, recording, session
from imubus_contract.messages import RESTART, Kind

sys.path.insert(0, str(Path(__file__).resolve().parent))
from latency import Processes, free_port, log  # noqa: E402  (the bench's own helpers, next to this file)

T0 = 1_765_526_400_000_000_000


def write_recording(path: Path, device: str, seconds: float, rate_hz: float, batch: int) -> int:
    """A recording of the simulator as acquire publishes it: raw and truth, RESTART first; its samples."""
    sim = Simulator(rate_hz, 0)
    w = recording.RecordingWriter(path, ros2_mirrors=False)
    period = 1e9 / rate_hz
    n = int(round(seconds * rate_hz)) // batch
    for k in range(n):
        host = T0 + np.rint((k * batch + np.arange(batch)) * period).astype(np.int64)
        raw, truth = sim.next_batch(batch, host)
        if k == 0:
            raw["flags"][0] |= RESTART
            truth["flags"][0] |= RESTART
        w.add(keys.raw(device), codec.encode(Kind.RAW, raw), int(host[-1]))
        w.add(keys.truth(device), codec.encode(Kind.TRUTH, truth), int(host[-1]))
    w.close()
    return n * batch


class Watch:
    """Arrival times of the raw stream, the seqs of every fused stream, and the latest status per service."""

    def __init__(self, zs, device: str, algorithms: list[str]):
        self.lock = threading.Lock()
        self.first_raw: float | None = None
        self.last_attitude = 0.0
        self.seqs = {a: [] for a in algorithms}
        self.status: dict[str, dict] = {}
        self.subs = [zs.declare_subscriber(keys.raw(device), self._on_raw),
                     zs.declare_subscriber(keys.status(device, "*"), self._on_status)]
        self.subs += [zs.declare_subscriber(keys.attitude(device, a), self._on_attitude(a)) for a in algorithms]

    def _on_raw(self, sample) -> None:
        with self.lock:
            if self.first_raw is None:
                self.first_raw = time.monotonic()

    def _on_attitude(self, algorithm: str):
        def on_sample(sample) -> None:
            seq = codec.decode(sample.payload.to_bytes(), Kind.ATTITUDE)[1]["seq"]
            with self.lock:
                self.seqs[algorithm].append(seq)
                self.last_attitude = time.monotonic()
        return on_sample

    def _on_status(self, sample) -> None:
        report = json.loads(sample.payload.to_string())
        with self.lock:
            self.status[report["service"]] = report

    def fused(self, algorithm: str) -> np.ndarray:
        with self.lock:
            return np.concatenate(self.seqs[algorithm]) if self.seqs[algorithm] else np.zeros(0, np.uint64)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def run(batch: int, args, tmp: Path) -> dict:
    """One replay at --speed max of a recording with `batch` samples per message; its figures."""
    device = f"{args.device}{batch}"
    path = tmp / f"batch{batch}.mcap"
    samples = write_recording(path, device, args.seconds, args.rate, batch)
    log(f"batch {batch}: wrote {samples} samples ({samples // batch} messages) to {path.name}")
    rendezvous = f"tcp/127.0.0.1:{free_port()}"
    zs = session.open_session(argparse.Namespace(zenoh_mode="peer", zenoh_connect="none", zenoh_listen=rendezvous,
                                                 zenoh_multicast=None, zenoh_config=None))
    algorithms = args.algorithm.split(",")
    watch = Watch(zs, device, algorithms)
    procs = Processes(tmp)
    py = sys.executable
    common = ["--device", device, "--status-period", "0.5",
              *session.zenoh_argv("peer", connect=[rendezvous], listen=["tcp/127.0.0.1:0"])]
    try:
        procs.start(f"calibrate{batch}", [py, "-m", "imubus_calibrate", "--calibration-dir", str(tmp), *common])
        procs.start(f"fuse{batch}", [py, "-m", "imubus_fuse", "--algorithm", args.algorithm, *common])
        deadline = time.monotonic() + 60
        while not {"calibrate", "fuse"} <= watch.status.keys():
            if procs.dead() or time.monotonic() > deadline:
                raise RuntimeError(f"calibrate and fuse did not start\n{procs.tails()}")
            time.sleep(0.05)
        procs.start(f"acquire{batch}", [py, "-m", "imubus_acquire", "--source", "replay", "--input", str(path),
                                        "--speed", "max", "--window", str(args.window), *common])
        acquire = procs.children[-1][1]
        acquire.wait(timeout=args.timeout)
        deadline = time.monotonic() + 30  # the last batches still in flight
        while any(len(watch.fused(a)) < samples for a in algorithms) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)  # a last status report
    finally:
        codes = procs.stop()
        watch.close()
        zs.close()
    if any(codes.values()):
        log(f"batch {batch}: unclean exit {codes}\n{procs.tails()}")
    elapsed = watch.last_attitude - (watch.first_raw or watch.last_attitude)
    expected = np.arange(samples)
    lost = max(samples - len(np.intersect1d(watch.fused(a), expected)) for a in algorithms)
    counters = watch.status.get("fuse", {}).get("counters", {})
    dropped = sum(v for k, v in counters.items() if k.startswith("dropped"))
    return {"batch": batch, "samples": samples, "seconds": elapsed, "rate": samples / max(elapsed, 1e-9),
            "ratio": args.seconds / max(elapsed, 1e-9), "lost": lost, "dropped": dropped}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="length of the recording, s")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="its sample rate")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 10], metavar="N", help="samples per message, one run each")
    p.add_argument("--algorithm", default="inertial", metavar="A[,B...]", help="what fuse runs")
    p.add_argument("--window", type=int, default=64, metavar="N", help="the replay's flow-control window")
    p.add_argument("--device", default="benchreplay", help="device name prefix")
    p.add_argument("--timeout", type=float, default=600.0, metavar="SECONDS", help="give up on a replay after this")
    args = p.parse_args(argv)
    if not (args.seconds > 0 and args.rate > 0 and all(b >= 1 for b in args.batch)):
        p.error("--seconds and --rate must be > 0, --batch >= 1")
    results = []
    with tempfile.TemporaryDirectory(prefix="imubus-bench-replay-") as tmp:
        for batch in args.batch:
            results.append(run(batch, args, Path(tmp)))
    print(f"--speed max of {args.seconds:g} s at {args.rate:g} Hz through calibrate and fuse ({args.algorithm})")
    print(f"{'batch':>5}{'samples':>9}{'time s':>9}{'samples/s':>11}{'x real time':>13}{'lost':>6}{'dropped':>9}")
    for r in results:
        print(f"{r['batch']:>5}{r['samples']:>9}{r['seconds']:>9.2f}{r['rate']:>11.0f}{r['ratio']:>13.1f}"
              f"{r['lost']:>6}{r['dropped']:>9}")
    return 1 if any(r["lost"] or r["dropped"] for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
