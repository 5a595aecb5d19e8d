"""`imubus check`'s pure part: crafted payloads against the contract, one count per kind of violation."""

import struct

import numpy as np
import pytest

from imubus import check
from imubus_contract import codec, frames, messages
from imubus_contract.messages import GAP, GYRO_Z_ABSENT, HAS_BIAS, RESTART, Kind

T0 = 1_765_526_400_000_000_000
ATT = "imu/d/attitude/mine"


def _header(kind, seqs):
    b = messages.empty(kind, len(seqs))
    b["seq"] = seqs
    b["t_sensor_ns"] = np.asarray(seqs, dtype=np.int64) * 5_000_000
    b["t_host_ns"] = T0 + b["t_sensor_ns"]
    return b


def _attitude(seqs, roll=0.2, pitch=-0.3):
    b = _header(Kind.ATTITUDE, seqs)
    n = len(seqs)
    b["q"] = frames.quat_from_roll_pitch(np.full(n, roll), np.full(n, pitch))
    up = b["rest"] = frames.up_from_quat(b["q"])
    b["axz"], b["ayz"] = np.arctan2(up[:, 0], up[:, 2]), np.arctan2(up[:, 1], up[:, 2])
    b["axr"], b["ayr"], b["azr"] = (np.arccos(up[:, i]) for i in range(3))
    b["roll"], b["pitch"] = frames.roll_pitch_from_up(up)
    b["flags"] = HAS_BIAS
    return b


def _truth(seqs):
    b = _header(Kind.TRUTH, seqs)
    b["q"] = frames.quat_from_roll_pitch(np.full(len(seqs), 0.1), np.full(len(seqs), 0.4))
    b["up"] = frames.up_from_quat(b["q"])
    return b


def _found(checker, key=ATT):
    return {name: (f.count, f.first_seq if f.first_seq is not None else f"p{f.first_payload}")
            for name, f in checker.streams[key].found.items()}


def test_good_streams_of_every_kind_pass():
    c = check.Checker()
    raw = _header(Kind.RAW, range(10))
    raw["counts"][:, :5] = 512
    raw["flags"] = GYRO_Z_ABSENT
    raw["flags"][0] |= RESTART
    cal = _header(Kind.CALIBRATED, range(10))
    cal["acc"] = [0, 0, 9.81]
    for key, kind, batch in [("imu/d/raw", Kind.RAW, raw), ("imu/d/calibrated", Kind.CALIBRATED, cal),
                             (ATT, Kind.ATTITUDE, _attitude(range(10))), ("imu/d/truth", Kind.TRUTH, _truth(range(10)))]:
        c.feed(key, codec.encode(kind, batch[:4]))
        c.feed(key, codec.encode(kind, batch[4:]))
    assert c.ok, c.lines()
    assert c.lines()[-1] == "imu/d/truth: 10 samples in 2 payloads: OK"


def test_order_violations_and_what_a_restart_allows():
    c = check.Checker()
    b = _attitude([0, 1, 2, 2, 5, 4, 0, 1])
    b["flags"][6] |= RESTART  # seq and times begin again: allowed
    b["t_sensor_ns"][6:] = [0, 5_000_000]
    b["t_host_ns"][4] = b["t_host_ns"][2] - 1  # 5 is stamped before 2
    c.feed(ATT, codec.encode(Kind.ATTITUDE, b[:3]))
    c.feed(ATT, codec.encode(Kind.ATTITUDE, b[3:]))  # across payloads too
    assert _found(c) == {"seq_repeated": (1, 2), "t_sensor_not_increasing": (2, 2), "t_host_backwards": (1, 5),
                         "seq_backwards": (1, 4)}
    s = c.streams[ATT]
    assert s.missing == 2 and s.restarts == 1  # 2 -> 5 skipped two: a note, not a violation
    assert not c.ok


