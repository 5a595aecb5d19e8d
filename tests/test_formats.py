"""Serial wire formats on recorded byte streams: exact samples, exact error counts, the documented bytes."""

import re
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from imubus_acquire.formats import (
    DECODER_NAMES, FORMATS, AccGyroDecoder, AccGyroEncoder, AutoDecoder, CsvDecoder, CsvEncoder, Frame,
    FrameDecoder, FrameEncoder, MavlinkDecoder, MavlinkEncoder, make_decoder, make_encoder,
)
from imubus_acquire.formats.frame import crc16_ccitt_false

DOC = Path(__file__).resolve().parents[1] / "docs" / "serial-protocol.md"
EXAMPLE = Frame((586, 630, 561, 571, 323), 123456, 7)


def feed_at_once(decoder, data: bytes):
    """All frames and the final error counts (a reset at the end counts what was left over)."""
    frames = decoder.feed(data)
    decoder.reset()
    return frames, dict(decoder.errors)


def feed_bytewise(decoder, data: bytes):
    frames = []
    for i in range(len(data)):
        frames += decoder.feed(data[i:i + 1])
    decoder.reset()
    return frames, dict(decoder.errors)


def both_ways(factory, data: bytes):
    """Decode at once and byte by byte; the two must agree exactly."""
    once = feed_at_once(factory(), data)
    assert feed_bytewise(factory(), data) == once
    return once


# ---- frame ---------------------------------------------------------------------------------

def test_crc_is_ccitt_false_with_the_standard_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1


def test_worked_example_in_the_doc_is_what_the_encoder_sends():
    text = DOC.read_text()
    hex_lines = re.findall(r"^((?:[0-9a-f]{2} ){22}[0-9a-f]{2})$", text, re.M)
    assert len(hex_lines) == 1
    doc_bytes = bytes.fromhex(hex_lines[0])
    assert FrameEncoder().encode(EXAMPLE) == doc_bytes
    assert FrameDecoder().feed(doc_bytes) == [EXAMPLE]
    crc = int.from_bytes(doc_bytes[-2:], "little")
    assert f"CRC 0x{crc:04X}" in text
    assert crc == crc16_ccitt_false(doc_bytes[2:-2])
    # The text formats' example lines decode to the same counts.
    assert "586,630,561,571,323,123456" in text
    assert AccGyroDecoder().feed(b"586,630,561,571,323,123456\n") == [Frame(EXAMPLE.counts, 123456)]
    assert "-1234,567,16384,-120,34,-5,123456789" in text
    assert CsvDecoder().feed(b"-1234,567,16384,-120,34,-5,123456789\n") == [
        Frame((-1234, 567, 16384, -120, 34, -5), 123456789)]


def test_bandwidth_table_matches_the_encoders_and_the_arithmetic():
    text = DOC.read_text()
    bauds = [115200, 230400, 460800, 500000, 921600, 1000000]
    header = "| format | bytes/sample | " + " | ".join(map(str, bauds)) + " |"
    assert header in text
    rows = re.findall(r"^\| ([^|]+) \| (\d+) \| ([\d,]+) \| ([\d,]+) \| ([\d,]+) \| ([\d,]+) \| ([\d,]+) \| ([\d,]+) \|$",
                      text, re.M)
    assert len(rows) >= 10
    for name, size, *rates in rows:
        assert [int(r.replace(",", "")) for r in rates] == [round(b / 10 / int(size)) for b in bauds], name
    sizes = {name.strip(): int(size) for name, size, *_ in rows}
    assert sizes["frame, 5 channels"] == len(FrameEncoder().encode(EXAMPLE)) == 23
    assert sizes["frame, 6 channels"] == len(FrameEncoder().encode(Frame((1,) * 6, 0))) == 25
    assert sizes["acc_gyro, no t_us (3-digit counts)"] == len(AccGyroEncoder().encode(Frame(EXAMPLE.counts)))
    assert sizes["acc_gyro with t_us (3-digit counts, 9-digit t_us)"] == len(
        AccGyroEncoder().encode(Frame(EXAMPLE.counts, 123456789)))
    assert sizes["acc_gyro with t_us, longest"] == len(AccGyroEncoder().encode(Frame((1023,) * 5, 2**32 - 1)))
    assert sizes["csv default map, longest"] == len(CsvEncoder().encode(Frame((-32768,) * 6, 2**32 - 1)))
    mav = mavlink.MAVLink(None, 1, 1)
    assert sizes["mavlink HIGHRES_IMU (v2, full payload)"] == len(
        mav.highres_imu_encode(1, *[1.5] * 13, 0x1FFF, 1).pack(mav))
    assert sizes["mavlink SCALED_IMU (v2, full payload)"] == len(mav.scaled_imu_encode(1, *[3] * 9, 2500).pack(mav))
    assert sizes["mavlink RAW_IMU (v2, full payload)"] == len(mav.raw_imu_encode(1, *[3] * 9, 1, 2500).pack(mav))


