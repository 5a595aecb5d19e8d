"""The fuse service with several algorithms side by side: every key gets every sample, and one that
raises or is slow holds up none of the others."""

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import free_port, peer_config, stop_service, wait_until
from imubus_contract import codec, frames, keys, messages
from imubus_contract.messages import GAP, Kind
from imubus_fuse import filters
from imubus_fuse.filters.library import LibraryFilter
from imubus_fuse.service import BatchQueue

DEVICE = "multitest"
G = 9.81
SLEEP_S = 0.01  # per sample of the slow test filter


def _facing(acc) -> np.ndarray:
    """The quaternion whose up is acc's direction."""
    acc = np.asarray(acc, dtype=float)
    return frames.quat_from_up(acc / np.linalg.norm(acc))


class Failing(LibraryFilter):
    """Initialises, then raises on every step: a crashing algorithm."""

    name = "test_failing"

    def _initialise(self, acc):
        pass

    def _step(self, dt, use_gyro, use_acc):
        raise RuntimeError("deliberate failure")


class Sleeping(LibraryFilter):
    """Follows the accelerometer, SLEEP_S per sample: an algorithm far slower than its input."""

    name = "test_sleeping"

    def _initialise(self, acc):
        self._row[0:4] = _facing(acc)
        self._row[4:7] = frames.up_from_quat(self._row[0:4])

    def _step(self, dt, use_gyro, use_acc):
        time.sleep(SLEEP_S)
        return (_facing(self._in["acc"][0]) if use_acc else self._row[0:4].copy()), np.zeros(3)


def serve_with_test_filters(argv):
    """Entry point of the service process: the test filters exist only there, not in the test's registry."""
    from imubus_fuse.cli import main

    filters.register(Failing)
    filters.register(Sleeping)
    return main(argv)


