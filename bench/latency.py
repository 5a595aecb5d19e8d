"""End-to-end latency of the imubus pipeline against bare Zenoh hops, measured in one run.

  python bench/latency.py [--rate 200] [--seconds 10] [--rounds 3] [--batch 1] [--secure]

Chain "pipeline": acquire (simulator) -> calibrate -> fuse (--algorithm, the default one unless told),
each a real process, and this script subscribed to its attitude key. Chain "bare": bench/zenoh_hop.py as
a source and two pass-through relays, and this script subscribed to the last relay's key. Both chains
make three Zenoh hops, run one after the other on loopback as peers with multicast off, meeting at a
rendezvous this script's own session listens on. Latency of a sample = time.time_ns() on arrival here -
its t_host_ns. The first --warmup seconds of data are discarded. CPU per sample is the chain's
processes' user + system time over the measurement window (from /proc), per sample. With --rounds N the
chains take turns N times, in reverse order every other round, and each one's figures are pooled over
its rounds; the lowest and highest ratio of a round are printed beside the pooled one. --together runs the
chains of a round at the same time instead: each slows the other a little, and a stall of the host lands
on both, so their tails compare (apart, the p99 ratio moves most from round to round). With --hops this
script also subscribes to the keys the first two hops publish on and prints what each hop adds: in the
median, at p99 and on average in the slowest 1 % of samples (late at every hop at once: the host stalled).

With --secure, both chains run once more as clients of a secured router (TLS, user/password
authentication, access control: `imubus secure init`), held by this script's session, with the
pipeline role: the cost of the secured deployment, beside the plain one.
"""

import argparse
import contextlib
import functools
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from imubus_contract import codec, keys, messages, secure, session

sys.path.insert(0, str(Path(__file__).resolve().parent))
import zenoh_hop  # noqa: E402  (the bench's own helper script, next to this file)

HOP_SCRIPT = Path(zenoh_hop.__file__).resolve()
STOP_TIMEOUT_S = 10.0  # after SIGINT, a child gets this long before it is aborted