def _frame(counts, t, seq):
    return FrameEncoder().encode(Frame(counts, t, seq))


def test_frame_decoder_on_a_recorded_stream():
    good = [Frame((500 + k, 510, 520, 400, 401), 1000 * k, k) for k in (1, 3, 5, 7)]
    truncated = _frame((9, 9, 9, 9, 9), 2000, 2)[:10]
    bad_crc = bytearray(_frame((1, 2, 3, 4, 5), 4000, 4))
    bad_crc[12] ^= 0x01
    bad_version = bytearray(_frame((1, 2, 3, 4, 5), 6000, 6))
    bad_version[3] = 2
    odd_length = b"\xa5\x5a\x13\x01"  # L = 19: not 8 + 2N for any N
    enc = FrameEncoder()
    stream = (b"\x00\x11garb" + enc.encode(good[0]) + truncated + enc.encode(good[1]) + bytes(bad_crc)
              + enc.encode(good[2]) + bytes(bad_version) + odd_length + enc.encode(good[3]) + b"\xa5")
    frames, errors = both_ways(FrameDecoder, stream)
    assert frames == good
    # truncated: its N byte is the next frame's sync byte 0xA5 -> bad_length.
    assert errors == {"garbage_bytes": 6 + 10 + 23 + 23 + 4 + 1, "bad_length": 2, "crc": 1, "bad_version": 1}


def test_frame_decoder_accounts_for_every_byte():
    enc = FrameEncoder()
    stream = b"\xa5\x5a\xa5" + enc.encode(Frame((1, -2, 3), 5, 6)) + b"\xa5\x5a\x0a\x01\x00" + enc.encode(
        Frame((-32768, 32767, 0, 0, 0, 0, 0, 0), 2**32 - 1, 65535))
    dec = FrameDecoder()
    frames = dec.feed(stream)
    assert frames == [Frame((1, -2, 3), 5, 6), Frame((-32768, 32767, 0, 0, 0, 0, 0, 0), 2**32 - 1, 65535)]
    assert dec.frames == 2
    assert dec.errors["garbage_bytes"] + dec.frame_bytes == len(stream)


def test_frame_decoder_waits_for_a_split_frame_and_reset_drops_it():
    data = FrameEncoder().encode(EXAMPLE)
    dec = FrameDecoder()
    assert dec.feed(data[:15]) == []
    assert dec.feed(data[15:]) == [EXAMPLE]
    assert dec.feed(data[:15]) == []
    dec.reset()
    assert dec.feed(data[15:]) == []  # the tail alone is garbage, not glued to the old head
    assert dec.errors["garbage_bytes"] == 15 + 8
    assert dec.feed(data) == [EXAMPLE]


def test_frame_encoder_numbers_frames_and_rejects_what_it_cannot_send():
    enc = FrameEncoder()
    seqs = [f.seq for f in FrameDecoder().feed(b"".join(enc.encode(Frame((1,), 0)) for _ in range(3)))]
    assert seqs == [0, 1, 2]
    for bad in (Frame(()), Frame((0,) * 9, 0), Frame((40000,), 0), Frame((1,))):
        with pytest.raises(ValueError):
            enc.encode(bad)


# ---- acc_gyro ------------------------------------------------------------------------------

