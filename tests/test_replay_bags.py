"""ROS 2 bags replayed into fuse: a BROAD trial written as a bag gives, through the live vqf, the error
imubus eval gives on the trial's CSV; and a bag that cannot be replayed is one line and exit 2, while a
torn one is replayed up to its damage and the rest reported."""

import json
import subprocess
import sys

import numpy as np
import pytest

from bag_helpers import STAMP_T0, Bag, broad_bag, imu_message, pose_message, write_imu_bag
from bus_recorder import BusRecorder
from conftest import SHARED_DATA, start_service, stop_service, wait_until
from imubus_contract import bags, keys, ros2

ACQUIRE = [sys.executable, "-m", "imubus_acquire", "--source", "replay"]
BROAD = SHARED_DATA / "broad" / "02_undisturbed_slow_rotation_B.csv"


def _run(args, rendezvous=None, timeout=60):
    extra = rendezvous.service_args("bags") if rendezvous else ["--zenoh-connect", "none",
                                                                  "--zenoh-listen", "tcp/127.0.0.1:0"]
    return subprocess.run([*ACQUIRE, *args, *extra, "--wait-subscriber", "0"], capture_output=True, text=True,
                          timeout=timeout)


def _imu_bag(path, n=50, topics=("/imu/data",)):
    bag = Bag(path)
    for i in range(n):
        t = STAMP_T0 + i * 5_000_000
        for topic in topics:
            bag.write(topic, ros2.IMU, imu_message(t, [0, 0, 0], [0, 0, 9.81]), t)
        bag.write("/mocap/pose", "geometry_msgs/msg/PoseStamped", pose_message(t, [1, 0, 0, 0]), t)
    bag.close()
    return bag.path


@pytest.mark.parametrize("case, needle", [
    ("not_mcap", "not an MCAP file"),
    ("no_imu", "no IMU topic (sensor_msgs/msg/Imu); it has /mocap/pose (geometry_msgs/msg/PoseStamped"),
    ("wrong_type", "topic /mocap/pose holds geometry_msgs/msg/PoseStamped, not sensor_msgs/msg/Imu"),
    ("several", "several IMU topics (/imu/a, /imu/b); choose one with --topic"),
    ("torn_at_start", "no IMU topic"),
    ("raw_of_a_bag", "use --streams calibrated"),
    ("missing", "no such file"),
])
def test_a_bag_that_cannot_be_replayed_is_one_line_and_exit_2(tmp_path, case, needle):
    path, extra = tmp_path / "b.mcap", []
    if case == "not_mcap":
        path.write_text("t,ax,ay,az\n0,0,0,1\n")
    elif case == "no_imu":
        bag = Bag(path)
        bag.write("/mocap/pose", "geometry_msgs/msg/PoseStamped", pose_message(STAMP_T0, [1, 0, 0, 0]), STAMP_T0)
        bag.close()
    elif case == "wrong_type":
        _imu_bag(path)
        extra = ["--topic", "/mocap/pose"]
    elif case == "several":
        _imu_bag(path, topics=("/imu/a", "/imu/b"))
    elif case == "torn_at_start":
        whole = _imu_bag(tmp_path / "whole.mcap")
        path.write_bytes(whole.read_bytes()[:40])  # the header and a little: not one record whole
    elif case == "raw_of_a_bag":
        _imu_bag(path)
        extra = ["--streams", "raw"]
    run = _run(["--input", str(path), *extra])
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2, run.stderr
    assert len(lines) == 1 and needle in lines[0], run.stderr
    assert "Traceback" not in run.stderr


