"""The recording format: payloads stored byte for byte, ROS 2 Imu mirrors as rosbag2 would write them,
and a file whose writer died read up to its last complete chunk."""

import time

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


def _pipeline_payloads(n_batches=40, batch=10, algorithms=("vqf", "starlino")):
    """(key, payload) of a device's streams, batch by batch, as a pipeline publishes them."""
    out = []
    for start in range(0, n_batches * batch, batch):
        seqs = np.arange(start, start + batch)
        out.append(("imu/d/raw", codec.encode(Kind.RAW, _batch(Kind.RAW, seqs))))
        cal = _batch(Kind.CALIBRATED, seqs)
        cal["acc"], cal["gyro"] = np.random.default_rng(start).normal(size=(2, batch, 3))
        out.append(("imu/d/calibrated", codec.encode(Kind.CALIBRATED, cal)))
        for a in algorithms:
            att = _batch(Kind.ATTITUDE, seqs)
            att["q"] = [1, 0, 0, 0]
            out.append((f"imu/d/attitude/{a}", codec.encode(Kind.ATTITUDE, att)))
    return out


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_fast_path_writes_the_very_bytes_mcap_writes(tmp_path, compression):
    files = []
    for fast in (True, False):
        path = tmp_path / f"{fast}.mcap"
        w = recording.RecordingWriter(path, compression=compression, flush_s=1e9)
        if not fast:
            w._bulk = None  # mcap's own add_message for every message
        for i, (key, payload) in enumerate(_pipeline_payloads(n_batches=400)):  # several chunks
            w.add(key, payload, 1_000_000 + i)
        w.close()
        files.append(path.read_bytes())
    assert files[0] == files[1]


def test_attitude_mirrors_carry_the_rates_of_their_calibrated_samples(tmp_path):
    path = tmp_path / "r.mcap"
    w = recording.RecordingWriter(path)
    payloads = _pipeline_payloads(n_batches=3, algorithms=("vqf",))
    for i, (key, payload) in enumerate(payloads):
        w.add(key, payload, i)
    w.add("imu/d/attitude/vqf", codec.encode(Kind.ATTITUDE, _batch(Kind.ATTITUDE, np.arange(500, 505))), 99)
    w.close()
    decode = generate_dynamic(ros2.IMU, ros2.IMU_MSGDEF)[ros2.IMU]
    entries = list(recording.read(path))
    cal = np.concatenate([codec.decode(p)[1] for k, p in payloads if k == "imu/d/calibrated"])
    att = [decode(e.data) for e in entries if e.topic == "/d/attitude/vqf"]
    assert len(att) == 35
    for msg, rec in zip(att, cal):
        assert [msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z] == rec["gyro"].tolist()
        assert [msg.linear_acceleration.z] == [rec["acc"][2]]
        assert msg.angular_velocity_covariance[0] == 0.0 and msg.orientation.w == 1.0
    unmatched = att[-1]  # seqs whose calibrated samples were never recorded: rates unknown, said so
    assert unmatched.angular_velocity_covariance[0] == -1.0 and unmatched.linear_acceleration_covariance[0] == -1.0


def test_other_payloads_are_kept_under_their_own_encoding(tmp_path):
    path = tmp_path / "r.mcap"
    w = recording.RecordingWriter(path)
    w.add_other("robot/odom", b"\x00\x01binary", 10, "zenoh/bytes")
    w.add_other("imu/d/raw", b"IMUB not really", 11, "zenoh/bytes")  # next to the imubus channel of that key
    w.add("imu/d/raw", codec.encode(Kind.RAW, _batch(Kind.RAW, [0])), 12)
    w.close()
    got = [(e.topic, e.encoding, e.data) for e in recording.read(path)]
    assert got[:2] == [("robot/odom", "zenoh/bytes", b"\x00\x01binary"), ("imu/d/raw", "zenoh/bytes", b"IMUB not really")]
    assert got[2][:2] == ("imu/d/raw", recording.IMUBUS_ENCODING)


def test_a_split_file_goes_on_with_the_rates_of_the_one_before(tmp_path):
    payloads = _pipeline_payloads(n_batches=1, algorithms=("vqf",))
    first = recording.RecordingWriter(tmp_path / "a.mcap")
    first.add(*payloads[1], 0)  # calibrated
    first.close()
    second = recording.RecordingWriter(tmp_path / "b.mcap", follows=first)
    second.add(*payloads[2], 1)  # its attitude, after the split
    second.close()
    decode = generate_dynamic(ros2.IMU, ros2.IMU_MSGDEF)[ros2.IMU]
    mirror = [decode(e.data) for e in recording.read(tmp_path / "b.mcap") if e.encoding == recording.CDR]
    assert len(mirror) == 10 and all(m.angular_velocity_covariance[0] == 0.0 for m in mirror)


@pytest.mark.parametrize("device, topic", [("imu0", "/imu0/calibrated"), ("robot-imu.1", "/robot_imu_1/calibrated"),
                                           ("0front", "/_0front/calibrated")])
def test_mirror_topics_are_valid_ros2_names(device, topic):
    assert recording.mirror_topic(device) == topic
    assert recording.mirror_topic(device, "vqf") == topic.replace("calibrated", "attitude/vqf")


def test_a_pause_is_flushed_on_the_time_bound(tmp_path):
    path = tmp_path / "r.mcap"
    w = recording.RecordingWriter(path, flush_s=0.05)
    w.add("imu/d/raw", codec.encode(Kind.RAW, _batch(Kind.RAW, [0])), 1)
    size = path.stat().st_size
    w.flush_if_due()  # too early: nothing to the OS yet
    assert path.stat().st_size == size
    time.sleep(0.06)
    w.flush_if_due()  # what an idle writer thread calls
    assert path.stat().st_size > size
    seqs = [int(s) for e in recording.read(path) for s in recording.decode(e)[1]["seq"]]
    assert seqs == [0]  # readable though never closed
