"""ROS 2 bags in: topics chosen or refused with one clear line, samples read as ROS wrote them, a torn bag
read up to its damage, and ground truth matched to the IMU by time."""

import numpy as np
import pytest

from bag_helpers import STAMP_T0, Bag, imu_message, pose_message, write_imu_bag
from imubus_contract import bags, ros2

N = 500
PERIOD_NS = 2_000_000  # 500 Hz


def _samples(n=N):
    rng = np.random.default_rng(3)
    t = STAMP_T0 + np.arange(n, dtype=np.int64) * PERIOD_NS
    return t, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0, 0, 9.81]


def _truth(n=N):
    q = np.random.default_rng(4).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_an_imu_topic_is_read_as_written(tmp_path):
    t, gyro, acc = _samples()
    path = write_imu_bag(tmp_path / "b.mcap", t, gyro, acc, _truth())
    found = bags.survey(path)
    assert found.complete and found.topics["/imu/data"].messages == N
    topic = bags.choose(found, (bags.IMU,))
    assert topic.name == "/imu/data"
    samples, report = bags.read_imu(path, topic)
    assert report.kept == N and not report.skipped and not report.problem
    assert np.array_equal(samples.stamp_ns, t) and np.array_equal(samples.index, np.arange(N))
    assert np.array_equal(samples.gyro, gyro) and np.array_equal(samples.acc, acc)


def test_the_orientation_topic_matches_the_imu_by_time(tmp_path):
    t, gyro, acc = _samples()
    q = _truth()
    q[100:103] = np.nan  # the tracker lost the body: no messages there
    path = write_imu_bag(tmp_path / "b.mcap", t, gyro, acc, q)
    topic = bags.choose(bags.survey(path), bags.ORIENTATION_TYPES, what="orientation")
    tt, tq, report = bags.read_orientation(path, topic)
    assert report.kept == N - 3 and len(tt) == N - 3
    matched = bags.match_orientation(t, tt, tq)
    ok = np.all(np.isfinite(matched), axis=1)
    assert np.array_equal(ok, np.all(np.isfinite(q), axis=1))  # a gap of 4 intervals is not bridged
    assert np.allclose(matched[ok], q[ok])
    # Between two truth samples: their slerp, and at the midpoint of a rotation, half of it.
    half = bags.match_orientation(t[:1] + PERIOD_NS // 2, t[:2], np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 1]]))
    assert np.allclose(half, [[np.sqrt(0.5), 0, 0, np.sqrt(0.5)]])


def test_unusable_imu_messages_are_skipped_and_counted(tmp_path):
    bag = Bag(tmp_path / "b.mcap")
    t, gyro, acc = _samples(8)
    kinds = {2: dict(no_gyro=True), 3: dict(no_acc=True)}
    for i in range(8):
        stamp = int(t[5]) if i == 6 else int(t[i])  # 6 goes back in time
        g = [np.nan, 0, 0] if i == 4 else gyro[i]
        bag.write("/imu", ros2.IMU, imu_message(stamp, g, acc[i], **kinds.get(i, {})), stamp)
    bag.close()
    samples, report = bags.read_imu(bag.path, bags.choose(bags.survey(bag.path), (bags.IMU,)))
    assert samples.index.tolist() == [0, 1, 5, 7]  # the topic's message numbers, holes where skipped
    assert dict(report.skipped) == {"no_angular_velocity": 1, "no_linear_acceleration": 1, "non_finite": 1,
                                    "stamp_not_increasing": 1}
    assert "8 messages on /imu, 4 kept" in report.describe()


def test_topics_are_chosen_or_refused_in_one_line(tmp_path):
    t, gyro, acc = _samples(5)
    bag = Bag(tmp_path / "two.mcap")
    for i in range(5):
        bag.write("/imu/a", ros2.IMU, imu_message(int(t[i]), gyro[i], acc[i]), int(t[i]))
        bag.write("/imu/b", ros2.IMU, imu_message(int(t[i]), gyro[i], acc[i]), int(t[i]))
        bag.write("/pose", "geometry_msgs/msg/PoseStamped", pose_message(int(t[i]), [1, 0, 0, 0]), int(t[i]))
    bag.close()
    found = bags.survey(bag.path)
    with pytest.raises(bags.BagError, match=r"several IMU topics \(/imu/a, /imu/b\); choose one with --topic"):
        bags.choose(found, (bags.IMU,))
    assert bags.choose(found, (bags.IMU,), "/imu/b").name == "/imu/b"
    with pytest.raises(bags.BagError, match="topic /pose holds geometry_msgs/msg/PoseStamped, not sensor_msgs/msg/Imu"):
        bags.choose(found, (bags.IMU,), "/pose")
    with pytest.raises(bags.BagError, match="no topic /nope; it has /imu/a"):
        bags.choose(found, (bags.IMU,), "/nope")
    only_pose = Bag(tmp_path / "pose.mcap")
    only_pose.write("/pose", "geometry_msgs/msg/PoseStamped", pose_message(int(t[0]), [1, 0, 0, 0]), int(t[0]))
    only_pose.close()
    with pytest.raises(bags.BagError, match=r"no IMU topic \(sensor_msgs/msg/Imu\); it has /pose"):
        bags.choose(bags.survey(only_pose.path), (bags.IMU,))


def test_what_is_not_an_mcap_bag_is_refused(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(bags.BagError, match="not an MCAP file"):
        bags.survey(text)
    db3 = tmp_path / "old.db3"
    db3.write_bytes(b"SQLite format 3\0" + bytes(100))
    with pytest.raises(bags.BagError, match="ros2 bag convert"):
        bags.survey(db3)
    with pytest.raises(bags.BagError, match="no such file"):
        bags.survey(tmp_path / "missing.mcap")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(bags.BagError, match="without .mcap files"):
        bags.survey(tmp_path / "empty_dir")


def test_a_torn_bag_gives_what_was_written_before_the_damage(tmp_path):
    t, gyro, acc = _samples(2000)
    whole = write_imu_bag(tmp_path / "b.mcap", t, gyro, acc, chunk_size=16_000)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(whole.read_bytes()[: int(whole.stat().st_size * 0.6)])
    found = bags.survey(torn)  # no summary: read through
    assert not found.complete and "ends early" in found.problem
    samples, report = bags.read_imu(torn, bags.choose(found, (bags.IMU,)))
    assert 0 < len(samples) < 2000 and "ends early" in report.problem
    assert np.array_equal(samples.stamp_ns, t[:len(samples)])


def test_a_rosbag2_directory_reads_its_splits_in_order(tmp_path):
    t, gyro, acc = _samples(30)
    bagdir = tmp_path / "run"
    bagdir.mkdir()
    (bagdir / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    for k, part in enumerate((slice(0, 10), slice(10, 20), slice(20, 30))):
        write_imu_bag(bagdir / f"run_{k if k != 2 else 10}.mcap", t[part], gyro[part], acc[part])  # _10 after _2
    found = bags.survey(bagdir)
    assert [f.name for f in found.files] == ["run_0.mcap", "run_1.mcap", "run_10.mcap"]
    assert found.topics["/imu/data"].messages == 30
    samples, _ = bags.read_imu(bagdir, bags.choose(found, (bags.IMU,)))
    assert np.array_equal(samples.stamp_ns, t)
