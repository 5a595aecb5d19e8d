"""Property tests of the serial wire formats: random input never breaks a decoder, resync loses
only what noise touched, chunking never matters, and every encoder round-trips."""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from imubus_acquire.formats import AutoDecoder, CsvDecoder, CsvEncoder, Frame, make_decoder, make_encoder
from imubus_acquire.formats.csv_counts import CHANNELS
from imubus_acquire.formats.mavlink import ACC_PER_MG, GYRO_PER_MRAD, MavlinkEncoder

FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FORMATS = ["frame", "mavlink", "acc_gyro", "csv"]
BINARY = ["frame", "mavlink"]

int16 = st.integers(-(2**15), 2**15 - 1)
int32 = st.integers(-(2**31), 2**31 - 1)
u32 = st.integers(0, 2**32 - 1)


def frames_of(fmt: str):
    """Frames each format carries exactly (mavlink: RAW_IMU, whose counts pass unchanged)."""
    if fmt == "frame":
        return st.builds(Frame, st.lists(int16, min_size=1, max_size=8).map(tuple), u32, st.integers(0, 2**16 - 1))
    if fmt == "acc_gyro":
        return st.builds(Frame, st.tuples(*[st.integers(0, 1023)] * 5), st.none() | u32)
    if fmt == "csv":
        return st.builds(Frame, st.tuples(*[int32] * 6), u32)
    return st.builds(Frame, st.tuples(*[int16] * 6), st.integers(0, 2**64 - 1))


def encoder(fmt: str, version: int = 2):
    return MavlinkEncoder("RAW_IMU", version=version) if fmt == "mavlink" else make_encoder(fmt)


def decode(decoder, data: bytes, cuts=()):
    """Feed data split at the cut points; all frames and the counts after a final reset()."""
    frames, start = [], 0
    for cut in sorted(set(cuts)) + [len(data)]:
        frames += decoder.feed(data[start:cut])
        start = cut
    decoder.reset()
    return frames, dict(decoder.errors)


def is_subsequence(wanted: list, got: list) -> bool:
    it = iter(got)
    return all(any(w == g for g in it) for w in wanted)


LONG = st.builds(lambda c, n: c * n, st.sampled_from([b"x", b"7", b"\xfe"]), st.integers(100, 300))  # overlong lines
SPECIAL = [b"\xa5", b"\xa5\x5a", b"\xa5\x5a\x12\x01", b"\xfd", b"\xfe", b"\xfd\x1a\x00\x00", b"\n", b"\r\n", b","]


@st.composite
def garbage(draw, fmt: str, digits: bool = True):
    """Noise for a format: random bytes, sync/start bytes, newlines, truncated frames, long runs."""
    pieces = draw(st.lists(st.one_of(st.binary(max_size=40), st.sampled_from(SPECIAL), truncated(fmt), LONG), max_size=4))
    noise = b"".join(pieces)
    return noise if digits else noise.translate(None, b"0123456789")


@st.composite
def truncated(draw, fmt: str):
    """The start of a frame or line, at least 3 bytes short (so what follows cannot complete it by chance)."""
    whole = encoder(fmt).encode(draw(frames_of(fmt)))
    return whole[:draw(st.integers(1, len(whole) - 3))]


@st.composite
def embedded(draw, fmt: str, digits: bool = True):
    """Valid frames with noise between them: (stream, frames). Text noise ends with a newline."""
    frames = draw(st.lists(frames_of(fmt), max_size=8))
    version = draw(st.sampled_from([1, 2]))
    enc = encoder(fmt, version)
    stream = b""
    for f in frames:
        noise = draw(garbage(fmt, digits))
        stream += noise + (b"\n" if fmt not in BINARY else b"") + enc.encode(f)
    return stream + draw(garbage(fmt, digits)), frames


@pytest.mark.parametrize("fmt", ["auto", *FORMATS])
@FUZZ
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=8))
def test_random_bytes_never_raise_and_every_byte_is_accounted(fmt, data, cuts):
    decoder = AutoDecoder(clock=lambda: 0.0) if fmt == "auto" else make_decoder(fmt)
    frames, errors = decode(decoder, data, cuts)
    assert all(isinstance(f, Frame) and all(isinstance(c, int) for c in f.counts) for f in frames)
    assert all(v > 0 for v in errors.values())
    if fmt in BINARY:
        # Every byte is in a valid frame or counted as garbage.
        assert errors.get("garbage_bytes", 0) + decoder.frame_bytes == len(data)