def log(message: str) -> None:
    """A progress line on stderr."""
    print(f"[bench {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Collector:
    """Zenoh callback storing (arrival ns, seq, latency ns) of every sample it decodes."""

    def __init__(self, decode):
        self._decode = decode  # payload bytes -> records with "seq" and "t_host_ns"
        self._lock = threading.Lock()
        self._chunks: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.errors = 0
        self.first = threading.Event()

    def __call__(self, sample) -> None:
        now = time.time_ns()  # before decoding, so decoding is not counted as transport
        try:
            records = self._decode(sample.payload.to_bytes())
        except ValueError:  # codec.CodecError is a ValueError
            self.errors += 1
            return
        with self._lock:
            self._chunks.append((now, records["seq"].astype(np.int64), now - records["t_host_ns"]))
        self.first.set()

    def first_arrival_ns(self) -> int:
        with self._lock:
            return self._chunks[0][0]

    def window(self, start_ns: int, end_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(seq, latency ns) of the samples that arrived in [start_ns, end_ns)."""
        with self._lock:
            chosen = [(s, lat) for t, s, lat in self._chunks if start_ns <= t < end_ns]
        if not chosen:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate([s for s, _ in chosen]), np.concatenate([lat for _, lat in chosen])


@dataclass
class Result:
    name: str
    samples: int = 0
    lost: int = 0
    p50_ms: float = float("nan")
    p99_ms: float = float("nan")
    max_ms: float = float("nan")
    cpu_us: float = float("nan")  # CPU of the chain's processes per sample, µs
    stages: dict = field(default_factory=dict)  # process name -> (µs per sample, share of one core)
    per_round: list = field(default_factory=list)  # (p50 ms, p99 ms, cpu µs per sample) of each round
    hops: tuple = ()  # with --hops: (p50, p99, mean in the slowest 1 %) of each hop's latency, ms
    error: str | None = None

    @classmethod
    def of(cls, name: str, rounds: list) -> "Result":
        """The figures of a chain's rounds pooled: each round a (seq, latency ns, CPU s per process, seconds,
        each hop's latency ns or None) window, or why it failed."""
        failed = [r for r in rounds if isinstance(r, str)]
        if failed:
            return cls(name, error=failed[0])
        ms = np.concatenate([lat for _, lat, *_ in rounds]) / 1e6
        if ms.size == 0:
            return cls(name, error="no samples in the measurement window")
        p50, p99 = np.percentile(ms, [50, 99])
        lost = sum(int(seq.max() - seq.min() + 1 - np.unique(seq).size) for seq, *_ in rounds if seq.size)
        cpu_s = {proc: sum(r[2][proc] for r in rounds) for proc in rounds[0][2]}
        seconds = sum(r[3] for r in rounds)
        stages = {proc: (c / ms.size * 1e6, c / seconds) for proc, c in cpu_s.items()}
        per_round = [(*np.percentile(lat / 1e6, [50, 99]).tolist(), sum(cpu.values()) / lat.size * 1e6)
                     for _, lat, cpu, *_ in rounds if lat.size]
        return cls(name, int(ms.size), lost, float(p50), float(p99), float(ms.max()),
                   sum(cpu_s.values()) / ms.size * 1e6, stages, per_round, hop_figures(rounds))


def hop_figures(rounds: list) -> tuple:
    """(p50, p99, mean in the slowest 1 % end to end) of each hop's latency over the rounds, ms; () without."""
    if any(r[4] is None for r in rounds):
        return ()
    ms = np.concatenate([r[4] for r in rounds]) / 1e6  # (samples, hops)
    if not ms.size:
        return ()
    slowest = ms.sum(axis=1) > np.percentile(ms.sum(axis=1), 99)
    return (*np.percentile(ms, [50, 99], axis=0), ms[slowest].mean(axis=0) if slowest.any() else ms.max(axis=0))


def hop_latency(collectors: list, start_ns: int, end_ns: int) -> np.ndarray:
    """(samples, hops) latency each hop added, ns, for the samples that reached the last collector in
    [start_ns, end_ns) and every collector before it (one per hop's key, in order)."""
    streams = [c.window(0, end_ns) for c in collectors[:-1]] + [collectors[-1].window(start_ns, end_ns)]
    # Within a round seq is unique (each round's source starts it again): it matches a sample across keys.
    common = functools.reduce(np.intersect1d, (s for s, _ in streams))
    cumulative = [lat[np.intersect1d(common, s, assume_unique=True, return_indices=True)[2]] for s, lat in streams]
    return np.diff(np.column_stack(cumulative), axis=1, prepend=0)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time a process has used so far, s (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


@dataclass
class Processes:
    """Child processes with their logs; stop() always leaves none behind."""

    log_dir: Path
    children: list[tuple[str, subprocess.Popen, Path]] = field(default_factory=list)

    def start(self, name: str, argv: list[str]) -> None:
        path = self.log_dir / f"{name}.log"
        env = {k: v for k, v in os.environ.items() if not k.startswith("IMUBUS_")}  # flags say it all
        env["PYTHONUNBUFFERED"] = "1"
        env["PYTHONFAULTHANDLER"] = "1"  # SIGABRT on a stuck child dumps its threads into its log
        with open(path, "wb") as out:
            # In the log folder, so whatever a service saves (calibrate's calibrations) goes with it.
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    env=env, cwd=self.log_dir, start_new_session=True)
        self.children.append((name, proc, path))

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time each child has used so far, s."""
        return {name: cpu_seconds(p.pid) for name, p, _ in self.children}

    def dead(self) -> list[str]:
        """Names and exit codes of children that have exited."""
        return [f"{name} (exit {p.returncode})" for name, p, _ in self.children if p.poll() is not None]

    def stop(self) -> dict[str, int]:
        """SIGINT every child, wait, then SIGABRT and SIGKILL whatever still runs; the exit codes."""
        for _, p, _ in self.children:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        codes = {}
        for name, p, _ in self.children:
            try:
                codes[name] = p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log(f"{name} did not stop within {STOP_TIMEOUT_S:.0f} s after SIGINT: aborted")
                p.send_signal(signal.SIGABRT)
                try:
                    codes[name] = p.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes[name] = p.wait()
        return codes

    def tails(self, lines: int = 15) -> str:
        """The last lines of every child's log."""
        parts = []
        for name, _, path in self.children:
            text = path.read_text(errors="replace").splitlines()[-lines:]
            parts.append(f"--- {name} ({path.name}) ---\n" + "\n".join(text))
        return "\n".join(parts)


def pipeline_commands(algorithm: str):
    """The builder of the imubus pipeline chain fusing with `algorithm` (a name, a list, or 'all')."""
    from imubus_fuse.cli import algorithm_names

    names = algorithm_names(algorithm)  # 'all': every algorithm a live fuse runs

    def build(args, zenoh_flags: list[str]) -> tuple[list[tuple[str, object]], list[tuple[str, list[str]]]]:
        """([(key, payload decoder)] of each hop, the last the one measured; [(name, argv)]) of the pipeline."""
        py, common = sys.executable, ["--device", args.device, *zenoh_flags]
        cmds = [
            ("acquire", [py, "-m", "imubus_acquire", "--source", "sim", "--rate", str(args.rate),
                         "--batch", str(args.batch), *common]),
            ("calibrate", [py, "-m", "imubus_calibrate", "--profile", "acc_gyro", *common]),
            ("fuse", [py, "-m", "imubus_fuse", "--algorithm", algorithm, *common]),
        ]

        def decoder(kind: messages.Kind):
            return lambda payload: codec.decode(payload, kind)[1]

        # The last algorithm's key: the one a sample reaches last when several run side by side.
        return [(keys.raw(args.device), decoder(messages.Kind.RAW)),
                (keys.calibrated(args.device), decoder(messages.Kind.CALIBRATED)),
                (keys.attitude(args.device, names[-1]), decoder(messages.Kind.ATTITUDE))], cmds

    build.algorithms = len(names)
    return build


def bare_commands(args, zenoh_flags: list[str]) -> tuple[list[tuple[str, object]], list[tuple[str, list[str]]]]:
    """([(key, payload decoder)] of each hop, the last the one measured; [(name, argv)]) of the bare chain."""
    hop = [sys.executable, str(HOP_SCRIPT)]
    # Keys the pipeline role may publish on, so the chain also runs through a secured router.
    key = [keys.raw(args.device), keys.calibrated(args.device), keys.attitude(args.device, "bare")]
    cmds = [
        ("source", [*hop, "source", "--key", key[0], "--rate", str(args.rate), "--batch", str(args.batch),
                    *zenoh_flags]),
        ("relay1", [*hop, "relay", "--sub", key[0], "--pub", key[1], *zenoh_flags]),
        ("relay2", [*hop, "relay", "--sub", key[1], "--pub", key[2], *zenoh_flags]),
    ]
    return [(k, zenoh_hop.decode) for k in key], cmds


def open_bus(secure_dir: Path | None):
    """This script's session the chain meets at, and the flags that join a process to it."""
    port = free_port()
    if secure_dir is None:
        rendezvous = f"tcp/127.0.0.1:{port}"
        zs = session.open_session(argparse.Namespace(zenoh_mode="peer", zenoh_connect="none",
                                                     zenoh_listen=rendezvous, zenoh_multicast=None,
                                                     zenoh_config=None))
        return zs, rendezvous, session.zenoh_argv("peer", connect=[rendezvous], listen=["tcp/127.0.0.1:0"])
    import json

    import zenoh

    config = zenoh.Config.from_file(str(secure_dir / "router.json5"))
    config.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    return zenoh.open(config), f"tls/127.0.0.1:{port} (secure router)", [
        "--zenoh-config", str(secure_dir / "pipeline.json5"), "--zenoh-mode", "client",
        "--zenoh-connect", f"tls/localhost:{port}"]


def measure(group: list, args, secure_dir: Path | None = None) -> list:
    """Run the chains of group, [(name, build)], at once (one, unless --together), each against a fresh
    rendezvous session of this script; each one's window (see Result.of) or why it failed."""
    with contextlib.ExitStack() as stack:
        running = []
        for name, build in group:
            zs, rendezvous, flags = open_bus(secure_dir)
            stack.callback(zs.close)
            streams, cmds = build(args, flags)
            if not args.hops:
                streams = streams[-1:]
            collectors = [Collector(decode) for _, decode in streams]
            for (key, _), c in zip(streams, collectors):
                stack.callback(zs.declare_subscriber(key, c).undeclare)
            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix=f"imubus-bench-{name}-"))
            log(f"{name}: starting {', '.join(n for n, _ in cmds)} (rendezvous {rendezvous}, key {streams[-1][0]})")
            running.append((name, cmds, collectors, Processes(Path(tmp))))
        windows = run_chains(running, args)
    return [window if isinstance(window, str) else round_figures(name, collectors, window, args)
            for (name, _, collectors, _), window in zip(running, windows)]


