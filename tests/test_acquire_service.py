"""imubus-acquire: live publication over Zenoh on loopback, status, clean stop, offline CSV."""

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from imubus_acquire.service import main
from conftest import wait_until
from imubus_contract import codec, csvio, keys, messages
from imubus_contract.messages import Kind


class Collector:
    """Decoded records of one kind received on a key, with their arrival times."""

    def __init__(self, session, key, kind):
        self.kind, self.lock = kind, threading.Lock()
        self.records, self.arrivals = [], []
        self.sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample):
        _, batch = codec.decode(sample.payload.to_bytes(), expected=self.kind)
        with self.lock:
            self.records.append(batch)
            self.arrivals.extend([time.monotonic()] * len(batch))

    def snapshot(self):
        with self.lock:
            records = np.concatenate(self.records) if self.records else np.zeros(0, messages.DTYPES[self.kind])
            return records, np.array(self.arrivals)


@pytest.mark.parametrize("rate, batch", [(200.0, 1), (1000.0, 10)])
def test_publishes_raw_and_truth_at_the_rate_and_stops_on_sigint(rendezvous, rate, batch):
    session, endpoint = rendezvous.session, rendezvous.endpoint
    device = "acqtest"
    raw = Collector(session, keys.raw(device), Kind.RAW)
    truth = Collector(session, keys.truth(device), Kind.TRUTH)
    statuses = []
    status_sub = session.declare_subscriber(keys.status(device, "acquire"),
                                            lambda s: statuses.append(json.loads(s.payload.to_bytes())))
    proc = subprocess.Popen(
        [sys.executable, "-m", "imubus_acquire", "--source", "sim", "--rate", str(rate), "--batch", str(batch),
         "--device", device,
         "--status-period", "0.3", "--zenoh-connect", endpoint],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: len(raw.snapshot()[0]) > 0, 15, what="the first RAW sample")
        first = len(raw.snapshot()[0])
        t0 = raw.snapshot()[1][first - 1]
        wait_until(lambda: raw.snapshot()[1][-1] - t0 >= 1.5, 5, what="1.5 s of RAW samples")
        records, arrivals = raw.snapshot()
        window = records[first:]
        elapsed = arrivals[-1] - arrivals[first]
        assert len(window) > 0.8 * 1.5 * rate
        assert np.all(np.diff(records["seq"].astype(np.int64)) == 1), "RAW seq not contiguous"
        # Samples arrive a batch at a time, so count the batches after the first over the span.
        measured = (len(window) - batch) / elapsed
        assert abs(measured - rate) < 0.1 * rate, f"received {measured:.1f} Hz"
        host_rate = (len(window) - batch) / ((window["t_host_ns"][-1] - window["t_host_ns"][0]) / 1e9)
        assert abs(host_rate - rate) < 0.1 * rate, f"t_host_ns says {host_rate:.1f} Hz"
        assert np.all(np.diff(records["t_sensor_ns"]) == round(1e9 / rate))
        assert np.all(records["flags"] & messages.GYRO_Z_ABSENT)

        wait_until(lambda: truth.snapshot()[0]["seq"].max(initial=0) >= records["seq"][-1], 5, what="TRUTH to catch up")
        truth_records, _ = truth.snapshot()
        assert np.all(np.diff(truth_records["seq"].astype(np.int64)) == 1)
        common = np.intersect1d(records["seq"], truth_records["seq"])
        assert len(common) >= len(records) - 5
        np.testing.assert_allclose(np.linalg.norm(truth_records["q"], axis=1), 1, atol=1e-9)

        wait_until(lambda: any(s["state"] == "running" for s in statuses), 5, what="a running status report")
        status = next(s for s in reversed(statuses) if s["state"] == "running")
        assert status["service"] == "acquire" and status["device"] == device
        assert status["detail"]["source"] == "sim" and status["detail"]["rate_hz"] == rate
        assert status["detail"]["samples_published"] > 0
        assert "behind_schedule" in status["detail"]
        assert status["counters"]["samples_published"] > 0

        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=5)
        assert proc.returncode == 0, stderr
        wait_until(lambda: statuses[-1]["state"] == "stopped", 3, what="the final status report")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        raw.sub.undeclare()
        truth.sub.undeclare()
        status_sub.undeclare()


def test_record_csv_writes_counts_and_truth(tmp_path):
    path = tmp_path / "raw.csv"
    assert main(["--source", "sim", "--record-csv", str(path), "--duration", "2.5", "--rate", "100",
                 "--seed", "3", "--zero-rate-volts", "1.25,1.2"]) == 0
    lines = path.read_text().splitlines()
    assert lines[0] == "t,AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ,qw,qx,qy,qz"
    assert len(lines) == 1 + 250
    assert all(cell.lstrip("-").isdigit() for line in lines[1:] for cell in line.split(",")[1:6])
    data = csvio.read_columns(path, ["t", "AdcRx", "AdcRy", "AdcRz", "AdcGyroXZ", "AdcGyroYZ",
                                     "qw", "qx", "qy", "qz"])
    csvio.check_time(path, data["t"])
    np.testing.assert_allclose(data["t"], np.arange(250) / 100)
    np.testing.assert_allclose(np.stack([data[c] for c in ("qw", "qx", "qy", "qz")], axis=1)[0], [1, 0, 0, 0])
    # The requested zero-rate voltages show at the starting rest (noise 0.2 deg/s is ~0.1 count).
    assert abs(np.mean(data["AdcGyroXZ"]) - 1.25 * 1023 / 3.3) < 1
    assert abs(np.mean(data["AdcGyroYZ"]) - 1.2 * 1023 / 3.3) < 1
    # The same seed writes the same file.
    again = tmp_path / "again.csv"
    assert main(["--record-csv", str(again), "--duration", "2.5", "--rate", "100", "--seed", "3",
                 "--zero-rate-volts", "1.25,1.2"]) == 0
    assert again.read_text() == path.read_text()


@pytest.mark.parametrize("argv", [
    ["--record-csv", "x.csv"],  # no --duration
    ["--zero-rate-volts", "1.2"],
    ["--zero-rate-volts", "1.2,9"],
    ["--rate", "0"],
    ["--rate", "nan"],
    ["--batch", "0"],
    ["--acc-noise", "-1"],
    ["--source", "serial"],
])
def test_bad_options_are_refused(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # refused by argparse itself
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert "error" in err and err.count("\n") == 1  # one line


def test_record_csv_reports_an_unwritable_path(tmp_path):
    assert main(["--record-csv", str(tmp_path / "missing" / "raw.csv"), "--duration", "1"]) == 1
