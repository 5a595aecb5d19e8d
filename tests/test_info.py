"""`imubus info`: what a recording holds, on files written here, whole, torn, split or foreign."""

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.writer import Writer

from imubus import info
from imubus_contract import codec, messages, recording
from imubus_contract.messages import RESTART, Kind

T0 = 1_765_526_400_000_000_000  # ns since the Unix epoch
DEV = "imu7"


def _payload(kind, seqs, flags=None, calibration_id=0):
    b = messages.empty(kind, len(seqs))
    b["seq"] = seqs
    b["t_host_ns"] = T0 + np.asarray(seqs, dtype=np.int64) * 5_000_000  # 200 Hz
    if flags is not None:
        b["flags"] = flags
    if kind == Kind.CALIBRATED:
        b["calibration_id"] = calibration_id
    if kind == Kind.ATTITUDE:
        b["q"] = [1, 0, 0, 0]
    return codec.encode(kind, b)


def _write(path, seqs_batches, log0=T0, reply=True):
    """A recording of raw, calibrated and one attitude per batch of seqs, a status and a calibration reply."""
    w = recording.RecordingWriter(path)
    if reply:
        w.add(f"imu/{DEV}/calibration", json.dumps({"id": "0000abcd", "bus_id": 0xABCD, "board": "acc_gyro",
                                                   "methods": ["zero-rate"]}).encode(), log0, is_json=True)
    for i, (seqs, flags, cal_id) in enumerate(seqs_batches):
        log = log0 + (i + 1) * 50_000_000
        w.add(f"imu/{DEV}/raw", _payload(Kind.RAW, seqs, flags), log)
        w.add(f"imu/{DEV}/calibrated", _payload(Kind.CALIBRATED, seqs, flags, cal_id), log)
        w.add(f"imu/{DEV}/attitude/vqf", _payload(Kind.ATTITUDE, seqs, flags), log)
    w.add(f"imu/{DEV}/status/fuse", b'{"service": "fuse"}', log0 + 10**9, is_json=True)
    return w


def _batches(start, n, per=10, cal_id=0xABCD):
    return [(np.arange(s, s + per), None, cal_id) for s in range(start, start + n * per, per)]


def test_a_recording_summed_up_as_ros2_bag_info_does_and_more(tmp_path):
    path = tmp_path / "r.mcap"
    flags = np.zeros(10, np.uint32)
    flags[0] = RESTART
    batches = ([(np.arange(0, 10), flags, 0)] + _batches(10, 4) + [(np.arange(60, 70), None, 0xABCD)]  # 10 missing
               + [(np.arange(0, 10), flags, 0xBEEF)])  # a restart, and a calibration no reply describes
    _write(path, batches).close()
    s = info.summarize([path])
    raw = s.topics[f"imu/{DEV}/raw", "imubus"]
    assert (raw.messages, raw.samples, raw.missing, raw.restarts) == (7, 70, 10, 1)
    assert raw.schema == "imubus/v1/RAW" and raw.rate_hz == pytest.approx(200.0 * 69 / 69)
    mirror = s.topics[f"/{DEV}/attitude/vqf", "cdr"]
    assert (mirror.messages, mirror.samples, mirror.schema) == (70, 70, "sensor_msgs/msg/Imu")
    assert s.devices[DEV] == {"algorithms": {"vqf"}, "services": {"fuse"}}
    cals = s.calibrations[DEV]
    assert sorted(cals) == [0, 0xABCD, 0xBEEF]
    assert cals[0xABCD].reply["board"] == "acc_gyro" and cals[0xABCD].samples == 50 and cals[0xBEEF].reply is None
    assert s.duration_s == pytest.approx(1.0) and s.files[0].complete
    text = info.format_summary(s)
    lines = text.splitlines()
    assert lines[0] == f"Files:             {path}" and lines[2] == "Storage id:        mcap (written by imubus)"
    assert "Duration:          1.000 s" in lines
    assert f"Start:             {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(T0 // 10**9))}.000000000" in text
    assert f"({T0} ns)" in text and f"Messages:          {s.messages}" in lines
    assert (f"Topic: imu/{DEV}/raw | Type: imubus/v1/RAW | Count: 7 | Samples: 70 | Rate: 200.0 Hz | "
            "Serialization Format: imubus | Gaps: 10 missing, 1 restart") in text
    assert f"Topic: /{DEV}/calibrated | Type: sensor_msgs/msg/Imu | Count: 70 | Samples: 70" in text
    assert f"Device:            {DEV} (algorithms vqf; services fuse)" in lines
    assert ("  Calibrations:    datasheet profile (no reply recorded; 10 samples from +0.05 s), "
            "0000abcd (board acc_gyro, zero-rate; 50 samples from +0.10 s), "
            "0000beef (no reply recorded; 10 samples from +0.35 s)") in lines
    assert "Recovered" not in text