ACC_GYRO_STREAM = (
    b"\xff\xfe\x0071,323,123456\r\n"  # joined mid-line after noise: 16 garbage bytes
    b"586,630,561,571,323,123456\r\n"
    b"\r\n"
    b"\n"
    b"   \n"
    b"587,631,562,572,324\n"
    b"1024,630,561,571,323\n"  # out_of_range
    b"-1,630,561,571,323\n"  # out_of_range
    b"586,630,561,571,323,4294967296\n"  # t_us beyond u32: out_of_range
    b"586,630,561,571\n"  # field_count
    b"586,630,561,571,323,1,2\n"  # field_count
    b"586,630,abc,571,323\n"  # non_numeric
    b"586,630,5_61,571,323\n"  # non_numeric
    b"AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ\n"  # a header: non_numeric
    b"58\xff\xfe\x00\x01\n"  # cut by noise: partial_line + 4 garbage bytes
    + b"9" * 200 + b"\n"  # overlong_line
    + b" 588, 632 ,563,573,+325,4294967295\r\n"
    b"589,633"  # cut by the reset: partial_line
)


def test_acc_gyro_decoder_on_a_recorded_stream():
    frames, errors = both_ways(AccGyroDecoder, ACC_GYRO_STREAM)
    assert frames == [Frame((586, 630, 561, 571, 323), 123456), Frame((587, 631, 562, 572, 324)),
                      Frame((588, 632, 563, 573, 325), 2**32 - 1)]
    assert errors == {"garbage_bytes": 16 + 4, "out_of_range": 3, "field_count": 2, "non_numeric": 3,
                      "partial_line": 2, "overlong_line": 1}


def test_overlong_line_is_dropped_up_to_the_next_newline_only():
    dec = AccGyroDecoder()
    assert dec.feed(b"1" * 100) == []
    assert dec.feed(b"2" * 100) == []  # now overlong: dropped
    assert dec.feed(b"3" * 50 + b"\n1,2,3,4,5\n") == [Frame((1, 2, 3, 4, 5))]
    assert dict(dec.errors) == {"overlong_line": 1}
    assert dec.feed(b"x" * 128 + b"\n") == []  # 128 bytes is still a line (here: a bad one)
    assert dict(dec.errors) == {"overlong_line": 1, "field_count": 1}


def test_acc_gyro_encoder():
    assert AccGyroEncoder().encode(EXAMPLE) == b"586,630,561,571,323,123456\r\n"
    assert AccGyroEncoder(newline=b"\n").encode(Frame(EXAMPLE.counts, 2**32 + 5)) == b"586,630,561,571,323,5\n"
    with pytest.raises(ValueError):
        AccGyroEncoder().encode(Frame((1, 2, 3)))


# ---- csv -----------------------------------------------------------------------------------

def test_csv_decoder_default_map_on_a_recorded_stream():
    stream = (b"ax,ay,az,gx,gy,gz,t_us\r\n"  # header: non_numeric
              b"-1234,567,16384,-120,34,-5,123456789\r\n"
              b"1,2,3,4,5,6\r\n"  # field_count
              b"2147483648,2,3,4,5,6,7\r\n"  # beyond int32: out_of_range
              b"1,2,3,4,5,6,-7\r\n"  # negative time: out_of_range
              b"-2147483648,2147483647,0,0,0,0,4294967295\n"
              b"1,2,3,4,5,6,7,8\n"  # field_count
              b"1,2,3,x4,5,6,7\n")  # non_numeric
    frames, errors = both_ways(CsvDecoder, stream)
    assert frames == [Frame((-1234, 567, 16384, -120, 34, -5), 123456789),
                      Frame((-2147483648, 2147483647, 0, 0, 0, 0), 2**32 - 1)]
    assert errors == {"non_numeric": 2, "field_count": 2, "out_of_range": 2}


def test_csv_decoder_custom_map_with_skip_and_seq():
    factory = lambda: CsvDecoder("seq,skip,gz,ax, ay,az", seq_modulo=256)  # noqa: E731
    stream = (b"7,hello,-3,10,20,30\n"  # skip columns are not even parsed
              b"255,0,1,2,3,4\n"
              b"256,0,1,2,3,4\n"  # seq beyond seq_modulo: out_of_range
              b"-1,0,1,2,3,4\n")  # out_of_range
    frames, errors = both_ways(factory, stream)
    assert frames == [Frame((10, 20, 30, 0, 0, -3), None, 7), Frame((2, 3, 4, 0, 0, 1), None, 255)]
    assert errors == {"out_of_range": 2}
    dec = factory()
    assert dec.seq_modulo == 256 and dec.time_wrap_us is None and dec.columns == ("seq", "skip", "gz", "ax", "ay", "az")
    assert CsvDecoder().time_wrap_us == 2**32 and CsvDecoder().seq_modulo is None