def round_figures(name: str, collectors: list, window: tuple, args) -> tuple:
    """A chain's figures over its window: (seq, latency ns, CPU s per process, seconds, each hop's latency ns
    or None)."""
    collector = collectors[-1]
    if collector.errors:
        log(f"{name}: {collector.errors} payloads failed to decode")
    start_ns, end_ns, cpu_s = window
    seq, lat_ns = collector.window(start_ns, end_ns)
    log(f"{name}: {len(seq)} samples measured")
    hops = hop_latency(collectors, start_ns, end_ns) if args.hops else None
    return seq, lat_ns, cpu_s, (end_ns - start_ns) / 1e9, hops


def measure_rounds(chains: list, args, secure_dir: Path | None = None, suffix: str = "") -> list[Result]:
    """Each chain --rounds times, the chains taking turns, in reverse order every other round (a machine whose
    speed drifts over the run then slows them alike), or all at once with --together; their pooled results."""
    chains = [(name + suffix, build) for name, build in chains]
    rounds: dict[str, list] = {name: [] for name, _ in chains}
    for k in range(args.rounds):
        if args.rounds > 1:
            log(f"round {k + 1} of {args.rounds}")
        order = chains if k % 2 == 0 else chains[::-1]
        for group in ([order] if args.together else [[chain] for chain in order]):
            for (name, _), window in zip(group, measure(group, args, secure_dir)):
                rounds[name].append(window)
    return [Result.of(name, windows) for name, windows in rounds.items()]


