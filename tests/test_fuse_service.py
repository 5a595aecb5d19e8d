"""The live fuse service over a real Zenoh session on loopback."""

import json
import threading
import time

import numpy as np

from conftest import start_service, stop_service, wait_until
from imubus_contract import codec, keys, messages
from imubus_contract.messages import ACC_IGNORED, ACC_SATURATED, GAP, Kind, ZERO_RATE_UNCALIBRATED

DEVICE = "fusetest"
G = 9.81


def _batch(start, n, rng):
    """n CALIBRATED samples of a device tilting slowly about X, 100 Hz."""
    b = messages.empty(Kind.CALIBRATED, n)
    k = np.arange(start, start + n)
    angle = 0.002 * k
    b["seq"] = 1000 + k
    b["t_sensor_ns"] = 5_000_000_000 + k * 10_000_000
    b["t_host_ns"] = time.time_ns() - 1_000_000
    b["acc"] = G * np.column_stack([np.zeros(n), np.sin(angle), np.cos(angle)]) + rng.normal(0, 0.1, (n, 3))
    b["gyro"] = np.column_stack([np.full(n, 0.2), np.zeros(n), np.zeros(n)])
    return b


def test_live_fusion_round_trip(rendezvous):
    s = rendezvous.session
    got, status, lock = [], [], threading.Lock()

    def on_attitude(sample):
        with lock:
            got.append(codec.decode(sample.payload.to_bytes(), expected=Kind.ATTITUDE)[1])

    subs = [s.declare_subscriber(keys.attitude(DEVICE, "starlino"), on_attitude),
            s.declare_subscriber(keys.status(DEVICE, "fuse"),
                                 lambda smp: status.append(json.loads(smp.payload.to_string())))]
    pub = s.declare_publisher(keys.calibrated(DEVICE))
    proc = start_service("imubus_fuse", rendezvous.service_args(DEVICE) + [
        "--algorithm", "starlino", "--param", "w_gyro=5", "--status-period", "0.2"])
    try:
        wait_until(lambda: pub.matching_status.matching or proc.poll() is not None, timeout=20,
                   what="the fuse service's subscriber")
        assert proc.poll() is None, proc.communicate()[1]
        rng = np.random.default_rng(0)
        sent = [_batch(0, 40, rng), _batch(40, 25, rng)]
        sent[0]["flags"][5] = ACC_SATURATED
        sent[0]["acc"][5] = [500.0, 0, 0]
        sent[1]["flags"][0] = GAP | ZERO_RATE_UNCALIBRATED
        sent[1]["acc"][3] = [np.nan, 0, 0]
        pub.put(codec.encode(Kind.CALIBRATED, sent[0]))
        pub.put(b"not an imubus message")
        pub.put(codec.encode(Kind.RAW, messages.empty(Kind.RAW, 2)))
        pub.put(codec.encode(Kind.CALIBRATED, sent[1]))
        wait_until(lambda: len(got) >= 2, timeout=10, what="two attitude batches")
        for src, att in zip(sent, got):
            assert len(att) == len(src)
            for field in ("seq", "t_sensor_ns", "t_host_ns"):
                assert np.array_equal(att[field], src[field]), field
            assert np.allclose(np.linalg.norm(att["q"], axis=1), 1, atol=1e-9)
            assert np.allclose(np.linalg.norm(att["rest"], axis=1), 1, atol=1e-9)
            for field in att.dtype.names:
                assert np.all(np.isfinite(att[field])), field
        first, second = got
        assert first["flags"][5] & ACC_SATURATED and first["flags"][5] & ACC_IGNORED
        assert abs(first["rest"][5] @ [1, 0, 0]) < 0.05  # the saturated reading did not pull it
        assert second["flags"][0] & GAP and second["flags"][0] & ZERO_RATE_UNCALIBRATED
        assert second["flags"][3] & messages.INPUT_REJECTED
        np.testing.assert_array_equal(second["rest"][3], second["rest"][2])
        # The estimate follows the tilt (0.002 rad per sample about X).
        angle = 0.002 * 64
        assert np.degrees(np.arccos(second["rest"][-1] @ [0, np.sin(angle), np.cos(angle)])) < 3

        def counted():
            last = status[-1] if status else {}
            c = last.get("counters", {})
            return c.get("dropped_decode") == 2 and c.get("samples") == 65 and last
        report = wait_until(counted, timeout=10, what="a status report counting the bad payloads")
        detail = report["detail"]["algorithms"]["starlino"]
        assert report["detail"]["algorithm"] == "starlino"
        assert detail["params"]["w_gyro"] == 5.0 and detail["rejected"]["acc_nonfinite"] == 1
        assert report["state"] == "running" and "latency_ms" in [k for r in status for k in r]
    finally:
        code, _, err = stop_service(proc)
        for sub in subs:
            sub.undeclare()
        pub.undeclare()
    assert code == 0, err
    assert "Traceback" not in err
