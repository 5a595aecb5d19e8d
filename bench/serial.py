"""Serial acquisition figures: decoder throughput, and a real pty run through the serial source.

  python bench/serial.py [--seconds 30] [--rate 1000] [--runs 5]

1. Decoders: each format's decoder (pure Python) fed a pre-encoded stream of simulated samples
   in 4 kB chunks; frames/s is the median of --runs runs.
2. Pty: imubus-vdev writes `frame` at --rate Hz for --seconds s to a pseudo-terminal; this script
   reads it through the real SerialSource (pyserial, decoder, Timeline), as imubus-acquire does.
   Samples the device sent after the port opened are compared with those received (lost must
   be 0), and the jitter of the samples' host times, |Δt_host - period|, after the clock mapping
   is set against the jitter of their raw arrival times (the read that delivered them). The
   first second is left out (the mapping's start).
"""

import argparse
import json
import logging
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would hide pyserial.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from imubus_acquire.formats import make_decoder, make_encoder  # noqa: E402
from imubus_acquire.formats.base import Frame  # noqa: E402
from imubus_acquire.formats.frame import FrameDecoder  # noqa: E402
from imubus_acquire.serial_source import RawAssembler, SerialLink, SerialSource  # noqa: E402
from imubus_acquire.formats.csv_counts import DEFAULT_COLUMNS as CSV_COLUMNS  # noqa: E402
from imubus_acquire.vdev import SimSamples  # noqa: E402

CHUNK = 4096
FORMATS = {  # format: (encoder options, decoder options, samples to encode)
    "acc_gyro": ({}, {}, 50_000),
    "csv": ({"columns": CSV_COLUMNS}, {"columns": CSV_COLUMNS}, 50_000),
    "frame": ({}, {}, 50_000),
    "mavlink": ({}, {}, 10_000),
}
WARMUP_S = 1.0