def run_chains(running: list, args) -> list:
    """Start the chains, [(name, cmds, collectors, Processes)], wait for data from each, let them run, stop
    them; each one's window (ns) and its CPU (s), or why it failed (every chain's, run together)."""
    names = ", ".join(name for name, *_ in running)
    try:
        for _, cmds, _, procs in running:
            for proc_name, argv in cmds:
                procs.start(proc_name, argv)
        deadline = time.monotonic() + args.startup_timeout
        for name, _, collectors, procs in running:
            while not collectors[-1].first.wait(0.1):
                if procs.dead() or time.monotonic() > deadline:
                    why = f"exited: {', '.join(procs.dead())}" if procs.dead() else \
                        f"no data within {args.startup_timeout:g} s"
                    log(f"{name}: {why}\n{procs.tails()}")
                    return failed(running, name, why)
        start_ns = max(collectors[-1].first_arrival_ns() for _, _, collectors, _ in running) + int(args.warmup * 1e9)
        end_ns = start_ns + int(args.seconds * 1e9)
        log(f"{names}: data flowing; discarding {args.warmup:g} s, then measuring {args.seconds:g} s")
        cpu_start = None
        while time.time_ns() < end_ns:
            for name, _, _, procs in running:
                if procs.dead():
                    why = f"exited while measuring: {', '.join(procs.dead())}"
                    log(f"{name}: {why}\n{procs.tails()}")
                    return failed(running, name, why)
            if cpu_start is None and time.time_ns() >= start_ns:
                cpu_start = [procs.cpu_seconds() for *_, procs in running]
            time.sleep(0.05)
        cpu_end = [procs.cpu_seconds() for *_, procs in running]
        return [(start_ns, end_ns, {n: after[n] - before.get(n, 0.0) for n in after})
                for before, after in zip(cpu_start or [{}] * len(running), cpu_end)]
    finally:
        for name, _, _, procs in running:
            unclean = {n: c for n, c in procs.stop().items() if c != 0}
            if unclean:
                log(f"{name}: unclean exit {unclean}\n{procs.tails()}")


