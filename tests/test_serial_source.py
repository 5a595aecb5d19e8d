"""The serial source: real pyserial on ptys from the virtual device, onto the bus over real Zenoh sessions.

In-process tests drive SerialLink and RawAssembler directly; the rest run imubus-vdev and
imubus-acquire as processes, all started together (one rig per case) to keep the suite short.
"""

import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
import tty

import numpy as np
import pytest

from conftest import Rendezvous, stop_service, wait_until
from imubus_acquire.formats import make_decoder, make_encoder
from imubus_acquire.formats.base import Frame
from imubus_acquire.serial_source import MAX_CHUNK, RawAssembler, SerialLink, SerialSource
from imubus_acquire.sim import Simulator
from imubus_contract import codec, keys, messages
from imubus_contract.messages import GAP, GYRO_Z_ABSENT, Kind

RATE = 200.0
SEED = 5


# -- in process ------------------------------------------------------------------------------------
def _frames(n, channels=5, start=0):
    raw, _ = Simulator(RATE, SEED).next_batch(start + n, 0)
    return [Frame(tuple(int(c) for c in raw["counts"][i, :channels]), i * 5000, i) for i in range(start, start + n)]


def test_assembler_numbers_samples_flags_gaps_and_the_missing_z_gyro():
    enc = make_encoder("frame")
    frames = _frames(40)
    stream = b"".join(enc.encode(f) for k, f in enumerate(frames) if k != 20)  # sample 20 lost
    asm = RawAssembler(make_decoder("frame"))
    out = np.concatenate([asm.push(stream[i:i + 7], 1_000_000_000 + i * 10_000) for i in range(0, len(stream), 7)])
    assert len(out) == 39
    assert list(out["seq"]) == list(range(39))  # +1 per published sample
    assert np.all(np.diff(out["t_sensor_ns"]) > 0)
    gaps = np.flatnonzero(out["flags"] & GAP)
    assert list(gaps) == [20] and asm.counters()["timeline_seq_gap"] == 1 and asm.lost == 1
    assert np.all(out["flags"] & GYRO_Z_ABSENT)
    np.testing.assert_array_equal(out["counts"][:, :5], [f.counts for k, f in enumerate(frames) if k != 20])
    assert np.all(out["counts"][:, 5] == 0)


@pytest.mark.parametrize("fmt, options, absent", [
    ("csv", {"columns": "ax,ay,az,gx,gy,gz,t_us"}, False),
    ("csv", {"columns": "ax,ay,az,gx,gy,t_us"}, True),
    ("acc_gyro", {}, True),
    ("mavlink", {}, False),
])
def test_gyro_z_absent_follows_the_format(fmt, options, absent):
    channels = 5 if fmt == "acc_gyro" else 6
    enc = make_encoder(fmt, **options)
    stream = b"".join(enc.encode(f) for f in _frames(10, channels))
    out = RawAssembler(make_decoder(fmt, **options)).push(stream, time.time_ns())
    assert len(out) == 10
    assert bool(out["flags"][0] & GYRO_Z_ABSENT) == absent and len(set(out["flags"] & GYRO_Z_ABSENT)) == 1


def test_assembler_survives_any_bytes_and_counts_them():
    rng = random.Random(1)
    enc = make_encoder("acc_gyro")
    frames = _frames(300)
    parts = []
    for f in frames:
        parts.append(enc.encode(f))
        if rng.random() < 0.2:
            parts.append(rng.randbytes(rng.randint(1, 40)))
    stream = b"".join(parts)
    asm = RawAssembler(make_decoder("auto"))
    batches = []
    pos = 0
    while pos < len(stream):
        n = rng.randint(1, 300)
        batches.append(asm.push(stream[pos:pos + n], 10**18 + pos * 1000))
        pos += n
    out = np.concatenate(batches)
    counters = asm.counters()
    assert asm.format_name == "acc_gyro"
    assert 200 < len(out) <= 300
    assert sum(v for k, v in counters.items() if k.startswith("decode_")) > 0
    assert np.all(np.diff(out["t_sensor_ns"]) > 0) and np.all(out["counts"][:, :5] <= 1023)