def _start(rendezvous, args):
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_fuse_multi as m; "
            "raise SystemExit(m.serve_with_test_filters(sys.argv[1:]))")
    return subprocess.Popen([sys.executable, "-c", code, *rendezvous.service_args(DEVICE), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _batch(start, n):
    b = messages.empty(Kind.CALIBRATED, n)
    k = np.arange(start, start + n)
    angle = 0.002 * k
    b["seq"] = k
    b["t_sensor_ns"] = 1_000_000_000 + k * 5_000_000
    b["t_host_ns"] = time.time_ns()
    b["acc"] = G * np.column_stack([np.zeros(n), np.sin(angle), np.cos(angle)])
    b["gyro"] = np.column_stack([np.full(n, 0.4), np.zeros(n), np.zeros(n)])
    return b


class Collector:
    def __init__(self, session, names):
        self.seqs = {n: [] for n in names}
        self.flags = {n: [] for n in names}
        self.status = []
        self._lock = threading.Lock()
        self.subs = [session.declare_subscriber(keys.attitude(DEVICE, n), self._on(n)) for n in names]
        self.subs.append(session.declare_subscriber(keys.status(DEVICE, "fuse"), self._on_status))

    def _on(self, name):
        def on_sample(sample):
            batch = codec.decode(sample.payload.to_bytes(), expected=Kind.ATTITUDE)[1]
            assert np.all(np.isfinite(batch["rest"]))
            with self._lock:
                self.seqs[name].extend(batch["seq"].tolist())
                self.flags[name].extend(batch["flags"].tolist())
        return on_sample

    def _on_status(self, sample):
        with self._lock:
            self.status.append(json.loads(sample.payload.to_string()))

    def count(self, name):
        with self._lock:
            return len(self.seqs[name])

    def close(self):
        for s in self.subs:
            s.undeclare()


def _others(n):
    others = [a for a in filters.names() if a != "starlino"][:n]
    if len(others) < n:
        pytest.skip(f"needs {n} registered algorithms besides starlino, found {others}")
    return others


def test_three_algorithms_get_every_sample(rendezvous):
    names = ["starlino", *_others(2)]
    col = Collector(rendezvous.session, names)
    pub = rendezvous.session.declare_publisher(keys.calibrated(DEVICE))
    proc = _start(rendezvous, ["--algorithm", ",".join(names), "--param", f"{names[0]}.w_gyro=5"])
    try:
        wait_until(lambda: pub.matching_status.matching or proc.poll() is not None, 30, what="the fuse subscriber")
        assert proc.poll() is None, proc.communicate()[1]
        n_batches, size = 40, 10
        for i in range(n_batches):
            pub.put(codec.encode(Kind.CALIBRATED, _batch(i * size, size)))
        total = n_batches * size
        wait_until(lambda: all(col.count(n) == total for n in names), 30, what="every sample on every key")
        for n in names:
            assert col.seqs[n] == list(range(total)), n
    finally:
        code, _, err = stop_service(proc)
        col.close()
        pub.undeclare()
    assert code == 0, err


def test_a_failing_and_a_slow_algorithm_do_not_stall_the_others(rendezvous):
    names = ["starlino", "test_failing", "test_sleeping"]
    col = Collector(rendezvous.session, names)
    pub = rendezvous.session.declare_publisher(keys.calibrated(DEVICE))
    proc = _start(rendezvous, ["--algorithm", ",".join(names), "--queue-batches", "20", "--max-failures", "4",
                               "--status-period", "0.2"])
    try:
        wait_until(lambda: pub.matching_status.matching or proc.poll() is not None, 30, what="the fuse subscriber")
        assert proc.poll() is None, proc.communicate()[1]
        n_batches, size = 200, 5
        started = time.monotonic()
        for i in range(n_batches):  # 1 kHz of samples in batches of 5: starlino keeps up, the slow one cannot
            pub.put(codec.encode(Kind.CALIBRATED, _batch(i * size, size)))
            time.sleep(0.005)
        total = n_batches * size
        wait_until(lambda: col.count("starlino") == total, 10, what="every sample from starlino")
        took = time.monotonic() - started
        # The slow one needs SLEEP_S per sample: all of them would take far longer than starlino did.
        assert took < total * SLEEP_S / 2, took
        assert col.seqs["starlino"] == list(range(total))
        assert col.count("test_failing") == 0

        def settled():
            last = col.status[-1] if col.status else {}
            c = last.get("counters", {})
            return c.get("samples") == total and last
        report = wait_until(settled, 20, what="a status report with every sample accounted for")
        algos, counters = report["detail"]["algorithms"], report["counters"]
        fail, slow = algos["test_failing"], algos["test_sleeping"]
        assert fail["state"] == "disabled" and fail["failures"] == 4
        assert "deliberate failure" in fail["last_error"]
        # A worker behind takes its queued batches as one, so a failure may cover several batches.
        assert counters["dropped_test_failing_failed"] == fail["failed_samples"] >= 4 * size
        assert counters["dropped_test_failing_failed"] + counters["dropped_test_failing_disabled"] == total
        assert slow["state"] == "running" and slow["dropped_batches"] > 0
        assert counters["dropped_test_sleeping_queue_full"] == slow["dropped_samples"] == slow["dropped_batches"] * size
        assert slow["samples"] + slow["dropped_samples"] == total  # each sample fused or counted as dropped
        assert algos["starlino"]["samples"] == total and algos["starlino"]["dropped_batches"] == 0
    finally:
        code, _, err = stop_service(proc)
        col.close()
        pub.undeclare()
    assert code == 0, err
    assert "test_failing disabled after 4 failures" in err
    # The slow algorithm's output resumes after a drop with the GAP flag.
    assert len(col.seqs["test_sleeping"]) == slow["samples"]
    assert any(f & GAP for f in col.flags["test_sleeping"])


def test_bounded_queue_drops_the_oldest():
    q = BatchQueue(2)
    assert q.put("a") is None and q.put("b") is None
    assert q.put("c") == "a" and len(q) == 2
    assert q.get(0.01) == "b" and q.get(0.01) == "c" and q.get(0.01) is None


def test_up_runs_three_algorithms_side_by_side():
    names = ["starlino", *_others(2)]
    port = free_port()
    device = "upmulti"
    session = zenoh.open(peer_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
    got = {n: 0 for n in names}
    lock = threading.Lock()

    def on(name):
        def cb(sample):
            n = len(codec.decode(sample.payload.to_bytes(), expected=Kind.ATTITUDE)[1])
            with lock:
                got[name] += n
        return cb
    subs = [session.declare_subscriber(keys.attitude(device, n), on(n)) for n in names]
    try:
        proc = subprocess.run([sys.executable, "-m", "imubus", "up", "--algorithm", ",".join(names), "--device",
                               device, "--zenoh-port", str(port), "--duration", "8", "--viz", "none",
                               "--print-period", "1"], capture_output=True, text=True, timeout=90)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "all 3 services stopped cleanly" in proc.stdout
    assert f"imubus up: {names[0]} t=" in proc.stdout  # the progress line follows the first algorithm
    counts = dict(got)
    assert all(c > 200 for c in counts.values()), counts
    assert max(counts.values()) - min(counts.values()) <= 0.02 * max(counts.values()), counts