def failed(running: list, name: str, why: str) -> list[str]:
    """Why each chain of running failed when chain `name` did for `why` (the others ran with it)."""
    return [why if other == name else f"{name} failed: {why}" for other, *_ in running]


def table(results: list[Result], args) -> str:
    """The results as a small text table, with the pipeline/bare ratios when both ran."""
    expected = round(args.rate * args.seconds * args.rounds)
    rounds = f" in each of {args.rounds} rounds" if args.rounds > 1 else ""
    lines = [f"rate {args.rate:g} Hz, batch {args.batch}, {args.seconds:g} s measured after {args.warmup:g} s "
             f"warm-up{rounds} (about {expected} samples expected), 3 Zenoh hops each"
             + (", the chains run together" if args.together else ""),
             f"{'chain':<14}{'samples':>9}{'lost':>6}{'p50 ms':>10}{'p99 ms':>10}{'max ms':>10}{'cpu us':>10}"]
    for r in results:
        if r.error:
            lines.append(f"{r.name:<14}  failed: {r.error}")
        else:
            lines.append(f"{r.name:<14}{r.samples:>9}{r.lost:>6}{r.p50_ms:>10.3f}{r.p99_ms:>10.3f}{r.max_ms:>10.3f}"
                         f"{r.cpu_us:>10.1f}")
    by_name = {r.name: r for r in results if not r.error}
    for a, b, what in (("pipeline", "bare", "pipeline / bare"), ("pipeline-tls", "bare-tls", "pipeline / bare, TLS"),
                       ("pipeline-tls", "pipeline", "TLS / plain, pipeline"),
                       ("bare-tls", "bare", "TLS / plain, bare")):
        if {a, b} <= by_name.keys():
            x, y = by_name[a], by_name[b]
            lines.append(f"{'ratio':<14}{'':>9}{'':>6}{x.p50_ms / y.p50_ms:>9.2f}x{x.p99_ms / y.p99_ms:>9.2f}x"
                         f"{'':>10}{x.cpu_us / y.cpu_us:>9.2f}x  ({what})")
            if len(x.per_round) > 1 and len(x.per_round) == len(y.per_round):
                lines.append(per_round_spread(x.per_round, y.per_round))
    lines.append("cpu us: CPU of the chain's three processes per sample (user + system)")
    if args.rounds > 1:
        lines.append("per round: the lowest and highest ratio of the chains' figures in the same round")
    if any(r.hops for r in results):
        lines += ["", f"{'hops, ms':<14}{'p50 of each hop':<20}{'p99 of each hop':<20}{'slowest 1 %: each hop'}"]
        for r in (r for r in results if r.hops):
            columns = (" ".join(f"{v:.3f}" for v in figures) for figures in r.hops)
            lines.append((f"{r.name:<14}" + "".join(f"{c:<20}" for c in columns)).rstrip())
        lines.append("hops: the latency each hop adds, from the source's stamp to this script (as it receives each "
                     "key: a sample it gets before the one it came from makes a hop below 0); slowest 1 %: the mean of "
                     "the samples slowest end to end")
    lines.append("")
    lines.append(f"{'chain':<14}{'stage':<12}{'us/sample':>11}{'% of a core':>13}{'core-bound Hz':>15}")
    for r in results:
        for stage, (us, share) in ([] if r.error else r.stages.items()):
            lines.append(f"{r.name:<14}{stage:<12}{us:>11.1f}{100 * share:>12.1f}%{1e6 / us:>15.0f}")
    lines.append(f"core-bound Hz: the highest rate a stage sustains without loss at batch {args.batch}, from its CPU "
                 "per sample: the rate at which it would use a whole core")
    one, many = by_name.get("pipeline"), next((r for r in results if r.name.startswith("pipeline[") and not r.error),
                                                 None)
    if one and many and getattr(args, "side_by_side", 0) > 1:
        extra = (many.stages["fuse"][0] - one.stages["fuse"][0]) / (args.side_by_side - 1)
        lines.append(f"cost per extra algorithm side by side: {extra:.1f} us/sample in fuse "
                     f"({many.name}: {args.side_by_side} algorithms)")
    return "\n".join(lines)