def log(message: str) -> None:
    """A progress line on stderr."""
    print(f"[bench {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def encoded_stream(fmt: str, n: int) -> bytes:
    """n simulated samples at 1 kHz in the format's bytes."""
    _, counts = SimSamples(1000.0, 0, si=fmt == "mavlink").block(n)
    enc = make_encoder(fmt, **FORMATS[fmt][0])
    return b"".join(enc.encode(Frame(c, k * 1000, k)) for k, c in enumerate(counts))


def decoder_throughput(runs: int) -> dict[str, tuple[float, float, int]]:
    """format -> (median frames/s, median MB/s, frames per run)."""
    out = {}
    for fmt, (_, options, n) in FORMATS.items():
        data = encoded_stream(fmt, n)
        chunks = [data[i:i + CHUNK] for i in range(0, len(data), CHUNK)]
        times, frames = [], 0
        for _ in range(runs):
            dec = make_decoder(fmt, **options)
            t0 = time.perf_counter()
            frames = sum(len(dec.feed(c)) for c in chunks)
            times.append(time.perf_counter() - t0)
        if frames != n:
            log(f"WARNING: {fmt} decoded {frames} of {n} frames")
        t = float(np.median(times))
        out[fmt] = (frames / t, len(data) / t / 1e6, frames)
    return out


class TapDecoder(FrameDecoder):
    """The frame decoder, keeping each frame's device sequence number."""

    def __init__(self):
        super().__init__()
        self.seqs: list[int] = []

    def feed(self, data):
        frames = super().feed(data)
        self.seqs.extend(f.seq for f in frames)
        return frames


def jitter_us(times_ns: np.ndarray, period_ns: float) -> tuple[float, float, float]:
    """p50, p99 and max of |Δt - period|, µs."""
    dev = np.abs(np.diff(times_ns.astype(np.int64)) - period_ns) / 1e3
    return float(np.percentile(dev, 50)), float(np.percentile(dev, 99)), float(dev.max())


def pty_run(seconds: float, rate: float) -> dict:
    """Run the virtual device for `seconds` and read it through a SerialSource; the figures."""
    link = Path(tempfile.mkdtemp(prefix="imubus-bench-")) / "imu"
    vdev = subprocess.Popen([sys.executable, "-m", "imubus_acquire.vdev", "--format", "frame", "--rate", f"{rate:g}",
                             "--link", str(link)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = vdev.stdout.readline().strip()
    if line != f"port: {link}":
        vdev.kill()
        raise SystemExit(f"bench: the virtual device did not start: {line!r} {vdev.stderr.read()[-2000:]}")
    tap = TapDecoder()
    source = SerialSource(SerialLink(str(link), 115200), RawAssembler(tap))
    stop = threading.Event()
    batches, arrivals = [], []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        batch = source.read(stop)
        if batch is not None and len(batch):
            batches.append(batch)
            arrivals.append(np.full(len(batch), time.time_ns(), dtype=np.int64))
    # Stop the device: it lets this reader take what it already sent, then unplugs.
    vdev.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 5.0
    while source.link.state == "connected" and time.monotonic() < deadline:
        batch = source.read(stop)
        if batch is not None and len(batch):
            batches.append(batch)
            arrivals.append(np.full(len(batch), time.time_ns(), dtype=np.int64))
    source.close()
    _, err = vdev.communicate(timeout=10)
    m = re.search(r"stats (\{.*\})", err)
    stats = json.loads(m.group(1)) if m else {}
    records, arrival = np.concatenate(batches), np.concatenate(arrivals)
    seqs = np.unwrap(np.array(tap.seqs), period=2**16).astype(np.int64)
    first = int(seqs[0])  # the samples before it were sent before the port opened (pyserial flushes them)
    sent_after_open = stats.get("sent", 0) - first
    keep = records["t_sensor_ns"] - records["t_sensor_ns"][0] >= WARMUP_S * 1e9
    period = 1e9 / rate
    return {
        "sent": stats.get("sent", 0), "first_seq": first, "sent_after_open": sent_after_open,
        "received": len(records), "lost": sent_after_open - len(records),
        "seq_gaps": int(np.count_nonzero(np.diff(seqs) != 1)), "overflow": stats.get("overflow", 0),
        "timeline_lost": source.assembler.lost, "errors": {k: v for k, v in source.counters().items()
                                                           if k.startswith(("decode_", "timeline_")) and v},
        "host": jitter_us(records["t_host_ns"][keep], period), "arrival": jitter_us(arrival[keep], period),
        "reads": len(batches), "rate_hz": source.assembler.timeline.rate_hz,
        "drift_ppm": source.assembler.timeline.drift_ppm, "clamped": source.assembler.timeline.clamped,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0, help="length of the pty run, s")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate of the pty run, Hz")
    p.add_argument("--runs", type=int, default=5, help="decoder runs per format (the median is reported)")
    args = p.parse_args(argv)
    logging.getLogger("imubus.acquire").setLevel(logging.ERROR)  # the device's unplug at the end is expected

    log(f"decoders: {args.runs} runs per format, {CHUNK}-byte chunks")
    print(f"{'decoder':<10} {'frames/s':>10} {'MB/s':>7} {'frames':>7}")
    for fmt, (fps, mbps, n) in decoder_throughput(args.runs).items():
        print(f"{fmt:<10} {fps:>10.0f} {mbps:>7.2f} {n:>7d}")

    log(f"pty: frame at {args.rate:g} Hz for {args.seconds:g} s through the serial source")
    r = pty_run(args.seconds, args.rate)
    print()
    print(f"pty run: frame at {args.rate:g} Hz for {args.seconds:g} s, {r['reads']} reads "
          f"({r['received'] / max(r['reads'], 1):.1f} samples per read)")
    print(f"sent {r['sent']} (of which {r['first_seq']} before the port opened), sent after open "
          f"{r['sent_after_open']}, received {r['received']}, lost {r['lost']}, device overflow {r['overflow']}")
    print(f"timeline: rate {r['rate_hz']:.3f} Hz, drift {r['drift_ppm']:.1f} ppm, lost by seq {r['timeline_lost']}, "
          f"mapped after arrival (clamped) {r['clamped']}, errors {r['errors'] or 'none'}")
    print(f"{'jitter |dt - {0:g} ms|'.format(1e3 / args.rate):<26} {'p50 us':>8} {'p99 us':>8} {'max us':>9}")
    for name, key in (("host time after mapping", "host"), ("raw arrival time", "arrival")):
        p50, p99, peak = r[key]
        print(f"{name:<26} {p50:>8.1f} {p99:>8.1f} {peak:>9.1f}")
    if r["lost"] != 0 or r["seq_gaps"] != 0:
        print(f"\n*** LOST SAMPLES: {r['lost']} lost, {r['seq_gaps']} sequence gaps ***", flush=True)
        return 1
    print("\nno sample lost")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