def test_assembler_places_a_read_of_samples_without_time_back_from_its_arrival():
    """acc_gyro lines without micros(): a backlog in one read spreads back, a burst's excess is dropped."""
    enc = make_encoder("acc_gyro")
    lines = [enc.encode(Frame(f.counts)) for f in _frames(3000)]
    asm = RawAssembler(make_decoder("acc_gyro"), nominal_rate_hz=RATE)
    t0 = 10**18
    live = [asm.push(line, t0 + k * 5_000_000) for k, line in enumerate(lines[:400])]
    stalled = t0 + 399 * 5_000_000 + 1_000_000_000  # 1 s without a byte, then the 200 it held in one read
    backlog = asm.push(b"".join(lines[400:600]), stalled)
    assert len(backlog) == 200 and not np.any(backlog["flags"] & GAP)
    assert np.all(np.diff(backlog["t_host_ns"]) == 5_000_000) and backlog["t_host_ns"][-1] == stalled
    burst = asm.push(b"".join(lines[600:3000]), stalled + 1_000_000_000)  # 2400 where 1 s holds 200
    assert len(burst) == 200 and burst["flags"][0] & GAP and not np.any(burst["flags"][1:] & GAP)
    assert burst["t_host_ns"][-1] == stalled + 1_000_000_000
    counters = asm.counters()
    assert counters["timeline_burst"] == 1 and counters["timeline_burst_dropped"] == 2200
    out = np.concatenate(live + [backlog, burst])
    assert np.all(np.diff(out["t_sensor_ns"]) > 0) and np.all(np.diff(out["t_host_ns"]) > 0)
    np.testing.assert_array_equal(burst["counts"][:, :5], [f.counts for f in _frames(3000)[2800:]])  # the newest


def _pty_at(link):
    master, slave = os.openpty()
    tty.setraw(slave)
    tmp = f"{link}.new"
    os.symlink(os.ttyname(slave), tmp)
    os.replace(tmp, link)
    return master, slave


def test_link_waits_for_the_port_reconnects_after_an_unplug_and_stops_promptly(tmp_path):
    link = str(tmp_path / "tty")
    stop = threading.Event()
    sl = SerialLink(link, 115200, backoff_s=(0.02, 0.1))
    assert sl.read(stop) is None and sl.state == "waiting" and "No such file" in sl.last_error
    master, slave = _pty_at(link)
    wait_until(lambda: sl.read(stop) is not None, 2, what="the port to open")
    assert sl.state == "connected" and sl.connections == 1
    os.write(master, b"abc")
    assert wait_until(lambda: sl.read(stop), 2, what="bytes") == b"abc"
    os.close(slave)
    os.close(master)  # unplug
    os.unlink(link)
    wait_until(lambda: sl.read(stop) is None and sl.state == "disconnected", 2, what="the unplug")
    assert sl.outages == 1 and sl.outage_s >= 0
    master, slave = _pty_at(link)
    wait_until(lambda: sl.read(stop) is not None, 2, what="the reconnect")
    assert sl.connections == 2 and sl.state == "connected" and sl.last_outage_s > 0
    sl.close()
    os.close(slave)
    os.close(master)
    # Stopping during a long back-off returns at once.
    slow = SerialLink(str(tmp_path / "none"), 115200, backoff_s=(5.0, 5.0))
    slow.read(stop)
    stop.set()
    t0 = time.monotonic()
    assert slow.read(stop) is None and time.monotonic() - t0 < 0.5


class _Pieces:
    """A port holding a backlog that it hands over a piece at a time, as a tty does (4 KB)."""

    def __init__(self, data: bytes, piece: int, vanish: bool = False):
        self.data, self.piece, self.vanish = data, piece, vanish

    @property
    def in_waiting(self) -> int:
        if self.vanish and not self.data:
            raise OSError(5, "Input/output error")  # as a pty's slave once its master has closed
        return min(len(self.data), self.piece)

    def close(self) -> None:
        pass

    def read(self, n: int) -> bytes:
        out, self.data = self.data[:n], self.data[n:]
        return out


def test_link_takes_all_that_is_waiting_in_one_read_up_to_max_chunk():
    backlog = bytes(range(256)) * 400  # 100 KB
    sl = SerialLink("/dev/null", 115200)
    sl._serial = _Pieces(backlog, 4095)
    stop = threading.Event()
    assert sl.read(stop) == backlog[:MAX_CHUNK] and sl.read(stop) == backlog[MAX_CHUNK:]


def test_the_bytes_read_just_before_the_device_vanishes_are_kept():
    # A device that sends its last bytes and unplugs at once: they were read before the port failed.
    sl = SerialLink("/dev/null", 115200)
    sl._serial = _Pieces(b"last samples", 4, vanish=True)
    stop = threading.Event()
    assert sl.read(stop) == b"last samples" and sl.state == "disconnected" and sl.outages == 1