@pytest.mark.parametrize("columns", ["ax,ay,bogus", "ax,ax,ay", "t_us,seq,skip", "", "ax,t_us,t_us"])
def test_csv_bad_column_map_is_a_clear_error(columns):
    with pytest.raises(ValueError):
        CsvDecoder(columns)
    with pytest.raises(ValueError):
        make_decoder("auto", columns=columns)


def test_csv_encoder_follows_the_map():
    enc = CsvEncoder("t_us,skip,gx,ax,seq")
    assert enc.encode(Frame((1, 2, 3, 4, 5, 6), 99, 12)) == b"99,0,4,1,12\r\n"
    assert CsvDecoder("t_us,skip,gx,ax,seq").feed(enc.encode(Frame((1, 2, 3, 4, 5, 6), 99, 12))) == [
        Frame((1, 0, 0, 4, 0, 0), 99, 12)]


# ---- mavlink -------------------------------------------------------------------------------

def _mav(system=1, component=1):
    return mavlink.MAVLink(None, srcSystem=system, srcComponent=component)


def test_mavlink_messages_come_out_in_the_documented_units():
    mav = _mav()
    packets = [
        mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav),
        mav.scaled_imu_encode(1500, 100, -200, 981, 10, -20, 30, 1, 2, 3, 2500).pack(mav),
        mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav, force_mavlink1=True),
        mav.scaled_imu_encode(1510, 0, 0, 1000, 0, 0, -32768, 0, 0, 0).pack(mav, force_mavlink1=True),
    ]
    dec = MavlinkDecoder()
    frames = dec.feed(b"".join(packets))
    assert frames == [Frame((9807, -19613, 96203, 10000, -20000, 30000), 1_500_000, None),
                      Frame((0, 0, 98066, 0, 0, -32768000), 1_510_000, None)]
    assert dec.last_message == "SCALED_IMU" and dec.time_wrap_us == 2**32 * 1000
    assert dict(dec.ignored) == {"HEARTBEAT": 2} and dec.ignored_message == 2
    assert not dec.errors and dec.packets == 4

    highres = mav.highres_imu_encode(123_456_789_012, 0.5, -9.75, 9.8125, 1.25, -0.125, 2.0,
                                     0, 0, 0, 0, 0, 0, 0, 0x3F).pack(mav)
    dec = MavlinkDecoder()
    assert dec.feed(highres) == [Frame((5000, -97500, 98125, 1_250_000, -125_000, 2_000_000), 123_456_789_012, None)]
    assert dec.last_message == "HIGHRES_IMU" and dec.time_wrap_us is None and dec.seq_modulo is None

    raw = mav.raw_imu_encode(2**40, -512, 300, 16384, -7, 8, 32767, 0, 0, 0).pack(mav)
    dec = MavlinkDecoder()
    assert dec.feed(raw) == [Frame((-512, 300, 16384, -7, 8, 32767), 2**40, None)]
    assert dec.last_message == "RAW_IMU"


def test_mavlink_decoder_resyncs_after_garbage_and_bad_packets():
    mav = _mav()
    imu = [mav.raw_imu_encode(1000 * k, k, 2, 3, 4, 5, 6, 0, 0, 0).pack(mav) for k in range(4)]
    bad_crc = bytearray(imu[1])
    bad_crc[-1] ^= 0xFF
    unknown_id = bytearray(imu[2])
    unknown_id[7] = 0x7F  # a message id no dialect knows; its CRC cannot be checked
    stream = (b"\x00\x01\xfe\x02" + imu[0] + bytes(bad_crc) + imu[2][:9] + bytes(unknown_id) + imu[3]
              + b"\xfd\x05")
    frames, errors = both_ways(MavlinkDecoder, stream)
    assert [f.counts[0] for f in frames] == [0, 3]
    # One reject per start byte tried inside the bad packets; every skipped byte is garbage.
    assert errors["mavlink_bad"] >= 4
    dec = MavlinkDecoder()
    dec.feed(stream)
    dec.reset()
    assert dec.errors["garbage_bytes"] + dec.frame_bytes == len(stream)
    assert dec.frame_bytes == len(imu[0]) + len(imu[3])