def test_a_torn_file_is_summed_up_as_far_as_it_goes_and_says_so(tmp_path, capsys):
    path = tmp_path / "r.mcap"
    w = _write(path, _batches(0, 3))
    w.flush()
    size = w.bytes_written
    w.add(f"imu/{DEV}/raw", _payload(Kind.RAW, np.arange(30, 40)), T0 + 10**9)
    w.flush()  # as a killed recorder leaves it: no summary, and its last chunk half written
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(path.read_bytes()[:(size + w.bytes_written) // 2])
    assert info.run(SimpleNamespace(files=[str(torn)])) == 0
    out = capsys.readouterr().out
    assert f"Topic: imu/{DEV}/raw | Type: imubus/v1/RAW | Count: 3 | Samples: 30" in out
    recovered = [line for line in out.splitlines() if line.startswith("Recovered:")]
    assert recovered == [f"Recovered:         {torn}: the file ends early, after 71 messages: its recorder did "
                         "not finish it (killed, or the disk was full); everything before was read"]


@pytest.mark.parametrize("content, needle", [(b"", "not an MCAP file"), (b"PK\x03\x04 a zip", "not an MCAP file"),
                                             (None, "cannot open: No such file or directory")])
def test_what_is_not_a_recording_gets_one_line_and_exit_code_2(tmp_path, capsys, content, needle):
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    assert info.run(SimpleNamespace(files=[str(path)])) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == f"imubus info: error: {path}: {needle}\n"


def test_the_parts_of_a_split_recording_are_one_recording_in_time_order(tmp_path):
    paths = [tmp_path / f"s_{i}.mcap" for i in range(12)]
    for i, path in enumerate(paths):  # s_10 and s_11 sort before s_2 by name: time decides
        _write(path, _batches(i * 20, 2), log0=T0 + i * 10**9, reply=i == 0).close()
    s = info.summarize(reversed(paths))
    assert [f.path for f in s.files] == [str(p) for p in paths]
    raw = s.topics[f"imu/{DEV}/raw", "imubus"]
    assert (raw.samples, raw.missing, raw.restarts) == (240, 0, 0)
    lines = info.format_summary(s).splitlines()
    assert lines[:12] == [f"Files:             {paths[0]}"] + [f"                   {p}" for p in paths[1:]]


def test_a_foreign_mcap_file_is_summed_up_without_imubus_lines(tmp_path):
    path = tmp_path / "ros.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="rosbag2")
        schema = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        channel = w.register_channel("/chatter", "cdr", schema)
        for i in range(5):
            w.add_message(channel, log_time=T0 + i * 10**8, data=b"\x00\x01\x00\x00", publish_time=T0 + i * 10**8)
        w.finish()
    text = info.format_summary(info.summarize([path]))
    assert "Topic: /chatter | Type: std_msgs/msg/String | Count: 5 | Samples: 5 | Rate: 10.0 Hz | " \
           "Serialization Format: cdr" in text
    assert "(written by rosbag2)" in text and "Device" not in text and "Gaps" not in text