@pytest.mark.parametrize("damage", ["torn", "corrupt"])
def test_a_damaged_bag_is_replayed_up_to_the_damage_and_the_rest_reported(rendezvous, tmp_path, damage):
    n = 3000
    t = STAMP_T0 + np.arange(n) * 2_000_000
    rng = np.random.default_rng(5)  # noise, so the chunks do not compress to nothing
    whole = write_imu_bag(tmp_path / "whole.mcap", t, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                          chunk_size=20_000)
    data = bytearray(whole.read_bytes())
    path = tmp_path / f"{damage}.mcap"
    if damage == "torn":
        path.write_bytes(bytes(data[: len(data) // 2]))  # as a recorder killed midway leaves it
    else:
        middle = len(data) // 3  # inside the data, before the summary at the end
        data[middle:middle + 2000] = bytes(2000)  # a damaged block, longer than the records between chunks
        path.write_bytes(bytes(data))
    readable, report = bags.read_imu(path, bags.choose(bags.survey(path), (bags.IMU,)))
    assert 0 < len(readable) < n and report.problem
    rec = BusRecorder(rendezvous.session, "bags", tmp_path / "out.mcap")
    try:
        run = _run(["--input", str(path), "--speed", "max", "--batch", "10"], rendezvous)
    finally:
        rec.close()
    assert run.returncode == 0, run.stderr[-3000:]
    assert ("ends early" if damage == "torn" else "damaged after") in run.stderr, run.stderr[-3000:]
    got = rec.records(keys.calibrated("bags"))
    assert got["seq"].tolist() == readable.index.tolist()
    assert np.array_equal(got["t_sensor_ns"], readable.stamp_ns)


@pytest.mark.skipif(not BROAD.exists(), reason="the shared BROAD trials are not here")
def test_a_broad_trial_as_a_ros2_bag_gives_through_live_vqf_the_error_eval_gives_on_its_csv(rendezvous, tmp_path):
    from imubus.evaluate import loaders, metrics

    bag, d = broad_bag(BROAD, tmp_path / "trial.mcap")
    n = len(d["t"])
    # imubus eval on the CSV, as a user runs it.
    out = tmp_path / "eval-csv"
    run = subprocess.run([sys.executable, "-m", "imubus", "eval", "--algorithm", "vqf", str(BROAD), "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    expected = json.loads((out / "results.json").read_text())
    scores = next(iter(expected["results"][BROAD.stem].values()))
    # The bag through the live pipeline: replay -> fuse (vqf) -> the attitude stream.
    device = "broad"
    rec = BusRecorder(rendezvous.session, device, tmp_path / "att.mcap")
    common = rendezvous.service_args(device) + ["--status-period", "0.2"]
    seen = []
    status_sub = rendezvous.session.declare_subscriber(keys.status(device, "fuse"), seen.append)
    fuse = start_service("imubus_fuse", common + ["--algorithm", "vqf"])
    try:
        wait_until(lambda: seen, 30, what="fuse")
        acquire = start_service("imubus_acquire", common + ["--source", "replay", "--input", str(bag), "--speed",
                                                            "max", "--batch", "20"])
        acquire.wait(240)
        code, _, err = stop_service(acquire)
        assert code == 0, err[-3000:]
        wait_until(lambda: rec.count(keys.attitude(device, "vqf")) >= n, 30,
                   what=f"vqf to fuse the whole trial ({rec.count(keys.attitude(device, 'vqf'))} of {n})")
    finally:
        stop_service(fuse)
        status_sub.undeclare()
        rec.close()
    att = rec.records(keys.attitude(device, "vqf"))
    assert att["seq"].tolist() == list(range(n))
    assert np.array_equal(att["t_sensor_ns"], STAMP_T0 + np.round(d["t"] * 1e9).astype(np.int64))
    truth = loaders.load(BROAD)
    err_deg = metrics.inclination_error_deg(att["rest"], truth.q_true)
    live = {"motion": metrics.summary(err_deg, truth.moving & truth.has_truth),
            "overall": metrics.summary(err_deg, truth.has_truth)}
    for part in ("motion", "overall"):
        print(f"{part}: live vqf from the bag {live[part]['rmse_deg']:.9f}°, imubus eval on the CSV "
              f"{scores[part]['rmse_deg']:.9f}° (difference {live[part]['rmse_deg'] - scores[part]['rmse_deg']:.1e}°)")
        assert live[part]["rmse_deg"] == pytest.approx(scores[part]["rmse_deg"], abs=1e-6)
        assert live[part]["n"] == scores[part]["n"]


def test_a_bag_whose_imu_messages_all_lack_a_field_is_refused(tmp_path):
    bag = Bag(tmp_path / "b.mcap")
    for i in range(20):
        t = STAMP_T0 + i * 5_000_000
        bag.write("/imu", ros2.IMU, imu_message(t, [0, 0, 0], [0, 0, 9.81], no_gyro=True), t)
    bag.close()
    run = _run(["--input", str(bag.path)])
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().endswith("no usable sample: 20 messages on /imu, 0 kept; skipped: 20 "
                                       "no_angular_velocity (see --help)"), run.stderr