def test_value_violations_do_not_cascade():
    c = check.Checker()
    b = _attitude(range(8))
    b["q"][1] *= 1.5  # not unit: up(q) still agrees with rest
    b["roll"][2] = np.nan
    b["q"][3] = np.inf
    b["flags"][4] |= 1 << 20
    b["rest"][5] = [0.0, 0.0, 1.0]  # unit, but not q's up, and the angles no longer follow it
    b["axz"][6] += 0.01
    b["rest"][7] *= 2
    c.feed(ATT, codec.encode(Kind.ATTITUDE, b))
    assert _found(c) == {"q_not_unit": (1, 1), "nonfinite": (2, 2), "unknown_flags": (1, 4), "rest_vs_q": (1, 5),
                         "angles_vs_rest": (2, 5), "up_not_unit": (1, 7)}


def test_flags_per_kind_and_an_absent_z_gyro():
    c = check.Checker()
    raw = _header(Kind.RAW, range(3))
    raw["flags"] = [GYRO_Z_ABSENT, GYRO_Z_ABSENT | HAS_BIAS, GYRO_Z_ABSENT | GAP]
    raw["counts"][0, 5] = 7
    cal = _header(Kind.CALIBRATED, range(3))
    cal["flags"] = GYRO_Z_ABSENT
    cal["gyro"][2, 2] = 0.1
    cal["acc"][1, 0] = -np.inf
    c.feed("imu/d/raw", codec.encode(Kind.RAW, raw))
    c.feed("imu/d/calibrated", codec.encode(Kind.CALIBRATED, cal))
    assert _found(c, "imu/d/raw") == {"gyro_z_absent": (1, 0), "attitude_flags": (1, 1)}
    assert _found(c, "imu/d/calibrated") == {"gyro_z_absent": (1, 2), "nonfinite": (1, 1)}


def test_malformed_payloads_are_counted_by_what_is_wrong():
    c = check.Checker()
    good = codec.encode(Kind.ATTITUDE, _attitude(range(2)))
    c.feed(ATT, good)
    c.feed(ATT, b"IMUB")
    c.feed(ATT, b"XXXX" + good[4:])
    c.feed(ATT, good[:4] + bytes([2]) + good[5:])
    c.feed(ATT, good[:5] + bytes([9]) + good[6:])
    c.feed(ATT, good[:6] + struct.pack("<H", 80) + good[8:])
    c.feed(ATT, good + b"\0")
    c.feed(ATT, codec.encode(Kind.CALIBRATED, _header(Kind.CALIBRATED, [5])))  # calibrated on an attitude key
    c.feed(ATT, b"\0" * (codec.MAX_PAYLOAD_BYTES + 1))
    assert _found(c) == {"short": (1, "p2"), "magic": (1, "p3"), "version": (1, "p4"), "kind": (2, "p5"),
                         "record_size": (1, "p6"), "length": (1, "p7"), "too_large": (1, "p9")}
    assert "imu/d/attitude/mine: magic: 1 payload, first in payload 3: magic is not IMUB" in c.lines()


@pytest.mark.parametrize("key", ["imu/d/status/fuse", "imu/d/attitude", "other/raw", "imu/d/raw/extra"])
def test_a_key_outside_the_data_streams_is_a_violation(key):
    c = check.Checker()
    c.feed(key, codec.encode(Kind.RAW, _header(Kind.RAW, [0])))
    assert "key" in c.streams[key].found


def test_lines_name_the_count_and_the_first_offending_seq():
    c = check.Checker()
    b = _attitude(range(100, 110))
    b["seq"][[4, 6]] = b["seq"][[3, 5]]
    c.feed(ATT, codec.encode(Kind.ATTITUDE, b))
    assert c.lines() == [
        "imu/d/attitude/mine: seq_repeated: 2 samples, first at seq 103: the same seq as the sample before",
        "imu/d/attitude/mine: 10 samples in 1 payload (2 missing in seq): 1 kind of violation"]