def test_source_reads_a_pyserial_url(tmp_path):
    # socket:// stands for every URL pyserial knows: the port is not a device path at all.
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    enc = make_encoder("frame")
    frames = [enc.encode(f) for f in _frames(200)]
    done = threading.Event()

    def serve():
        # A device streams on: what it sent before the port finished opening is flushed, as on a tty.
        conn, _ = server.accept()
        for f in frames:
            if done.wait(0.005):
                break
            conn.sendall(f)
        conn.close()

    threading.Thread(target=serve, daemon=True).start()
    src = SerialSource.open(f"socket://127.0.0.1:{server.getsockname()[1]}", 115200, "auto")
    stop = threading.Event()
    got = []
    deadline = time.monotonic() + 3
    while sum(map(len, got)) < 50 and time.monotonic() < deadline:
        batch = src.read(stop)
        if batch is not None:
            got.append(batch)
    done.set()
    src.close()
    server.close()
    records = np.concatenate(got)
    assert len(records) >= 50 and src.detail()["format"] == "frame"
    assert np.all(np.diff(records["t_sensor_ns"]) == 5_000_000)


# -- processes ---------------------------------------------------------------------------------------
class Rig:
    """A virtual device and an acquire service reading it, with what reached the bus."""

    def __init__(self, rv: Rendezvous, tmp, name, vdev_args, acquire_args):
        self.rv, self.name, self.device = rv, name, f"ser-{name}"
        self.link = str(tmp / name)
        self.vdev_args = ["--link", self.link, "--rate", f"{RATE:g}", "--seed", str(SEED), *vdev_args]
        self.acquire_args = acquire_args
        self.lock = threading.Lock()
        self.batches, self.arrivals, self.statuses = [], [], []
        self.subs = [rv.session.declare_subscriber(keys.raw(self.device), self._on_raw),
                     rv.session.declare_subscriber(keys.status(self.device, "acquire"), self._on_status)]
        self.vdev = self.acquire = None

    def _on_raw(self, sample):
        batch = codec.decode(sample.payload.to_bytes(), expected=Kind.RAW)[1]
        with self.lock:
            self.batches.append(batch)
            self.arrivals.append(np.full(len(batch), time.time_ns()))

    def _on_status(self, sample):
        with self.lock:
            self.statuses.append(json.loads(sample.payload.to_bytes()))

    def start_acquire(self):
        self.acquire = subprocess.Popen(
            [sys.executable, "-m", "imubus_acquire", "--source", "serial", "--port", self.link,
             "--status-period", "0.2", *self.acquire_args, *self.rv.service_args(self.device)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def start_vdev(self):
        self.vdev = subprocess.Popen([sys.executable, "-m", "imubus_acquire.vdev", *self.vdev_args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def records(self):
        with self.lock:
            if not self.batches:
                return np.zeros(0, messages.RAW), np.zeros(0, np.int64)
            return np.concatenate(self.batches), np.concatenate(self.arrivals)

    def status(self, pred=lambda s: True):
        with self.lock:
            return next((s for s in reversed(self.statuses) if pred(s)), None)

    def wait_samples(self, n, timeout=15):
        wait_until(lambda: len(self.records()[0]) >= n, timeout, what=f"{n} samples from {self.name}")
        return self.records()

    def stop(self):
        """SIGINT acquire (it must exit 0 at once), then the device; acquire's stderr."""
        t0 = time.monotonic()
        code, _, err = stop_service(self.acquire)
        took = time.monotonic() - t0
        if self.vdev is not None:
            stop_service(self.vdev)
        for s in self.subs:
            s.undeclare()
        assert code == 0, err[-3000:]
        assert took < 3.0, f"acquire took {took:.1f} s to stop"
        return err


CLEAN = {  # name: (vdev format, acquire --format and options, the format acquire must report)
    "acc_gyro": ("acc_gyro", ["--format", "acc_gyro"], "acc_gyro"),
    "csv": ("csv", ["--format", "csv"], "csv"),  # vdev writes acquire's default columns
    "frame": ("frame", ["--format", "auto"], "frame"),
    "mavlink": ("mavlink", ["--format", "auto"], "mavlink"),
}


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serial")
    rv = Rendezvous()
    rigs = {name: Rig(rv, tmp, name, ["--format", vfmt], args) for name, (vfmt, args, _) in CLEAN.items()}
    rigs["replug"] = Rig(rv, tmp, "replug", ["--format", "frame", "--disconnect-every", "1.2",
                                             "--disconnect-for", "0.6"], ["--format", "auto"])
    rigs["reboot"] = Rig(rv, tmp, "reboot", ["--format", "acc_gyro", "--disconnect-every", "1.0",
                                             "--disconnect-for", "0.4", "--restart-on-replug",
                                             "--clock-start-us", str(2**32 - 500_000)], ["--format", "acc_gyro"])
    rigs["faults"] = Rig(rv, tmp, "faults", ["--format", "frame", "--garbage", "0.05", "--drop", "0.03",
                                             "--corrupt", "0.03"], ["--format", "frame"])
    rigs["text_faults"] = Rig(rv, tmp, "text_faults", ["--format", "acc_gyro", "--garbage", "0.05", "--drop",
                                                       "0.03", "--corrupt", "0.03"], ["--format", "acc_gyro"])
    rigs["absent"] = Rig(rv, tmp, "absent", [], ["--format", "auto"])
    # A device without a clock whose output stalls for 0.5 s every 1.2 s: what it held back, and then
    # also 2000 samples more than the stall lasted (10 s of them at 200 Hz).
    no_clock = ["--format", "acc_gyro", "--no-clock", "--stall-every", "1.2", "--stall-for", "0.5"]
    rigs["stall"] = Rig(rv, tmp, "stall", no_clock, ["--format", "acc_gyro", "--nominal-rate", f"{RATE:g}"])
    rigs["burst"] = Rig(rv, tmp, "burst", [*no_clock, "--stall-extra", "2000"],
                        ["--format", "acc_gyro", "--nominal-rate", f"{RATE:g}"])
    for rig in rigs.values():
        rig.start_acquire()
    # The replug rig's port appears only once its reader has said it is waiting for it.
    for name, rig in rigs.items():
        if name not in ("replug", "absent"):
            rig.start_vdev()
    wait_until(lambda: rigs["replug"].status(lambda s: s["detail"].get("state") == "waiting"), 20,
               what="acquire to wait for a port that is not there yet")
    rigs["replug"].start_vdev()
    yield rigs
    for rig in rigs.values():
        for p in (rig.acquire, rig.vdev):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    rv.close()


def _sim_counts(n):
    raw, _ = Simulator(RATE, SEED).next_batch(n, 0)
    return raw["counts"][:, :5]


def _position(sim, got):
    """Where the received counts start in the simulator's sequence (they must be consecutive there)."""
    for i in range(len(sim) - len(got)):
        if np.array_equal(sim[i:i + 3], got[:3]) and np.array_equal(sim[i:i + len(got)], got):
            return i
    return None


@pytest.mark.parametrize("name", list(CLEAN))
def test_every_format_reaches_the_bus_complete_and_in_time(rigs, name):
    rig = rigs[name]
    records, arrivals = rig.wait_samples(int(1.5 * RATE))
    assert np.all(np.diff(records["seq"].astype(np.int64)) == 1)
    dt = np.diff(records["t_sensor_ns"])
    assert np.all(dt > 0) and np.median(dt) == pytest.approx(1e9 / RATE, rel=1e-3)
    assert not np.any(records["flags"][1:] & GAP), "a clean stream had gaps"
    # Mapped onto the host clock: never after the sample arrived, and not long before.
    lag = arrivals - records["t_host_ns"]
    assert np.all(lag >= 0) and np.median(lag) < 50e6
    if name == "mavlink":
        assert not np.any(records["flags"] & GYRO_Z_ABSENT)
        acc = np.linalg.norm(records["counts"][:, :3], axis=1) * 1e-4
        assert np.all((acc > 0.5 * 9.81) & (acc < 3 * 9.81))
    else:
        # csv: the default column map names gz (vdev writes 0 there), so only the profile can say it is absent.
        assert np.all(records["flags"] & GYRO_Z_ABSENT) or name == "csv"
        sim = _sim_counts(int(20 * RATE))
        assert _position(sim, records["counts"][:, :5]) is not None, "counts differ from what the device sent"
    status = wait_until(lambda: rig.status(lambda s: s["counters"].get("samples_published", 0) >= len(records)),
                        5, what="a status covering the samples")
    d = status["detail"]
    assert d["format"] == CLEAN[name][2] and d["state"] == "connected" and d["port"] == rig.link
    assert d["rate_hz"] == pytest.approx(RATE, rel=0.05)
    assert d["clock_offset_ms"] is not None and abs(d["clock_drift_ppm"]) < 50_000
    if "auto" in CLEAN[name][1]:
        assert d["format_requested"] == "auto" and d["format_reason"].startswith(CLEAN[name][2])
    if name == "mavlink":
        assert d["mavlink_message"] == "HIGHRES_IMU"
    errors = {k: v for k, v in status["counters"].items() if k.startswith(("decode_", "timeline_")) and v}
    errors.pop("decode_ignored_message", None)  # the device's HEARTBEATs
    # At most what the port opening cut: a line, or the bytes of one frame (a MAVLink 2 frame: 280 at most).
    assert errors.pop("decode_garbage_bytes", 0) <= 280, errors
    assert sum(errors.values()) <= 2, errors
    assert status["counters"]["outages"] == 0 and status["counters"]["reconnects"] == 0
    rig.stop()


def test_unplug_and_replug_resume_publishing_with_the_outage_reported(rigs):
    rig = rigs["replug"]
    waiting = rig.status(lambda s: s["detail"].get("state") == "waiting")
    assert "No such file" in waiting["detail"]["last_error"]
    # The second reconnect: the first outage may come before anything was published (the port opened
    # late in the device's first plug-in, before the format was recognised), the second cannot.
    wait_until(lambda: (rig.status() or {}).get("counters", {}).get("reconnects", 0) >= 2, 15,
               what="two reconnects")
    n = len(rig.records()[0])
    records, _ = rig.wait_samples(n + 60)
    down = rig.status(lambda s: s["detail"]["state"] == "disconnected")
    assert down is not None and down["detail"]["outage_s"] >= 0
    status = rig.status()
    assert status["counters"]["outages"] >= 1 and status["detail"]["last_outage_s"] > 0.3
    assert np.all(np.diff(records["seq"].astype(np.int64)) == 1)
    assert np.all(np.diff(records["t_sensor_ns"]) > 0)
    gap = np.flatnonzero(records["flags"] & GAP)
    assert len(gap) >= 1 and gap[0] > 0
    # The device ran on while unplugged: the time step over the gap spans the outage.
    assert records["t_sensor_ns"][gap[0]] - records["t_sensor_ns"][gap[0] - 1] > 0.3e9
    assert status["counters"]["samples_lost"] > 0.3 * RATE
    err = rig.stop()
    assert "lost" in err and "reconnected" in err


def test_a_device_that_reboots_on_replug_keeps_time_monotonic(rigs):
    rig = rigs["reboot"]
    wait_until(lambda: (rig.status() or {}).get("counters", {}).get("reconnects", 0) >= 1, 15, what="a reconnect")
    n = len(rig.records()[0])
    records, _ = rig.wait_samples(n + 60)
    # micros() wraps 0.5 s after each start, and starts again on each replug: t_sensor_ns goes on.
    assert np.all(np.diff(records["t_sensor_ns"]) > 0)
    assert np.median(np.diff(records["t_sensor_ns"])) == pytest.approx(1e9 / RATE, rel=1e-3)
    assert np.any(records["flags"][1:] & GAP)
    assert rig.status()["counters"]["timeline_time_jump"] >= 1
    rig.stop()


@pytest.mark.parametrize("name, expected", [("faults", ("decode_crc", "decode_garbage_bytes", "timeline_seq_gap")),
                                            ("text_faults", ("decode_garbage_bytes", "timeline_time_gap"))])
def test_injected_faults_are_counted_not_fatal(rigs, name, expected):
    rig = rigs[name]
    records, _ = rig.wait_samples(int(2 * RATE))
    wait_until(lambda: all(rig.status().get("counters", {}).get(k, 0) > 0 for k in expected), 5,
               what=f"counters {expected}")
    assert rig.acquire.poll() is None
    assert np.any(records["flags"] & GAP)
    assert np.all(np.diff(records["t_sensor_ns"]) > 0)
    assert np.all((records["counts"][:, :5] >= 0) & (records["counts"][:, :5] <= 1023))
    rig.stop()


def _after_stalls(rig, n, counter):
    """The status once counter reached n, and the records (arrivals, read sizes) it covers."""
    status = wait_until(lambda: rig.status(lambda s: s["counters"].get(counter, 0) >= n), 20,
                        what=f"{counter} >= {n}")
    published = status["counters"]["samples_published"]
    wait_until(lambda: len(rig.records()[0]) >= published, 5, what="the samples the status covers")
    records, arrivals = rig.records()
    with rig.lock:
        sizes = np.array([len(b) for b in rig.batches])
    sizes = sizes[np.cumsum(sizes) <= published]
    return status, records[:published], arrivals[:published], sizes


def test_a_stalled_device_without_a_clock_keeps_its_backlog_on_time(rigs):
    """What a 0.5 s stall held back comes in one read: each sample a period back from the next."""
    rig = rigs["stall"]
    wait_until(lambda: sum(len(b) > 50 for b in rig.batches) >= 2, 20, what="two flushes after a stall")
    status, records, arrivals, sizes = _after_stalls(rig, 1, "samples_published")
    lag = arrivals - records["t_host_ns"]
    assert np.all(lag >= 0) and np.all(np.diff(records["t_host_ns"]) > 0)
    assert np.all(np.diff(records["t_sensor_ns"]) > 0)
    assert not np.any(records["flags"] & GAP), "nothing was lost"
    flushes = 0
    for end, size in zip(np.cumsum(sizes), sizes):
        if size > 50:  # a flush: spread back over the stall at the period (and what drift is fitted) ...
            steps = np.diff(records["t_host_ns"][end - size:end]) * RATE / 1e9
            assert np.all((steps > 0.95) & (steps < 1.05))
            # ... the last of it at its arrival, not piled 0.5 s back: as late here as the samples just after
            # it, which met the same delays on the way (the bus, and this process when the rigs load it).
            after = lag[end:end + 20]
            if len(after):
                flushes += 1
                assert lag[end - 1] - after.min() < 250e6, \
                    f"lag (ms) of the flush's last sample {lag[end - 1] / 1e6:.0f}, after it {after // 1e6}"
    assert flushes
    live = np.repeat(sizes <= 10, sizes)
    assert np.median(lag[live]) < 50e6
    counters = status["counters"]
    assert not any(k.startswith("timeline_") and v for k, v in counters.items()), counters
    rig.stop()


def test_a_device_without_a_clock_flushing_more_than_its_stall_stays_on_the_wall_clock(rigs):
    """2000 samples more than the stall held, at once: the excess goes, counted, and time stays live."""
    rig = rigs["burst"]
    # (A stall's flush drains over many reads, and the reads a slow drain lets keep a sample split its
    # excess into several counted bursts: so two stalls' worth is waited for by the samples dropped.)
    status, records, arrivals, sizes = _after_stalls(rig, 2 * 1900, "timeline_burst_dropped")
    t_sensor, t_host = records["t_sensor_ns"], records["t_host_ns"]
    lag = arrivals - t_host
    assert np.all(lag >= 0) and np.all(np.diff(t_host) > 0) and np.all(np.diff(t_sensor) > 0)
    # Sensor time does not run ahead: 2000 samples an even timeline would have put 10 s on, per stall.
    assert abs((t_sensor[-1] - t_sensor[0]) - (t_host[-1] - t_host[0])) < 0.2e9
    # The excess is counted, each burst flags the first sample kept after it, and live reads are live.
    counters = status["counters"]
    assert "timeline_silence" not in counters
    # (The sample a burst flags may come in the read after the one that counted it.)
    assert 0 <= counters["timeline_burst"] - np.count_nonzero(records["flags"] & GAP) <= 1
    first = np.cumsum(sizes) - sizes
    live = np.concatenate([np.arange(i, i + n) for i, n in zip(first, sizes) if n <= 10])
    # A burst piled on would put them 10 s late; 1 s leaves room for the hiccups of a loaded 2-core host
    # (a live read has been seen 0.27 s late while the other rigs drained their flushes).
    assert lag[live].max() < 1e9, f"slowest live lags (ms): {np.sort(lag[live])[-5:] // 1e6}"
    rig.stop()


def test_a_port_that_never_appears_is_waited_for_and_sigint_still_stops_at_once(rigs):
    rig = rigs["absent"]
    status = wait_until(lambda: rig.status(lambda s: s["detail"].get("state") == "waiting" and s["uptime_s"] > 1), 15,
                        what="a waiting status")
    assert status["state"] == "running" and "No such file" in status["detail"]["last_error"]
    err = rig.stop()
    assert "cannot open" in err and "retrying" in err


def test_bad_options_are_refused_clearly():
    for args, message in [([], "needs --port"), (["--port", "/dev/null", "--format", "frame", "--columns", "ax"],
                                                   "does not take"),
                          (["--port", "/dev/null", "--format", "csv", "--columns", "ax,bogus"], "unknown column")]:
        proc = subprocess.run([sys.executable, "-m", "imubus_acquire", "--source", "serial", *args],
                              capture_output=True, text=True, timeout=20)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
