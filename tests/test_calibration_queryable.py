"""The calibrate service's queryables over a real Zenoh session: the calibration in force, a new zero rate."""

import numpy as np

from imubus_calibrate.calibration import Calibration
from imubus_contract import keys, messages
from test_calibrate_service import Harness

ACCEL_OFFSET_G = (0.01, -0.02, 0.005)


def loaded_calibration(tmp_path) -> tuple[Calibration, str]:
    """A 6-position accelerometer calibration with a gyro zero, saved where the service will load it."""
    cal = Calibration.new("acc_gyro", "bench", ["accel-6pos", "zero-rate"], gyro_zero=(1.2452, 1.2298),
                          gyro_slots=(3, 4), accel_offset_g=ACCEL_OFFSET_G, residual_g=[0.001] * 6)
    return cal, str(cal.save(tmp_path / "bench.toml"))


def test_the_calibration_queryable_answers_with_the_loaded_file(rendezvous, tmp_path):
    cal, path = loaded_calibration(tmp_path)
    h = Harness(rendezvous, tmp_path / "saved", "--calibration", path, "--skip-zero-rate")
    try:
        reply, encoding = h.query(keys.calibration(h.device))
        h.feed(5.0)
        after, _ = h.query(keys.calibration(h.device))
        # A wildcard query reads the zero-rate state but does not start a measurement.
        zero_rate, _ = h.query(f"imu/{h.device}/calibration/*")
        status = h.wait_detail(lambda d: True, "a status report")
    finally:
        err = h.stop()
    assert encoding.startswith("application/json")
    assert reply["id"] == cal.id and reply["bus_id"] == cal.bus_id
    assert reply["board"] == "acc_gyro" and reply["methods"] == ["accel-6pos", "zero-rate"]
    assert Calibration.from_toml(reply["calibration"]) == cal
    assert reply["zero_rate"] == "skipped"
    assert reply["bias_tracking"] == "moving" and reply["bias_dps"] == [0.0, 0.0, 0.0]
    assert after["bias_tracking"] == "tracking" and after["bias_dps"] != [0.0, 0.0, 0.0]
    np.testing.assert_allclose(after["bias_dps"], status["bias_dps"], atol=1e-4)
    assert zero_rate["state"] == "skipped" and status["zero_rate"] == "skipped"
    assert np.all(h.samples()["calibration_id"] == cal.bus_id)
    assert "measuring gyro zero rate" not in err


def test_the_zero_rate_queryable_makes_a_new_calibration(rendezvous, tmp_path):
    cal, path = loaded_calibration(tmp_path)
    save_dir = tmp_path / "saved"
    h = Harness(rendezvous, save_dir, "--calibration", path, "--skip-zero-rate", "--zero-rate-window", "0.5")
    try:
        h.feed(1.0)
        reply, encoding = h.query(keys.calibration_zero_rate(h.device))
        assert reply == {"state": "measuring", "window_s": 0.5, "elapsed_s": 0.0}
        assert encoding.startswith("application/json")
        h.feed(0.2)
        # A query while measuring replies the measurement's state; it does not restart it.
        again, _ = h.query(keys.calibration_zero_rate(h.device))
        assert again["state"] == "measuring" and again["elapsed_s"] > 0.1
        during, _ = h.query(keys.calibration(h.device))
        assert during["zero_rate"] == "measuring" and during["bias_tracking"] == "paused"
        h.feed(1.0)
        detail = h.wait_detail(lambda d: d["zero_rate"] == "calibrated", "the new zero rate")
        new, _ = h.query(keys.calibration(h.device))
        done, _ = h.query(f"imu/{h.device}/calibration/*")  # reads only
    finally:
        err = h.stop()
    out = h.samples()
    ids = out["calibration_id"]
    assert ids[0] == cal.bus_id
    first_new = int(np.argmax(ids != cal.bus_id))
    assert first_new > 100 and np.all(ids[first_new:] == ids[-1]) and ids[-1] != 0
    assert not np.any(out["flags"] & messages.ZERO_RATE_UNCALIBRATED)
    # The new calibration: the loaded one with the measured gyro zero, saved and loadable.
    (saved,) = save_dir.glob("*.toml")
    loaded = Calibration.load(saved)
    assert loaded.bus_id == ids[-1] == new["bus_id"] == detail["calibration_id"]
    assert saved.name == f"{h.device}-{loaded.id}.toml" and new["id"] == loaded.id
    assert loaded.methods == ("accel-6pos", "zero-rate") and loaded.accel == cal.accel
    np.testing.assert_allclose(loaded.gyro.zero, (1.245, 1.23), atol=0.002)
    assert new["zero_rate"] == "calibrated" and done["state"] == "calibrated"
    assert f"replacing {cal.id}" in err and f"saved calibration {loaded.id} to {saved}" in err
