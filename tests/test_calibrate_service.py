"""Live calibrate service over a real Zenoh session on loopback."""

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import free_port, wait_until
from imubus_contract import codec, keys, messages

COUNTS_PER_V = 1023 / 3.3
RATE_HZ = 100.0


class Collector:
    """Thread-safe list of what a subscriber received."""

    def __init__(self):
        self.items, self.lock = [], threading.Lock()

    def add(self, item):
        with self.lock:
            self.items.append(item)

    def snapshot(self):
        with self.lock:
            return list(self.items)


def still_raw(seq0: int, n: int, rng, zero_v=(1.245, 1.23), swing_counts=0.0) -> np.ndarray:
    """n RAW samples of the acc_gyro board lying flat, gyro XZ/YZ at zero_v (V), from sample seq0."""
    raw = messages.empty(messages.Kind.RAW, n)
    seq = seq0 + np.arange(n)
    volts = np.array([1.65, 1.65, 1.65 + 0.4785, *zero_v])
    counts = volts * COUNTS_PER_V + rng.normal(0, 0.3, (n, 5))
    counts[:, 3] += swing_counts * np.sin(seq / 3)
    raw["counts"][:, :5] = np.clip(np.round(counts), 0, 1023)
    raw["seq"] = seq
    raw["t_sensor_ns"] = np.round(seq / RATE_HZ * 1e9)
    raw["t_host_ns"] = time.time_ns()
    return raw


def start_service(endpoint, device, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "imubus_calibrate", "--device", device, "--zenoh-connect", endpoint,
         "--status-period", "0.2", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_service(proc) -> tuple[int, str]:
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"service did not stop on SIGINT:\n{err}")
    return proc.returncode, err


def test_live_zero_rate_then_calibrated(rendezvous):
    session, endpoint = rendezvous.session, rendezvous.endpoint
    device = f"caltest{free_port()}"
    calibrated, statuses = Collector(), Collector()
    sub = session.declare_subscriber(
        keys.calibrated(device),
        lambda s: calibrated.add(codec.decode(s.payload.to_bytes(), messages.Kind.CALIBRATED)[1]))
    status_sub = session.declare_subscriber(
        keys.status(device, "calibrate"), lambda s: statuses.add(json.loads(s.payload.to_bytes())))
    pub = session.declare_publisher(keys.raw(device))
    proc = start_service(endpoint, device, "--zero-rate-window", "0.5")
    rng = np.random.default_rng(0)
    seq = 0
    try:
        wait_until(lambda: statuses.snapshot(), what="the first status report")

        def publish(n=10, **kw):
            nonlocal seq
            pub.put(codec.encode(messages.Kind.RAW, still_raw(seq, n, rng, **kw)))
            seq += n

        def calibrated_samples():
            batches = calibrated.snapshot()
            return np.concatenate(batches) if batches else messages.empty(messages.Kind.CALIBRATED, 0)

        # Still data in 0.1 s batches until calibrated samples come back.
        def progress():
            publish()
            return np.any(calibrated_samples()["calibration_id"] != 0)

        wait_until(progress, what="calibrated samples")
        # Malformed payloads are counted, not fatal.
        pub.put(b"not an imubus payload")
        pub.put(codec.encode(messages.Kind.CALIBRATED, messages.empty(messages.Kind.CALIBRATED, 2)))
        before = len(calibrated_samples())
        for _ in range(5):
            publish()
        wait_until(lambda: len(calibrated_samples()) >= before + 50, what="samples after the bad payloads")

        def dropped():
            latest = statuses.snapshot()[-1]
            return (latest["counters"].get("dropped_decode", 0) >= 2
                    and latest["detail"]["zero_rate"] == "calibrated")

        wait_until(dropped, what="the decode drops in the status")
    finally:
        code, err = stop_service(proc)
        sub.undeclare()
        status_sub.undeclare()
        pub.undeclare()
    assert code == 0, err

    out = calibrated_samples()
    assert np.all(np.diff(out["seq"].astype(np.int64)) > 0)  # in order; nothing republished
    ids = out["calibration_id"]
    first_cal = int(np.argmax(ids != 0))
    assert first_cal > 0, "the service must publish datasheet-calibrated samples while measuring"
    pre, post = out[:first_cal], out[first_cal:]
    assert np.all(pre["flags"] & messages.ZERO_RATE_UNCALIBRATED) and np.all(pre["calibration_id"] == 0)
    assert not np.any(post["flags"] & messages.ZERO_RATE_UNCALIBRATED)
    assert len(set(post["calibration_id"].tolist())) == 1
    assert np.all(out["flags"] & messages.GYRO_Z_ABSENT)
    # Datasheet 1.23 V vs true 1.245 V on XZ: RateAxz = +7.5 deg/s, so wy = -7.5 deg/s before.
    assert np.degrees(pre["gyro"][:, 1].mean()) == pytest.approx(-7.5, abs=0.5)
    assert abs(np.degrees(post["gyro"][:, 0].mean())) < 0.3 and abs(np.degrees(post["gyro"][:, 1].mean())) < 0.3
    np.testing.assert_allclose(post["acc"].mean(axis=0), [0, 0, 9.80665], atol=0.1)

    detail = statuses.snapshot()[-1]["detail"]
    assert detail["calibration_id"] == int(post["calibration_id"][0])
    assert detail["zero_rate_v"]["XZ"] == pytest.approx(1.245, abs=0.002)
    assert detail["zero_rate_v"]["YZ"] == pytest.approx(1.23, abs=0.002)
    assert "measuring gyro zero rate: hold the device still" in err
    assert "zero rate measured: XZ 1.24" in err and "counts vs datasheet" in err
    assert "dropped (decode" in err


def test_live_moving_device_times_out(rendezvous):
    session, endpoint = rendezvous.session, rendezvous.endpoint
    device = f"caltest{free_port()}"
    statuses = Collector()
    status_sub = session.declare_subscriber(
        keys.status(device, "calibrate"), lambda s: statuses.add(json.loads(s.payload.to_bytes())))
    pub = session.declare_publisher(keys.raw(device))
    proc = start_service(endpoint, device, "--zero-rate-window", "0.3", "--zero-rate-timeout", "1.5")
    rng = np.random.default_rng(1)
    seq = 0
    try:
        wait_until(lambda: statuses.snapshot(), what="the first status report")

        def progress():
            nonlocal seq
            pub.put(codec.encode(messages.Kind.RAW, still_raw(seq, 10, rng, swing_counts=8)))
            seq += 10
            latest = statuses.snapshot()[-1]["detail"]
            return latest["zero_rate"] == "timed_out"

        wait_until(progress, what="the zero-rate timeout")
        assert "gyro XZ std" in statuses.snapshot()[-1]["detail"]["zero_rate_last_reason"]
        assert statuses.snapshot()[-1]["detail"]["calibration_id"] == 0
    finally:
        code, err = stop_service(proc)
        status_sub.undeclare()
        pub.undeclare()
    assert code == 0, err
    assert "device moving (gyro XZ std" in err and "): retrying" in err
    assert "zero rate not measured: no still window of 0.3 s in 1.5 s" in err
