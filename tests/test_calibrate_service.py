"""Live calibrate service over a real Zenoh session on loopback."""

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import free_port, wait_until
from imubus_calibrate.cli import main
from imubus_calibrate.calibration import Calibration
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


def still_raw(seq0: int, n: int, rng, zero_v=(1.245, 1.23), swing_counts=0.0, noise_counts=0.3) -> np.ndarray:
    """n RAW samples of the acc_gyro board lying flat, gyro XZ/YZ at zero_v (V), from sample seq0."""
    raw = messages.empty(messages.Kind.RAW, n)
    seq = seq0 + np.arange(n)
    volts = np.array([1.65, 1.65, 1.65 + 0.4785, *zero_v])
    counts = volts * COUNTS_PER_V + rng.normal(0, noise_counts, (n, 5))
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


def running(statuses) -> bool:
    """Whether a status report says the service is running: its subscriptions are in place."""
    return any(s.get("state") == "running" for s in statuses.snapshot())


class Harness:
    """One calibrate service on the test's rendezvous: raw in, calibrated and status out, queries."""

    def __init__(self, rendezvous, save_dir, *extra, seed=0):
        self.session = rendezvous.session
        self.device = f"caltest{free_port()}"
        self.calibrated, self.statuses = Collector(), Collector()
        self._subs = [
            self.session.declare_subscriber(
                keys.calibrated(self.device),
                lambda s: self.calibrated.add(codec.decode(s.payload.to_bytes(), messages.Kind.CALIBRATED)[1])),
            self.session.declare_subscriber(
                keys.status(self.device, "calibrate"),
                lambda s: self.statuses.add(json.loads(s.payload.to_bytes()))),
        ]
        self.pub = self.session.declare_publisher(keys.raw(self.device),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
        self.rng = np.random.default_rng(seed)
        self.seq = 0
        self.proc = start_service(rendezvous.endpoint, self.device, "--save-dir", str(save_dir), *extra)
        self.err = ""
        wait_until(lambda: running(self.statuses) or self.proc.poll() is not None,
                   what="a report of the service running")
        assert self.proc.poll() is None, self.proc.communicate()[1]

    def publish(self, n=10, **kw):
        self.pub.put(codec.encode(messages.Kind.RAW, still_raw(self.seq, n, self.rng, **kw)))
        self.seq += n

    def samples(self) -> np.ndarray:
        batches = self.calibrated.snapshot()
        return np.concatenate(batches) if batches else messages.empty(messages.Kind.CALIBRATED, 0)

    def feed(self, seconds, batch=50, **kw):
        """Publish `seconds` of sensor time, waiting for the service to keep up (no sample is lost)."""
        end = self.seq + int(round(seconds * RATE_HZ))
        while self.seq < end:
            self.publish(min(batch, end - self.seq), **kw)
            wait_until(lambda: len(self.samples()) >= self.seq, what="the service to keep up")

    def detail(self) -> dict:
        return self.statuses.snapshot()[-1]["detail"]

    def wait_detail(self, predicate, what):
        """Wait for a status report newer than now whose detail satisfies predicate."""
        start = len(self.statuses.snapshot())
        return wait_until(lambda: next((s["detail"] for s in self.statuses.snapshot()[start:]
                                        if predicate(s["detail"])), None), what=what)

    def query(self, key, timeout=5.0) -> tuple[dict, str]:
        """(JSON body, encoding) of the first reply to a query on key."""
        for reply in self.session.get(key, timeout=timeout):
            assert reply.ok is not None, reply.err.payload.to_string()
            return json.loads(reply.ok.payload.to_bytes()), str(reply.ok.encoding)
        raise AssertionError(f"no reply on {key}")

    def stop(self) -> str:
        code, self.err = stop_service(self.proc)
        for sub in self._subs:
            sub.undeclare()
        self.pub.undeclare()
        assert code == 0, self.err
        return self.err


def test_live_zero_rate_then_calibrated(rendezvous, tmp_path):
    session, endpoint = rendezvous.session, rendezvous.endpoint
    device = f"caltest{free_port()}"
    calibrated, statuses = Collector(), Collector()
    sub = session.declare_subscriber(
        keys.calibrated(device),
        lambda s: calibrated.add(codec.decode(s.payload.to_bytes(), messages.Kind.CALIBRATED)[1]))
    status_sub = session.declare_subscriber(
        keys.status(device, "calibrate"), lambda s: statuses.add(json.loads(s.payload.to_bytes())))
    pub = session.declare_publisher(keys.raw(device))
    proc = start_service(endpoint, device, "--zero-rate-window", "0.5", "--save-dir", str(tmp_path))
    rng = np.random.default_rng(0)
    seq = 0
    try:
        wait_until(lambda: running(statuses), what="a report of the service running")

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
    assert detail["gyro_zero"]["XZ"] == pytest.approx(1.245, abs=0.002)
    assert detail["gyro_zero"]["YZ"] == pytest.approx(1.23, abs=0.002)
    assert detail["gyro_zero_unit"] == "V" and detail["datasheet_gyro_zero"] == {"XZ": 1.23, "YZ": 1.23}
    # The measurement was saved as a calibration file whose id is the samples' calibration_id.
    (saved,) = tmp_path.glob("*.toml")
    cal = Calibration.load(saved)
    assert cal.bus_id == detail["calibration_id"] and saved.name == f"{device}-{cal.id}.toml"
    assert cal.methods == ("zero-rate",) and detail["calibration_file"] == str(saved)
    assert "measuring gyro zero rate (start-up): hold the device still" in err
    assert "zero rate measured: XZ 1.24" in err and "counts vs datasheet" in err
    assert "dropped (decode" in err


def test_live_moving_device_times_out(rendezvous, tmp_path):
    session, endpoint = rendezvous.session, rendezvous.endpoint
    device = f"caltest{free_port()}"
    statuses = Collector()
    status_sub = session.declare_subscriber(
        keys.status(device, "calibrate"), lambda s: statuses.add(json.loads(s.payload.to_bytes())))
    pub = session.declare_publisher(keys.raw(device))
    proc = start_service(endpoint, device, "--zero-rate-window", "0.3", "--zero-rate-timeout", "1.5",
                         "--save-dir", str(tmp_path))
    rng = np.random.default_rng(1)
    seq = 0
    try:
        wait_until(lambda: running(statuses), what="a report of the service running")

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
    assert not list(tmp_path.iterdir())  # nothing measured, nothing saved


# -- bias tracking, calibration files -----------------------------------------------------------------
DPS_PER_COUNT = 3.3 / 1023 / 0.002  # one count of the 10-bit gyro channels, deg/s


def test_bias_is_tracked_at_rest_removed_and_reported(rendezvous, tmp_path):
    h = Harness(rendezvous, tmp_path, "--zero-rate-window", "1")
    try:
        # Enough noise to dither the 1.6 deg/s counts, so that the means are the true levels.
        h.feed(1.5, noise_counts=0.6)
        zero = h.wait_detail(lambda d: d["zero_rate"] == "calibrated", "the zero rate")["gyro_zero"]
        # The XZ zero drifts by +0.6 counts: RateAxz reads +0.97 deg/s at rest, i.e. wy = -0.97 deg/s.
        drifted = (1.245 + 0.6 / COUNTS_PER_V, 1.23)
        expected = [(drifted[1] - zero["YZ"]) / 0.002, -(drifted[0] - zero["XZ"]) / 0.002, 0.0]
        h.feed(40.0, zero_v=drifted, noise_counts=0.6)
        detail = h.wait_detail(lambda d: True, "a status report")
        out = h.samples()
    finally:
        err = h.stop()
    assert abs(expected[1] + 0.6 * DPS_PER_COUNT) < 0.3  # the zero was measured close to 1.245 V
    assert detail["bias_tracking"] == "tracking"
    # The estimate's own noise is about 0.025 deg/s (1 deg/s of sample noise through the 0.02 Hz corner).
    np.testing.assert_allclose(detail["bias_dps"], expected, atol=0.08)
    # The published gyro has the bias removed: over the last 20 s it averages zero.
    last = np.degrees(out["gyro"][-2000:].mean(axis=0))
    assert np.abs(last).max() < 0.1, last
    first = np.degrees(out["gyro"][200:300].mean(axis=0))  # just after the drift, before tracking
    assert first[1] == pytest.approx(expected[1], abs=0.2)
    assert "bias tracking: at rest for 3 s, following the gyro bias" in err
    assert "bias tracking resumed from zero: the new zero rate includes the bias" in err


def test_calibration_file_serves_its_zero_and_id(rendezvous, tmp_path):
    cal = Calibration.new("acc_gyro", "bench", ["zero-rate"], gyro_zero=(1.245, 1.23), gyro_slots=(3, 4))
    path = cal.save(tmp_path / "bench.toml")
    save_dir = tmp_path / "saved"
    h = Harness(rendezvous, save_dir, "--calibration", str(path), "--skip-zero-rate", "--bias-tracking", "off")
    try:
        h.feed(1.0)
        detail = h.wait_detail(lambda d: True, "a status report")
    finally:
        err = h.stop()
    out = h.samples()
    assert np.all(out["calibration_id"] == cal.bus_id)
    assert not np.any(out["flags"] & messages.ZERO_RATE_UNCALIBRATED)  # the file's zero was measured
    assert np.abs(np.degrees(out["gyro"].mean(axis=0))).max() < 0.3  # its 1.245 V, not the datasheet 1.23 V
    assert detail["calibration"] == cal.id and detail["zero_rate"] == "skipped"
    assert detail["bias_tracking"] == "off" and "bias_dps" not in detail
    assert f"calibration {cal.id} in force (board acc_gyro, methods zero-rate" in err
    assert "bias tracking off" in err
    assert not save_dir.exists()  # nothing measured, nothing saved


def test_unusable_calibration_files_are_refused(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('format = "imubus-calibration"\nversion = 7\n')
    assert main(["--calibration", str(bad)]) == 2
    assert "version" in capsys.readouterr().err
    other = Calibration.new("mpu6050", "bench", ["accel-6pos"], accel_offset_g=(0.01, 0.0, 0.0))
    path = other.save(tmp_path / "mpu.toml")
    assert main(["--calibration", str(path)]) == 2
    assert "is for board 'mpu6050', not profile 'acc_gyro'" in capsys.readouterr().err
    assert main(["--profile", "nope"]) == 2
    assert "unknown profile 'nope'" in capsys.readouterr().err


# -- a 3-axis digital board ---------------------------------------------------------------------------
MPU_ZERO = (-35.0, 12.0, 48.0)  # counts: the gyro's zero-rate offsets
MPU_PER_DPS = 65.5  # counts per deg/s at ±500 deg/s


def mpu_raw(seq0: int, n: int, rng, zero=MPU_ZERO, rate_dps=(0.0, 0.0, 0.0)) -> np.ndarray:
    """n RAW samples of an MPU-6050 (±2 g, ±500 deg/s) lying flat."""
    raw = messages.empty(messages.Kind.RAW, n)
    seq = seq0 + np.arange(n)
    level = np.array([0.0, 0.0, 16384.0, *(np.asarray(zero) + np.asarray(rate_dps) * MPU_PER_DPS)])
    raw["counts"] = np.round(level + rng.normal(0, [20, 20, 20, 4, 4, 4], (n, 6)))
    raw["seq"] = seq
    raw["t_sensor_ns"] = np.round(seq / RATE_HZ * 1e9)
    raw["t_host_ns"] = time.time_ns()
    return raw


def test_zero_rate_of_a_three_axis_board():
    from imubus_calibrate.profiles import load_profile
    from imubus_calibrate.zero_rate import ZeroRateMeter

    profile = load_profile("mpu6050", {"gyro_range_dps": "500"})
    rng = np.random.default_rng(4)
    meter = ZeroRateMeter(profile)
    moving = mpu_raw(0, 100, rng, rate_dps=(0.0, 0.0, 5.0))
    moving["counts"][:, 5] += np.round(300 * np.sin(np.arange(100) / 4)).astype(np.int32)
    (verdict,) = meter.feed(moving["t_sensor_ns"] / 1e9, moving["counts"])
    assert not verdict.still and verdict.reason.startswith("gyro +z std ")
    still = mpu_raw(100, 120, rng)
    meter.feed(still["t_sensor_ns"] / 1e9, still["counts"])
    assert meter.state == "calibrated"
    np.testing.assert_allclose(meter.zero, MPU_ZERO, atol=1.5)


def test_live_three_axis_board(rendezvous, tmp_path):
    h = Harness(rendezvous, tmp_path, "--profile", "mpu6050", "--profile-option", "gyro_range_dps=500")

    def feed(n, **kw):
        h.pub.put(codec.encode(messages.Kind.RAW, mpu_raw(h.seq, n, h.rng, **kw)))
        h.seq += n
        wait_until(lambda: len(h.samples()) >= h.seq, what="the service to keep up")

    try:
        for _ in range(15):
            feed(10)
        detail = h.wait_detail(lambda d: d["zero_rate"] == "calibrated", "the zero rate")
        for _ in range(10):
            feed(10, rate_dps=(0.0, 0.0, 30.0))  # turning about z at 30 deg/s
    finally:
        err = h.stop()
    out = h.samples()
    assert detail["gyro_zero_unit"] == "counts" and set(detail["gyro_zero"]) == {"+x", "+y", "+z"}
    np.testing.assert_allclose(list(detail["gyro_zero"].values()), MPU_ZERO, atol=1.5)
    assert not np.any(out["flags"] & messages.GYRO_Z_ABSENT)
    turning = out[-100:]
    assert detail["calibration_id"] != 0 and np.all(turning["calibration_id"] == detail["calibration_id"])
    np.testing.assert_allclose(np.degrees(turning["gyro"].mean(axis=0)), [0, 0, 30], atol=0.2)
    np.testing.assert_allclose(turning["acc"].mean(axis=0), [0, 0, 9.80665], atol=0.05)
    assert "zero rate measured: +x -3" in err and " counts vs datasheet), +y 1" in err