@pytest.mark.parametrize("fmt", FORMATS)
@FUZZ
@given(data=st.data())
def test_chunking_never_changes_frames_or_counts(fmt, data):
    stream, _ = data.draw(embedded(fmt))
    cuts = data.draw(st.lists(st.integers(0, len(stream)), max_size=12))
    assert decode(make_decoder(fmt), stream, cuts) == decode(make_decoder(fmt), stream)


@pytest.mark.parametrize("fmt", BINARY)
@FUZZ
@given(data=st.data())
def test_binary_every_valid_frame_in_noise_is_found(fmt, data):
    # Noise here holds random bytes, sync and start bytes and truncated frames, but no whole frame:
    # every frame is found, in order, and the noise yields nothing. As on a live link more bytes
    # follow (a false start in the noise may claim a length reaching past the last frame).
    stream, frames = data.draw(embedded(fmt))
    stream += bytes(300)
    cuts = data.draw(st.lists(st.integers(0, len(stream)), max_size=4))
    assert decode(make_decoder(fmt), stream, cuts)[0] == frames


@pytest.mark.parametrize("fmt", ["acc_gyro", "csv"])
@settings(FUZZ, max_examples=80)
@given(data=st.data())
def test_text_every_valid_line_after_a_newline_is_found(fmt, data):
    # Every valid line that follows a newline is decoded, in order, whatever noise came before.
    stream, frames = data.draw(embedded(fmt))
    assert is_subsequence(frames, decode(make_decoder(fmt), stream)[0])
    # Noise without digits cannot itself look like a sample: then the frames are exactly those lines.
    stream, frames = data.draw(embedded(fmt, digits=False))
    assert decode(make_decoder(fmt), stream)[0] == frames


MUTATION = st.tuples(st.sampled_from(["flip", "insert", "delete"]), st.integers(0, 10**6), st.integers(0, 255))


@pytest.mark.parametrize("fmt", FORMATS)
@FUZZ
@given(data=st.data())
def test_mutations_lose_only_the_frames_they_touch(fmt, data):
    frames = data.draw(st.lists(frames_of(fmt), min_size=1, max_size=10))
    enc = encoder(fmt, data.draw(st.sampled_from([1, 2])))
    pieces = [enc.encode(f) for f in frames]
    spans, start = [], 0
    for p in pieces:
        spans.append((start, start + len(p)))
        start += len(p)
    stream = bytearray(b"".join(pieces))
    mutations = data.draw(st.lists(MUTATION, min_size=1, max_size=4))
    touched = set()
    # One mutation per position, applied from the end, so that every position refers to the
    # original stream.
    by_pos = {p % (len(stream) + (k == "insert")): (k, v) for k, p, v in mutations}
    for pos, (kind, value) in sorted(by_pos.items(), reverse=True):
        lo = hi = pos
        if kind == "delete" and fmt in BINARY:
            # Deleting any byte of a run of equal bytes gives the same stream: a frame's last CRC byte
            # equal to the next frame's first sync byte is as good as that sync byte deleted.
            while hi + 1 < len(stream) and stream[hi + 1] == stream[pos]:
                hi += 1
            while lo > 0 and stream[lo - 1] == stream[pos]:
                lo -= 1
        for i, (s, e) in enumerate(spans):
            # Binary frames: a byte inserted just before a frame is noise between frames. Text
            # lines: it becomes part of the line; and a hit on a newline joins the next line too.
            inside = (s < pos < e) if (kind == "insert" and fmt in BINARY) else (s <= hi and lo < e)
            if inside:
                touched.add(i)
                if fmt not in BINARY and kind != "insert" and pos == e - 1:
                    touched.add(i + 1)
        if kind == "flip":
            stream[pos] ^= 1 << (value % 8)
        elif kind == "insert":
            stream[pos:pos] = bytes([value])
        else:
            del stream[pos]
    if fmt in BINARY:
        stream += bytes(300)  # the link goes on: a false start claiming a long packet gets resolved
    cuts = data.draw(st.lists(st.integers(0, len(stream)), max_size=4))
    got, _ = decode(make_decoder(fmt), bytes(stream), cuts)
    untouched = [f for i, f in enumerate(frames) if i not in touched]
    assert is_subsequence(untouched, got)
    if fmt in BINARY:
        # A checksum keeps damaged frames out: only intact ones come through.
        assert is_subsequence(got, frames)