def test_mavlink_decoder_follows_one_imu_stream():
    a, b = _mav(1, 1), _mav(2, 1)
    stream = b"".join([
        a.scaled_imu2_encode(10, 1, 0, 0, 0, 0, 0, 0, 0, 0).pack(a),
        a.raw_imu_encode(20, 5, 0, 0, 0, 0, 0, 0, 0, 0).pack(a),  # another message: ignored
        b.scaled_imu2_encode(30, 2, 0, 0, 0, 0, 0, 0, 0, 0).pack(b),  # another system: ignored
        a.scaled_imu2_encode(40, 3, 0, 0, 0, 0, 0, 0, 0, 0).pack(a),
    ])
    dec = MavlinkDecoder()
    assert [f.device_time_us for f in dec.feed(stream)] == [10_000, 40_000]
    assert dict(dec.ignored) == {"RAW_IMU": 1, "SCALED_IMU2": 1}
    dec = MavlinkDecoder(message="RAW_IMU")
    assert [f.device_time_us for f in dec.feed(stream)] == [20]
    with pytest.raises(ValueError):
        MavlinkDecoder(message="ATTITUDE")


def test_mavlink_highres_non_finite_values_are_dropped():
    mav = _mav()
    nan = float("nan")
    dec = MavlinkDecoder()
    assert dec.feed(mav.highres_imu_encode(1, nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)) == []
    assert dec.feed(mav.highres_imu_encode(2, 0, 0, 0, 1e4, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)) == []
    assert dict(dec.errors) == {"out_of_range": 2}


@pytest.mark.parametrize("message", ["HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU3", "RAW_IMU"])
@pytest.mark.parametrize("version", [1, 2])
def test_mavlink_encoder_round_trip(message, version):
    counts = (9807, -19613, 98066, 10000, -20000, 30000) if message != "RAW_IMU" else (1, -2, 3, -4, 5, -6)
    enc = MavlinkEncoder(message, version=version, src_system=7, src_component=9)
    data = enc.heartbeat() + enc.encode(Frame(counts, 3_000_000, 250)) + enc.encode(Frame(counts, 3_010_000))
    dec = MavlinkDecoder()
    frames = dec.feed(data)
    assert frames == [Frame(counts, 3_000_000, None), Frame(counts, 3_010_000, None)]
    assert dec.last_message == message and dict(dec.ignored) == {"HEARTBEAT": 1}
    msg = mavlink.MAVLink(None).parse_buffer(data)
    assert [(m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) for m in msg][1:] == [(7, 9, 250), (7, 9, 251)]
    assert {m._msgbuf[0] for m in msg} == {0xFE if version == 1 else 0xFD}


# ---- auto and the registry -----------------------------------------------------------------

def _stream(name: str, n: int = 40, **options) -> bytes:
    enc = make_encoder(name, **options)
    if name == "mavlink":
        out = b""
        for k in range(n):
            out += enc.encode(Frame((k, 2, 98066, 4, 5, 6), 10_000 * k))
            if k % 5 == 0:
                out += enc.heartbeat()
        return out
    if name == "acc_gyro":
        return b"".join(enc.encode(Frame((500 + k % 50, 510, 520, 400, 401), 1000 * k)) for k in range(n))
    if name == "frame":
        return b"".join(enc.encode(Frame((500 + k, 510, 520, 400, 401), 1000 * k, k)) for k in range(n))
    return b"".join(enc.encode(Frame((-1000 - k, 2000, 16000, -30, 40, -50), 1000 * k)) for k in range(n))


GARBAGE = bytes(range(256))[::7] + b"\n12,x\r\n\xa5\x5a\xfd\x10" + b"9,9,9,"


@pytest.mark.parametrize("name, options", [("frame", {}), ("mavlink", {}), ("acc_gyro", {}), ("csv", {}),
                                           ("csv", {"columns": "ax,ay,az,gx,gy,gz"}),
                                           ("mavlink", {"message": "SCALED_IMU", "version": 1})])
