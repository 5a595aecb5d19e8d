"""End to end on a serial port: `imubus up --source serial --format auto` against the virtual device."""

import subprocess
import sys
import threading

import numpy as np
import zenoh

from conftest import free_port, peer_config, stop_service
from imubus_contract import codec, keys
from imubus_contract.messages import Kind
from imubus_fuse.cli import DEFAULT_ALGORITHM

DEVICE = "serial-e2e"
RUN_S = 8.0


def test_up_runs_the_pipeline_on_a_serial_device(tmp_path):
    link = tmp_path / "imu"
    vdev = subprocess.Popen([sys.executable, "-m", "imubus_acquire.vdev", "--format", "frame", "--link", str(link),
                             "--rate", "200"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    port = free_port()
    session = zenoh.open(peer_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]))
    attitude, lock = [], threading.Lock()

    def on_attitude(sample):
        _, batch = codec.decode(sample.payload.to_bytes(), expected=Kind.ATTITUDE)
        with lock:
            attitude.append(batch)

    sub = session.declare_subscriber(keys.attitude(DEVICE, DEFAULT_ALGORITHM), on_attitude)
    try:
        assert vdev.stdout.readline().strip() == f"port: {link}"
        proc = subprocess.run(
            [sys.executable, "-m", "imubus", "up", "--source", "serial", "--port", str(link), "--format", "auto",
             "--device", DEVICE, "--zenoh-port", str(port), "--duration", str(RUN_S), "--viz", "none",
             "--print-period", "0"], capture_output=True, text=True, timeout=RUN_S + 60)
    finally:
        sub.undeclare()
        session.close()
        code, _, vdev_err = stop_service(vdev)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "all 3 services stopped cleanly" in proc.stdout
    assert "format auto chose frame" in proc.stderr
    assert code == 0, vdev_err
    records = np.concatenate(attitude)
    assert len(records) > 0.5 * RUN_S * 200, f"only {len(records)} attitude samples"
    assert np.all(np.diff(records["seq"].astype(np.int64)) == 1)
    assert np.all(np.isfinite(records["q"])) and np.allclose(np.linalg.norm(records["q"], axis=1), 1, atol=1e-9)
