"""The virtual serial device: pty and link mechanics, replugs, faults, pacing, never blocking."""

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import serial

from conftest import wait_until
from imubus_acquire import vdev
from imubus_acquire.formats import make_decoder, make_encoder
from imubus_acquire.formats.base import Frame
from imubus_acquire.formats.csv_counts import DEFAULT_COLUMNS
from imubus_acquire.record import record_csv
from imubus_acquire.sim import Simulator


def _read_for(port: serial.Serial, seconds: float) -> bytes:
    data = bytearray()
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        chunk = port.read(1)
        if chunk:
            data += chunk + port.read(port.in_waiting)
    return bytes(data)


def _device(tmp_path, fmt="frame", rate=200.0, **kw) -> vdev.VirtualDevice:
    samples = vdev.SimSamples(rate, 3, fmt == "mavlink")
    encoder = make_encoder(fmt, columns=DEFAULT_COLUMNS if fmt == "csv" else None)
    faults = kw.pop("faults", vdev.Faults())
    return vdev.VirtualDevice(samples, encoder, tmp_path / "imu", faults, **kw)


class Running:
    """A VirtualDevice run in a thread for the length of a with-block."""

    def __init__(self, device, duration=None):
        self.device, self.stop = device, threading.Event()
        self.plugged = []
        self.thread = threading.Thread(target=device.run, args=(self.stop, duration, self.plugged.append))

    def __enter__(self):
        self.thread.start()
        wait_until(lambda: self.plugged, 5, what="the first plug-in")
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)
        assert not self.thread.is_alive()


def test_link_points_at_the_pty_and_the_stream_decodes_in_order(tmp_path):
    device = _device(tmp_path)
    with Running(device):
        link = tmp_path / "imu"
        assert link.is_symlink() and os.readlink(link).startswith("/dev/pts/")
        port = serial.serial_for_url(str(link), 115200, timeout=0.05)
        frames = make_decoder("frame").feed(_read_for(port, 0.6))
        port.close()
    assert not link.exists() and not link.is_symlink(), "the link outlived the device"
    assert len(frames) >= 0.6 * 200 * 0.8
    seqs = np.array([f.seq for f in frames])
    times = np.array([f.device_time_us for f in frames])
    assert np.all(np.diff(seqs) == 1) and np.all(np.diff(times) == 5000)
    # The same counts the simulator makes with that seed, from the first sample read on.
    raw, _ = Simulator(200.0, 3).next_batch(int(seqs[-1]) + 1, 0)
    np.testing.assert_array_equal(np.array([f.counts for f in frames]), raw["counts"][seqs, :5])


def test_unplug_removes_the_link_and_replug_points_it_at_a_new_pty(tmp_path):
    device = _device(tmp_path, disconnect_every_s=0.3, disconnect_for_s=0.3)
    link = tmp_path / "imu"
    states = []  # the link's target over time, None while it is missing
    with Running(device):
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and (None not in states or states[-1] is None):
            try:
                states.append(os.readlink(link))
            except FileNotFoundError:
                states.append(None)
            time.sleep(0.005)
    first_gone = states.index(None)
    assert all(s.startswith("/dev/pts/") for s in states[:first_gone])
    assert states[-1].startswith("/dev/pts/"), "the link did not come back"
    assert device.counts["disconnects"] >= 1 and device.counts["plugs"] >= 2
    assert device.counts["unplugged"] > 0  # samples made while nobody could hear them


def test_reader_sees_the_device_vanish_and_can_reopen_the_same_path(tmp_path):
    device = _device(tmp_path, disconnect_every_s=0.4, disconnect_for_s=0.2)
    link = str(tmp_path / "imu")
    with Running(device):
        port = serial.serial_for_url(link, 115200, timeout=0.05)
        with pytest.raises((serial.SerialException, OSError)):
            _read_for(port, 1.5)
        port.close()
        port = wait_until(lambda: _try_open(link), 3, what="the device to come back")
        frames = make_decoder("frame").feed(_read_for(port, 0.3))
        port.close()
    assert len(frames) > 20


def _try_open(path):
    try:
        return serial.serial_for_url(path, 115200, timeout=0.05)
    except serial.SerialException:
        return None


def test_a_full_pty_drops_whole_samples_and_never_blocks(tmp_path):
    # Nobody reads: the pty's buffer (about 20 kB) fills within 0.2 s at 5 kHz, and the device must go on.
    device = _device(tmp_path, rate=5000.0)
    t0 = time.monotonic()
    device.run(threading.Event(), 0.6)
    assert time.monotonic() - t0 < 0.6 + vdev.DRAIN_S + 0.5
    assert device.counts["overflow"] > 0
    assert device.counts["sent"] + device.counts["overflow"] == device.stats()["samples"]


def test_faults_are_counted_and_do_what_they_say():
    frame = make_encoder("frame").encode(Frame((1, 2, 3, 4, 5), 10, 0))
    faults = vdev.Faults(drop=0.1, garbage=0.2, corrupt=0.1, seed=4)
    out = [faults.apply(frame) for _ in range(2000)]
    c = faults.counts
    assert 120 < c["dropped"] < 280 and 280 < c["garbage_bursts"] < 520 and 120 < c["corrupted"] < 260
    assert sum(o is None for o in out) == c["dropped"]
    kept = [o for o in out if o is not None]
    assert sum(len(o) - len(frame) for o in kept) == c["garbage_bytes"]
    flipped = [o[-len(frame):] for o in kept if o[-len(frame):] != frame]
    assert len(flipped) == c["corrupted"]
    for o in flipped:  # exactly one bit
        assert bin(int.from_bytes(o, "big") ^ int.from_bytes(frame, "big")).count("1") == 1
    # The frame decoder catches every flipped frame, by its CRC or its header checks.
    dec = make_decoder("frame")
    good = dec.feed(b"".join(kept))
    assert len(good) == len(kept) - c["corrupted"]