def per_round_spread(a: list, b: list) -> str:
    """The table line of the lowest and highest ratio of a's figures to b's, round by round (Result.per_round):
    how far the pooled ratio can be trusted on this machine."""
    r = np.array(a) / np.array(b)
    lo, hi = r.min(axis=0), r.max(axis=0)
    spread = (f"{what} {x:.2f}-{y:.2f}x" for what, x, y in zip(("p50", "p99", "cpu"), lo, hi))
    return f"{'  per round':<29}" + "  ".join(spread)


def _default_algorithm() -> str:
    from imubus_fuse.cli import DEFAULT_ALGORITHM

    return DEFAULT_ALGORITHM


def make_parser() -> argparse.ArgumentParser:
    """The benchmark's command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--rate", type=float, default=200.0, metavar="HZ", help="sample rate of both sources")
    p.add_argument("--seconds", type=float, default=10.0, help="measurement time per chain and round, after the "
                                                                   "warm-up")
    p.add_argument("--rounds", type=int, default=3, metavar="N",
                   help="measure the chains N times, taking turns, and pool the figures: on a machine whose speed "
                        "drifts (a shared host), the ratios move less; the table shows how far they moved")
    p.add_argument("--batch", type=int, default=1, metavar="N", help="samples per published payload")
    p.add_argument("--warmup", type=float, default=1.0, metavar="SECONDS",
                   help="data discarded after the first sample arrives")
    p.add_argument("--startup-timeout", type=float, default=30.0, metavar="SECONDS",
                   help="give up on a chain if no data arrives within this time")
    p.add_argument("--device", default="bench", help="device name of the pipeline run")
    p.add_argument("--only", choices=["pipeline", "bare"], help="run one chain only; both when not given")
    p.add_argument("--algorithm", default=_default_algorithm(), metavar="NAME[,NAME...]",
                   help="the fusion algorithm of the pipeline chain; several names: one pipeline chain each; "
                        "'all': the default one, then every algorithm side by side (--side-by-side all)")
    p.add_argument("--side-by-side", metavar="NAMES",
                   help="also run a pipeline fusing these algorithms side by side ('all' or a comma list) and "
                        "print the cost per extra algorithm against the first --algorithm")
    p.add_argument("--secure", action="store_true",
                   help="also run the chains over a secured router (TLS, credentials, access control)")
    p.add_argument("--together", action="store_true",
                   help="run the chains at the same time, not one after the other: each then slows the other, "
                        "but the host's stalls hit both alike, so their tails compare")
    p.add_argument("--hops", action="store_true",
                   help="also print what each hop adds to the latency (this script then subscribes to every hop's "
                        "key, which costs each publisher a little)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the chains one after the other, print the table; 1 if a chain failed."""
    parser = make_parser()
    args = parser.parse_args(argv)
    if not (args.rate > 0 and args.seconds > 0 and args.batch >= 1 and args.warmup >= 0 and args.rounds >= 1):
        parser.error("--rate and --seconds must be > 0, --batch and --rounds >= 1, --warmup >= 0")
    try:
        keys.check_name(args.device, "device")
    except ValueError as e:
        parser.error(str(e))
    # SIGTERM unwinds like Ctrl-C, so the children are stopped on the way out.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    if args.algorithm == "all":  # every algorithm side by side, against the default one alone
        args.algorithm, args.side_by_side = _default_algorithm(), "all"
    algorithms = args.algorithm.split(",")
    chains = [("pipeline" if i == 0 else f"pipeline-{a}", pipeline_commands(a)) for i, a in enumerate(algorithms)]
    if args.side_by_side:
        build = pipeline_commands(args.side_by_side)
        args.side_by_side = build.algorithms
        chains.append((f"pipeline[{args.side_by_side}]", build))
    chains.append(("bare", bare_commands))

    def wanted(some):
        return [(name, build) for name, build in some if args.only is None or name.startswith(args.only)]

    results = measure_rounds(wanted(chains), args)
    if args.secure:
        with tempfile.TemporaryDirectory(prefix="imubus-bench-secure-") as tmp:
            secure.init(Path(tmp) / "dep")
            results += measure_rounds(wanted(chains[:1] + chains[-1:]), args, Path(tmp) / "dep", "-tls")
    print(table(results, args))
    return 1 if any(r.error for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
