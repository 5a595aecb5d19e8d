"""`imubus eval` on MCAP: an imubus recording with truth, and a ROS 2 bag with an IMU and a mocap topic,
score as the CSV files holding the same samples do."""

import json
import shutil

import numpy as np
import pytest

from bag_helpers import Bag, broad_bag, imu_message
from conftest import SHARED_DATA
from imubus.cli import main
from imubus.evaluate import loaders
from imubus_acquire.record import record_csv
from imubus_acquire.sim import Simulator
from imubus_calibrate import offline
from imubus_calibrate.profiles import profiles
from imubus_calibrate.stillness import StillLimits
from imubus_contract import codec, messages, recording, ros2
from imubus_contract.messages import RESTART, Kind

BROAD = SHARED_DATA / "broad" / "02_undisturbed_slow_rotation_B.csv"
T0 = 1_765_526_400_000_000_000


def _eval(argv, capsys, out):
    code = main(["eval", "--algorithm", "vqf", "--out", str(out), *map(str, argv)])
    _, err = capsys.readouterr()
    results = json.loads((out / "results.json").read_text())["results"] if code == 0 else None
    return code, err, results


def _sim_mcap(path, seconds=9.0, rate=200.0, stream="raw"):
    """The simulator's samples (as record_csv makes them) in an imubus recording, raw or calibrated, with truth."""
    sim = Simulator(rate, seed=1)
    raw, truth = sim.next_batch(int(seconds * rate), 0)
    raw["t_host_ns"] = truth["t_host_ns"] = T0 + raw["t_sensor_ns"]
    raw["flags"][0] |= RESTART
    if stream == "calibrated":
        data, _ = offline.calibrate_counts(raw["t_sensor_ns"] / 1e9, raw["counts"].astype(np.int64),
                                           profiles["acc_gyro"], StillLimits(window_s=2.0))
        data["t_host_ns"] = raw["t_host_ns"]
        kind, key = Kind.CALIBRATED, "imu/sim/calibrated"
    else:
        data, kind, key = raw, Kind.RAW, "imu/sim/raw"
    w = recording.RecordingWriter(path)
    w.add("imu/sim/status/acquire", b'{"service": "acquire", "detail": {"source": "sim"}}', T0, is_json=True)
    for k in range(0, len(data), 10):  # in batches, as on the bus
        w.add(key, codec.encode(kind, data[k:k + 10]), T0 + k)
        w.add("imu/sim/truth", codec.encode(Kind.TRUTH, truth[k:k + 10]), T0 + k)
    w.close()
    return path


@pytest.mark.parametrize("stream", ["raw", "calibrated"])
def test_an_imubus_recording_scores_as_the_raw_csv_of_the_same_samples(tmp_path, capsys, stream):
    csv = tmp_path / "sim.csv"
    record_csv(Simulator(200.0, seed=1), csv, 9.0)
    mcap = _sim_mcap(tmp_path / "sim.mcap", stream=stream)
    rec = loaders.load(mcap)
    assert rec.kind == ("mcap raw" if stream == "raw" else "mcap") and rec.bias_true is not None  # the simulator's
    code, err, results = _eval([csv, mcap], capsys, tmp_path / "out")
    assert code == 0, err
    a, b = results["sim"]["vqf"], results["sim~2"]["vqf"]
    for part in ("motion", "overall"):
        # The CSV holds the truth to 9 digits, the recording exactly.
        assert a[part]["rmse_deg"] == pytest.approx(b[part]["rmse_deg"], abs=1e-5) and a[part]["n"] == b[part]["n"]


@pytest.mark.skipif(not BROAD.exists(), reason="the shared BROAD trials are not here")
def test_a_ros2_bag_of_a_broad_trial_scores_as_its_csv(tmp_path, capsys):
    bag, _ = broad_bag(BROAD, tmp_path / "bag.mcap")
    from_csv, from_bag = loaders.load(BROAD), loaders.load(bag)
    assert from_bag.kind == "ros2 bag" and "matched by header stamp" in from_bag.calibration
    np.testing.assert_allclose(from_bag.t, from_csv.t, rtol=0, atol=1e-9)
    assert np.array_equal(from_bag.gyro, from_csv.gyro) and np.array_equal(from_bag.acc, from_csv.acc)
    np.testing.assert_array_equal(np.isnan(from_bag.q_true), np.isnan(from_csv.q_true))  # lost markers stay lost
    np.testing.assert_allclose(from_bag.q_true, from_csv.q_true, atol=1e-12)
    # As a rosbag2 directory, through the command line; the bag has no moving column, so the overall error.
    bagdir = tmp_path / "trial"
    bagdir.mkdir()
    shutil.copy(bag, bagdir / "trial_0.mcap")
    code, err, results = _eval([BROAD, bagdir], capsys, tmp_path / "out")
    assert code == 0, err
    a, b = results[BROAD.stem]["vqf"]["overall"], results["trial"]["vqf"]["overall"]
    print(f"overall RMSE: CSV {a['rmse_deg']:.9f}°, ROS 2 bag {b['rmse_deg']:.9f}°")
    assert a["rmse_deg"] == pytest.approx(b["rmse_deg"], abs=1e-9) and a["n"] == b["n"]


def test_mcap_without_truth_is_refused_in_one_line(tmp_path, capsys):
    bag = Bag(tmp_path / "imu_only.mcap")
    for i in range(10):
        t = T0 + i * 5_000_000
        bag.write("/imu", ros2.IMU, imu_message(t, [0, 0, 0], [0, 0, 9.81]), t)
    bag.close()
    code, err, _ = _eval([bag.path], capsys, tmp_path / "o")
    assert code == 2 and "no ground-truth orientation topic" in err and len(err.strip().splitlines()) == 1, err
    w = recording.RecordingWriter(tmp_path / "no_truth.mcap")
    w.add("imu/d/raw", codec.encode(Kind.RAW, messages.empty(Kind.RAW, 3)), T0)
    w.close()
    code, err, _ = _eval([tmp_path / "no_truth.mcap"], capsys, tmp_path / "o")
    assert code == 2 and "no ground truth" in err, err