def test_baud_limit_paces_bytes_like_a_uart(tmp_path):
    # 200 Hz frames need 4600 B/s; a 19200 baud UART carries 1920 B/s and must drop the rest.
    device = _device(tmp_path, uart=vdev.Uart(19200))
    with Running(device):
        port = serial.serial_for_url(str(tmp_path / "imu"), 115200, timeout=0.05)
        _read_for(port, 0.2)
        data = _read_for(port, 1.0)
        port.close()
    assert 1920 * 0.7 < len(data) < 1920 * 1.3, len(data)
    assert device.counts["uart_overflow"] > 0
    frames = make_decoder("frame").feed(data)
    assert len(frames) > 0.7 * 1920 / 23


def _reads_for(port: serial.Serial, seconds: float) -> list[tuple[float, bytes]]:
    """Each read's bytes with when it returned (monotonic s)."""
    reads = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        chunk = port.read(1)
        if chunk:
            reads.append((time.monotonic(), chunk + port.read(port.in_waiting)))
    return reads


def test_a_stall_holds_the_output_then_flushes_it_with_the_extra_samples(tmp_path):
    device = _device(tmp_path, stall_every_s=0.4, stall_for_s=0.5, stall_extra=150)
    with Running(device):
        port = serial.serial_for_url(str(tmp_path / "imu"), 115200, timeout=0.05)
        reads = _reads_for(port, 1.6)
        port.close()
    times = np.array([t for t, _ in reads])
    pause = int(np.argmax(np.diff(times)))
    assert np.diff(times)[pause] > 0.4  # nothing came while it stalled ...
    dec = make_decoder("frame")
    before = dec.feed(b"".join(data for _, data in reads[:pause + 1]))
    flushed = dec.feed(b"".join(data for t, data in reads[pause + 1:] if t < times[pause + 1] + 0.02))
    assert len(flushed) >= 0.5 * 200 * 0.8 + 150  # ... then the stall's samples and 150 more at once
    frames = before + flushed + dec.feed(b"".join(data for t, data in reads if t >= times[pause + 1] + 0.02))
    assert np.all(np.diff([f.seq for f in frames]) == 1)  # held back, none lost
    assert np.all(np.diff([f.device_time_us for f in frames]) == 5000)
    stats = device.stats()
    assert stats["stalls"] >= 1 and stats["held_bytes"] >= len(flushed) * 23 and "overflow" not in stats


@pytest.mark.parametrize("fmt", ["acc_gyro", "csv"])
def test_a_device_without_a_clock_sends_no_time(tmp_path, fmt):
    columns = "ax,ay,az,gx,gy,gz" if fmt == "csv" else None  # the default map less t_us
    samples = vdev.SimSamples(200.0, 3, False)
    device = vdev.VirtualDevice(samples, make_encoder(fmt, columns=columns), tmp_path / "imu", vdev.Faults(),
                                clock=False)
    with Running(device):
        port = serial.serial_for_url(str(tmp_path / "imu"), 115200, timeout=0.05)
        data = _read_for(port, 0.3)
        port.close()
    frames = make_decoder(fmt, **({"columns": columns} if columns else {})).feed(data)
    assert len(frames) > 30 and all(f.device_time_us is None for f in frames)


def test_recording_replays_its_counts_and_times(tmp_path):
    path = tmp_path / "raw.csv"
    record_csv(Simulator(100.0, 1), path, 0.5)
    rec = vdev.RecordingSamples(str(path), si=False)
    assert rec.rate_hz == pytest.approx(100.0)
    t, counts = rec.block(60)  # 50 samples, then the start again, one period after the end
    raw, _ = Simulator(100.0, 1).next_batch(50, 0)
    assert counts[:50] == [tuple(c) for c in raw["counts"][:, :5].tolist()] and counts[50] == counts[0]
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
    acc, gyro = vdev.adc_to_si(np.array(counts[:1]), vdev.BoardParams())
    assert 8.5 < np.linalg.norm(acc) < 11.0 and np.all(np.abs(gyro) < 0.2)


def test_command_line_prints_the_port_and_its_stats(tmp_path):
    link = tmp_path / "dev"
    proc = subprocess.run([sys.executable, "-m", "imubus_acquire.vdev", "--format", "acc_gyro", "--link", str(link),
                           "--duration", "0.3", "--drop", "0.5", "--seed", "2"],
                          capture_output=True, text=True, timeout=20)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0] == f"port: {link}"
    assert '"dropped":' in proc.stderr and not link.exists()
    regular = tmp_path / "file"
    regular.write_text("x")
    proc = subprocess.run([sys.executable, "-m", "imubus_acquire.vdev", "--format", "frame", "--link", str(regular),
                           "--duration", "0.1"], capture_output=True, text=True, timeout=20)
    assert proc.returncode == 2 and "not a symlink" in proc.stderr and regular.read_text() == "x"
    proc = subprocess.run([sys.executable, "-m", "imubus_acquire.vdev", "--format", "frame", "--no-clock",
                           "--link", str(link)], capture_output=True, text=True, timeout=20)
    assert proc.returncode == 2 and "--no-clock needs" in proc.stderr and not link.exists()
