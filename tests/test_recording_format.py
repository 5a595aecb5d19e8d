"""The recording format: payloads stored byte for byte, ROS 2 Imu mirrors as rosbag2 would write them,
and a file whose writer died read up to its last complete chunk."""

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from imubus_contract import codec, messages, recording, ros2
from imubus_contract.messages import Kind


def _batch(kind, seqs, t0=1_765_526_400_000_000_000):
    b = messages.empty(kind, len(seqs))
    b["seq"] = seqs
    b["t_sensor_ns"] = np.asarray(seqs) * 5_000_000
    b["t_host_ns"] = t0 + b["t_sensor_ns"]
    return b


@pytest.mark.parametrize("frame_id", ["imu0", "a", "abcdefgh", "robot_imu-1.2"])
def test_imu_mirrors_are_the_bytes_mcap_ros2_writes(frame_id):
    rng = np.random.default_rng(1)
    gyro, acc, q = rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), rng.normal(size=(3, 4))
    stamps = np.array([1_765_526_400_123_456_789, 5, 2_000_000_001])
    ours = ros2.encode_imu(frame_id, stamps, gyro, acc, q)
    encode = serialize_dynamic(ros2.IMU, ros2.IMU_MSGDEF)[ros2.IMU]
    decode = generate_dynamic(ros2.IMU, ros2.IMU_MSGDEF)[ros2.IMU]
    for i, msg in enumerate(ours):
        sec, nsec = divmod(int(stamps[i]), 10**9)
        expected = encode({"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id},
                           "orientation": dict(zip("xyzw", q[i, [1, 2, 3, 0]])), "orientation_covariance": [0.0] * 9,
                           "angular_velocity": dict(zip("xyz", gyro[i])), "angular_velocity_covariance": [0.0] * 9,
                           "linear_acceleration": dict(zip("xyz", acc[i])),
                           "linear_acceleration_covariance": [0.0] * 9})
        assert msg == bytes(expected)
        assert decode(msg).header.frame_id == frame_id
    unknown = decode(ros2.encode_imu(frame_id, stamps[:1], gyro[:1], acc[:1])[0])
    assert unknown.orientation_covariance[0] == -1.0  # REP-145: no orientation in this message


def test_payloads_come_back_byte_for_byte_with_their_mirrors(tmp_path):
    path = tmp_path / "r.mcap"
    w = recording.RecordingWriter(path)
    sent = []
    for start in range(0, 30, 10):
        for key, kind in (("imu/d/raw", Kind.RAW), ("imu/d/calibrated", Kind.CALIBRATED),
                          ("imu/d/attitude/vqf", Kind.ATTITUDE)):
            payload = codec.encode(kind, _batch(kind, np.arange(start, start + 10)))
            w.add(key, payload, 1_000 + start)
            sent.append((key, payload))
    w.add("imu/d/status/fuse", b'{"service": "fuse"}', 2_000, is_json=True)
    w.close()
    reading = recording.Reading(str(path))
    entries = list(recording.read(path, reading))
    assert reading.complete and not reading.problem
    ours = [(e.topic, e.data) for e in entries if e.encoding == recording.IMUBUS_ENCODING]
    assert ours == sent
    assert {e.schema for e in entries if e.encoding == recording.IMUBUS_ENCODING} == {
        "imubus/v1/RAW", "imubus/v1/CALIBRATED", "imubus/v1/ATTITUDE"}
    first = next(e for e in entries if e.topic == "imu/d/calibrated")
    assert first.publish_time_ns == 1_765_526_400_000_000_000 and first.log_time_ns == 1_000
    mirrors = [e for e in entries if e.encoding == recording.CDR]
    assert {e.topic for e in mirrors} == {"/d/calibrated", "/d/attitude/vqf"}
    assert len(mirrors) == 60 and all(e.schema == ros2.IMU for e in mirrors)
    assert any(e.encoding == recording.JSON and e.data == b'{"service": "fuse"}' for e in entries)


def test_a_file_whose_writer_died_reads_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "r.mcap"
    w = recording.RecordingWriter(path, ros2_mirrors=False)
    sizes = []
    for start in range(0, 100, 10):
        w.add("imu/d/raw", codec.encode(Kind.RAW, _batch(Kind.RAW, np.arange(start, start + 10))), start)
        w.flush()  # as the time bound does
        sizes.append(w.bytes_written)
    torn = tmp_path / "torn.mcap"  # no close(), as after a SIGKILL, and the last chunk torn in half:
    torn.write_bytes(path.read_bytes()[:(sizes[-2] + sizes[-1]) // 2])
    reading = recording.Reading(str(torn))
    seqs = [int(s) for e in recording.read(torn, reading) for s in recording.decode(e)[1]["seq"]]
    assert not reading.complete and "ends early" in reading.problem
    assert seqs == list(range(90))  # every complete chunk


def test_a_file_that_is_not_mcap_is_refused(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a recording at all")
    with pytest.raises(Exception, match="not an MCAP file"):
        list(recording.read(bad))