@pytest.mark.parametrize("garbage", [b"", GARBAGE, GARBAGE * 8])
def test_auto_picks_the_right_format_and_loses_nothing(name, options, garbage):
    data = garbage + _stream(name, **options)
    auto = AutoDecoder(clock=lambda: 0.0)
    direct = make_decoder(name, **{k: v for k, v in options.items() if k == "columns"})
    frames, errors = feed_bytewise(auto, data)
    assert auto.chosen == name
    assert auto.reason.startswith(name + ":") and "valid" in auto.reason
    assert (frames, errors) == feed_at_once(direct, data)
    # A text line glued to the garbage's unterminated end is lost (and counted); nothing else is.
    assert auto.frames == len(frames) == (39 if garbage and name in ("acc_gyro", "csv") else 40)
    assert auto.time_wrap_us == direct.time_wrap_us and auto.seq_modulo == direct.seq_modulo


def test_auto_prefers_acc_gyro_over_csv_on_a_tie_and_says_so():
    # Six fields all in 0..1023 fit acc_gyro (with t_us) and a six-column csv equally.
    data = b"".join(b"%d,%d,%d,%d,%d,%d\n" % (k, 2, 3, 4, 5, 600 + k) for k in range(60))
    auto = AutoDecoder(clock=lambda: 0.0)
    frames = auto.feed(data)
    assert auto.chosen == "acc_gyro" and "tie" in auto.reason
    assert frames[0] == Frame((0, 2, 3, 4, 5), 600)


def test_auto_with_a_column_map_and_format_specific_attributes():
    data = b"".join(b"hdr,%d,%d,%d\n" % (k, -k, 1000) for k in range(40))
    auto = make_decoder("auto", columns="skip,ax,ay,az")
    frames = auto.feed(data)
    assert auto.chosen == "csv" and auto.columns == ("skip", "ax", "ay", "az")
    assert frames[1] == Frame((1, -1, 1000, 0, 0, 0))
    mav_auto = AutoDecoder(clock=lambda: 0.0)
    mav_auto.feed(_stream("mavlink"))
    assert mav_auto.last_message == "HIGHRES_IMU" and mav_auto.decoder.ignored["HEARTBEAT"] == 8


def test_auto_on_a_slow_stream_decides_after_the_probe_time():
    now = [0.0]
    auto = AutoDecoder(clock=lambda: now[0])
    lines = _stream("acc_gyro", 5).splitlines(keepends=True)
    assert auto.feed(b"".join(lines[:4])) == [] and auto.chosen is None
    now[0] = 1.5
    frames = auto.feed(lines[4])
    assert auto.chosen == "acc_gyro" and len(frames) == 5


def test_auto_stays_undecided_on_noise_and_bounds_its_memory():
    auto = AutoDecoder(clock=lambda: 0.0)
    noise = bytes((k * 97 + 13) % 256 for k in range(40_000))
    assert auto.feed(noise) == []
    assert auto.chosen is None and auto.reason.startswith("undecided")
    assert auto.errors["garbage_bytes"] >= 20_000 and len(auto._buf) <= 16 * 1024
    assert auto.time_wrap_us is None
    with pytest.raises(AttributeError):
        auto.last_message
    # The device starts talking: it is recognised by the next probe (at most 8 kB later) and no
    # sample is lost.
    frames = auto.feed(_stream("frame", 400))
    assert auto.chosen == "frame" and len(frames) == 400


def test_auto_reset_keeps_the_choice():
    auto = AutoDecoder(clock=lambda: 0.0)
    data = _stream("frame")
    auto.feed(data + data[:10])
    auto.reset()
    assert auto.chosen == "frame"
    assert auto.errors["garbage_bytes"] == 10
    assert len(auto.feed(data)) == 40


def test_registry():
    assert set(FORMATS) == {"acc_gyro", "csv", "frame", "mavlink"}
    assert DECODER_NAMES[0] == "auto"
    for name, (decoder, encoder) in FORMATS.items():
        assert decoder().name == encoder().name == name
        assert isinstance(make_decoder(name), decoder)
    assert isinstance(make_decoder("auto"), AutoDecoder)
    assert make_decoder("csv", columns=None).columns == tuple("ax,ay,az,gx,gy,gz,t_us".split(","))
    for bad in [lambda: make_decoder("nmea"), lambda: make_decoder("frame", columns="ax"),
                lambda: make_encoder("auto"), lambda: make_decoder("mavlink", message="X")]:
        with pytest.raises(ValueError):
            bad()