@pytest.mark.parametrize("fmt", FORMATS)
@FUZZ
@given(data=st.data())
def test_round_trip(fmt, data):
    frames = data.draw(st.lists(frames_of(fmt), max_size=10))
    enc = encoder(fmt, data.draw(st.sampled_from([1, 2])))
    stream = b"".join(enc.encode(f) for f in frames)
    if fmt == "mavlink":
        frames = [Frame(f.counts, f.device_time_us, None) for f in frames]
    assert decode(make_decoder(fmt), stream) == (frames, {})


@st.composite
def column_maps(draw):
    names = draw(st.lists(st.sampled_from([*CHANNELS, "t_us", "seq"]), unique=True, min_size=1))
    if not any(n in CHANNELS for n in names):
        names.append(draw(st.sampled_from(CHANNELS)))
    for _ in range(draw(st.integers(0, 2))):
        names.insert(draw(st.integers(0, len(names))), "skip")
    return names


@FUZZ
@given(columns=column_maps(), data=st.data())
def test_csv_round_trip_with_any_column_map(columns, data):
    present = [c in columns for c in CHANNELS]
    frames = data.draw(st.lists(st.builds(
        Frame, st.tuples(*[int32 if p else st.just(0) for p in present]),
        u32 if "t_us" in columns else st.none(), st.integers(0, 999) if "seq" in columns else st.none()), max_size=6))
    stream = b"".join(CsvEncoder(columns).encode(f) for f in frames)
    assert decode(CsvDecoder(",".join(columns), seq_modulo=1000), stream) == (frames, {})


@FUZZ
@given(mg=st.tuples(*[int16] * 3), mrad=st.tuples(*[int16] * 3), t_ms=u32, version=st.sampled_from([1, 2]))
def test_mavlink_scaled_imu_round_trip_in_decoder_units(mg, mrad, t_ms, version):
    counts = tuple(round(v * ACC_PER_MG) for v in mg) + tuple(v * GYRO_PER_MRAD for v in mrad)
    enc = MavlinkEncoder("SCALED_IMU", version=version)
    frame = Frame(counts, t_ms * 1000)
    assert decode(make_decoder("mavlink"), enc.encode(frame)) == ([frame], {})


@FUZZ
@given(acc=st.tuples(*[st.integers(-2 * 10**6, 2 * 10**6)] * 3), rate=st.tuples(*[st.integers(-8 * 10**6, 8 * 10**6)] * 3),
       t_us=st.integers(0, 2**64 - 1))
def test_mavlink_highres_round_trip_within_float32_precision(acc, rate, t_us):
    # HIGHRES_IMU carries float32: counts survive exactly up to ±200 m/s² and ±8 rad/s.
    frame = Frame(acc + rate, t_us)
    assert decode(make_decoder("mavlink"), MavlinkEncoder("HIGHRES_IMU").encode(frame)) == ([frame], {})


@pytest.mark.parametrize("fmt", FORMATS)
@FEW
@given(data=st.data())
def test_auto_recognises_each_format_after_leading_noise(fmt, data):
    noise = data.draw(st.binary(max_size=200))
    frames = data.draw(st.lists(frames_of(fmt), min_size=60, max_size=60))  # at least 512 bytes
    stream = noise + b"".join(encoder(fmt).encode(f) for f in frames)
    auto = AutoDecoder(clock=lambda: 0.0)
    got, _ = decode(auto, stream, data.draw(st.lists(st.integers(0, len(stream)), max_size=4)))
    # acc_gyro lines are valid csv only with the six-column map, where acc_gyro wins the tie.
    assert auto.chosen == fmt, auto.reason
    assert got == decode(make_decoder(fmt), stream)[0]
    assert is_subsequence(frames[1:], got)


def test_a_deleted_byte_equal_to_the_next_is_the_next_one_deleted():
    # The example hypothesis found: frame 1's last CRC byte is 0xA5, as is frame 2's first sync byte.
    # Deleting the CRC byte leaves frame 1 whole and breaks frame 2's sync: the same bytes either way.
    frames = [Frame((0,), 0, 0), Frame((60, -2907, 3649), 376, 498), Frame((0, 0, 0, 0, 0), 0, 0)]
    stream = bytearray(b"".join(make_encoder("frame").encode(f) for f in frames))
    assert stream[33] == stream[34] == 0xA5
    del stream[33]
    assert decode(make_decoder("frame"), bytes(stream) + bytes(300))[0] == frames[:2]
