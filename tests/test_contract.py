"""The wire contract: key expressions, codec round trips, malformed payloads, frame conventions."""

import argparse
import json

import numpy as np
import pytest

from imubus_contract import codec, frames, keys, messages, service
from imubus_contract.messages import DTYPES, Kind, empty


def test_keys():
    assert keys.raw("imu0") == "imu/imu0/raw"
    assert keys.calibrated("imu0") == "imu/imu0/calibrated"
    assert keys.attitude("imu0", "starlino") == "imu/imu0/attitude/starlino"
    assert keys.truth("imu0") == "imu/imu0/truth"
    assert keys.status("imu0", "fuse") == "imu/imu0/status/fuse"
    assert keys.parse("imu/imu0/attitude/starlino") == ("imu0", "attitude", "starlino")
    assert keys.parse("imu/imu0/raw") == ("imu0", "raw", None)
    assert keys.status("imu0", keys.ANY) == "imu/imu0/status/*"
    for bad in ("", "a/b", "a*", "a b", "**", "$*"):
        with pytest.raises(ValueError):
            keys.raw(bad)
    with pytest.raises(ValueError):
        keys.parse("other/imu0/raw")


def _filled(kind, n, rng):
    batch = empty(kind, n)
    for name in batch.dtype.names:
        field = batch[name]
        if field.dtype.kind == "f":
            batch[name] = rng.normal(size=field.shape)
        else:
            info = np.iinfo(field.dtype)
            batch[name] = rng.integers(max(info.min, -2**62), min(info.max, 2**62), size=field.shape)
    return batch


@pytest.mark.parametrize("kind", list(Kind))
@pytest.mark.parametrize("n", [0, 1, 250])
def test_round_trip(kind, n):
    batch = _filled(kind, n, np.random.default_rng(n))
    payload = codec.encode(kind, batch)
    assert len(payload) == codec.HEADER_SIZE + n * DTYPES[kind].itemsize
    got_kind, got = codec.decode(payload, expected=kind)
    assert got_kind == kind
    assert got.tobytes() == batch.tobytes()
    got["flags"] = 1  # decoded batches are writable copies
    assert got.flags.writeable


def test_many_payloads_decode_as_one_array_skipping_the_malformed():
    rng = np.random.default_rng(3)
    batches = [_filled(Kind.ATTITUDE, n, rng) for n in (1, 0, 3, 1)]
    payloads = [codec.encode(Kind.ATTITUDE, b) for b in batches]
    payloads.insert(2, payloads[0][:-1])  # truncated
    payloads.insert(4, codec.encode(Kind.RAW, empty(Kind.RAW, 1)))  # another kind
    got, errors = codec.decode_many(payloads, Kind.ATTITUDE)
    assert got.tobytes() == b"".join(b.tobytes() for b in batches) and len(got) == 5
    assert len(errors) == 2 and "does not hold" in errors[0] and "RAW message where ATTITUDE" in errors[1]
    got["flags"] = 1
    assert codec.decode_many([], Kind.RAW)[0].dtype == DTYPES[Kind.RAW]


def test_header_is_little_endian_and_documented():
    batch = empty(Kind.RAW, 2)
    batch["seq"] = [1, 2]
    payload = codec.encode(Kind.RAW, batch)
    assert payload[:4] == b"IMUB" and payload[4] == codec.VERSION and payload[5] == Kind.RAW
    assert int.from_bytes(payload[6:8], "little") == DTYPES[Kind.RAW].itemsize == 52
    assert int.from_bytes(payload[8:12], "little") == 2
    assert int.from_bytes(payload[12:20], "little") == 1


def test_record_sizes_are_fixed():
    assert {k.name: d.itemsize for k, d in DTYPES.items()} == {
        "RAW": 52, "CALIBRATED": 80, "ATTITUDE": 164, "TRUTH": 84}


@pytest.mark.parametrize("mutate, message", [
    (lambda p: p[:5], "shorter than"),
    (lambda p: b"XXXX" + p[4:], "bad magic"),
    (lambda p: p[:4] + bytes([99]) + p[5:], "unsupported version 99"),
    (lambda p: p[:5] + bytes([77]) + p[6:], "unknown message kind 77"),
    (lambda p: p[:6] + (53).to_bytes(2, "little") + p[8:], "record size"),
    (lambda p: p[:-1], "does not hold"),
    (lambda p: p + b"\0", "does not hold"),
    (lambda p: p[:8] + (2**32 - 1).to_bytes(4, "little") + p[12:], "record limit"),
])
def test_malformed_payloads_raise_codec_error(mutate, message):
    payload = codec.encode(Kind.RAW, empty(Kind.RAW, 3))
    with pytest.raises(codec.CodecError, match=message):
        codec.decode(mutate(payload))


def test_wrong_kind_is_refused():
    payload = codec.encode(Kind.RAW, empty(Kind.RAW, 1))
    with pytest.raises(codec.CodecError, match="RAW message where CALIBRATED"):
        codec.decode(payload, expected=Kind.CALIBRATED)


def test_encode_refuses_wrong_dtype():
    with pytest.raises(TypeError):
        codec.encode(Kind.RAW, empty(Kind.CALIBRATED, 1))


def test_random_bytes_never_escape_as_other_errors():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        blob = rng.integers(0, 256, size=int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
        if rng.random() < 0.5:
            blob = b"IMUB\x01" + blob
        try:
            codec.decode(blob)
        except codec.CodecError:
            pass


def test_frames_conventions():
    # Level: up is +z, identity quaternion.
    np.testing.assert_allclose(frames.quat_from_up([0, 0, 1]), [1, 0, 0, 0], atol=1e-15)
    # Roll +90° about x: the sensor's +y axis points up.
    up = np.array([0.0, 1.0, 0.0])
    roll, pitch = frames.roll_pitch_from_up(up)
    assert roll == pytest.approx(np.pi / 2) and pitch == pytest.approx(0)
    np.testing.assert_allclose(frames.up_from_quat(frames.quat_from_up(up)), up, atol=1e-12)
    rng = np.random.default_rng(3)
    ups = rng.normal(size=(100, 3))
    ups /= np.linalg.norm(ups, axis=1, keepdims=True)
    q = frames.quat_from_up(ups)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(frames.up_from_quat(q), ups, atol=1e-12)
    assert frames.angle_between([1, 0, 0], [0, 1, 0]) == pytest.approx(np.pi / 2)


def test_contract_document_matches_the_dtypes():
    """docs/contract.md's record tables state the same offsets and sizes as messages.py."""
    import re
    from pathlib import Path

    doc = (Path(__file__).parents[1] / "docs" / "contract.md").read_text()
    for kind, dtype in DTYPES.items():
        section = re.search(rf"### Kind {int(kind)}, {kind.name} \((\d+) bytes\)(.*?)(?=\n### |\Z)", doc, re.S)
        assert section, f"no section for {kind.name}"
        assert int(section.group(1)) == dtype.itemsize
        rows = re.findall(r"^\| (\d+) \| (\w+)(?:\[(\d)\])? \| `(\w+)`", section.group(2), re.M)
        own = [n for n in dtype.names if n not in ("seq", "t_sensor_ns", "t_host_ns", "flags")]
        assert [r[3] for r in rows] == own
        for offset, typ, count, name in rows:
            assert dtype.fields[name][1] == int(offset), name
            size = {"f64": 8, "i32": 4, "u32": 4}[typ] * int(count or 1)
            assert dtype.fields[name][0].itemsize == size, name


def test_payloads_over_the_limits_are_refused_unread():
    from imubus_contract.messages import Kind

    assert codec.max_records(Kind.RAW) == codec.MAX_RECORDS
    assert codec.max_records(Kind.ATTITUDE) * 164 + codec.HEADER_SIZE <= codec.MAX_PAYLOAD_BYTES
    big = messages.empty(Kind.RAW, codec.MAX_RECORDS + 5)
    with pytest.raises(ValueError, match="split the batch"):
        codec.encode(Kind.RAW, big)
    parts = codec.encode_split(Kind.RAW, big)
    assert [len(codec.decode(p)[1]) for p in parts] == [codec.MAX_RECORDS, 5]
    header = codec.encode(Kind.RAW, messages.empty(Kind.RAW, 0))[:8]
    lying = header + (codec.MAX_RECORDS + 1).to_bytes(4, "little") + bytes(52 * (codec.MAX_RECORDS + 1))
    with pytest.raises(codec.CodecError, match="record limit"):
        codec.decode(lying)
    with pytest.raises(codec.CodecError, match="byte limit"):
        codec.decode(bytes(codec.MAX_PAYLOAD_BYTES + 1))

    with pytest.raises(codec.CodecError, match="byte limit"):
        codec.payload_of(type("S", (), {"key_expr": "imu/d/raw", "payload": _Sized(codec.MAX_PAYLOAD_BYTES + 1)})())


class _Sized:
    """A payload of a given size whose bytes must not be read."""

    def __init__(self, size):
        self.size = size

    def __len__(self):
        return self.size

    def to_bytes(self):
        raise AssertionError("an oversized payload must not be read")


def test_status_reports_signed_by_a_key_are_told_from_forged_ones():
    from imubus_contract.service import sign, signed_by

    key = b"k" * 32
    report = json.loads(json.dumps(sign({"service": "acquire", "rates_hz": {"x": 0.1}, "time_ns": 5}, key)))
    assert signed_by(report, key)
    assert not signed_by(report, b"other key")
    assert not signed_by({**report, "state": "stopped"}, key)  # any change breaks it
    assert not signed_by({"service": "acquire"}, key)


def test_status_latency_covers_every_sample_of_batches_of_one_and_of_many(monkeypatch):
    svc = service.Service("x", argparse.Namespace(device="d", log_level="WARNING", duration=None, status_period=1.0))
    monkeypatch.setattr(service.time, "time_ns", lambda: 10_000_000)
    one, many = empty(Kind.CALIBRATED, 1), empty(Kind.CALIBRATED, 3)
    one["t_host_ns"], many["t_host_ns"] = 9_000_000, [8_000_000, 7_000_000, 6_000_000]
    svc.observe_latency(one["t_host_ns"], (("samples", 1), ("batches", 1)))
    svc.observe_latency(many["t_host_ns"], (("samples", 3), ("batches", 1)))
    many["t_host_ns"] = 0  # what was observed is kept, not the message it came from
    status = svc.status()
    latency = status["latency_ms"]
    assert latency["n"] == 4 and latency["p50"] == pytest.approx(2.5)  # 1, 2, 3 and 4 ms
    assert status["counters"] == {"samples": 4, "batches": 2}  # counted with the latency, as a stage does
    assert "latency_ms" not in svc.status()  # each report covers the batches since the one before


def test_a_payloads_first_fields_are_read_without_numpy():
    batch = empty(Kind.ATTITUDE, 2)
    batch["seq"], batch["t_sensor_ns"], batch["t_host_ns"], batch["flags"] = [7, 8], [-5, 6], [2**62, 1], [3, 4]
    payload = codec.encode(Kind.ATTITUDE, batch)
    assert codec.first_seq_and_flags(payload) == (7, 3)
    assert codec.count(payload) == 2 and codec.count(batch) == 2 and codec.check(payload, Kind.ATTITUDE) == 2
    one = codec.encode(Kind.ATTITUDE, batch[:1])
    assert type(codec.t_host_ns(one)) is int and codec.t_host_ns(one) == 2**62
    np.testing.assert_array_equal(codec.t_host_ns(payload), [2**62, 1])
    np.testing.assert_array_equal(codec.t_host_ns(batch), [2**62, 1])
    assert codec.records(payload).tobytes() == batch.tobytes() and not codec.records(payload).flags.writeable
    made = codec.new_payload(Kind.ATTITUDE, 2)
    codec.records(made)[:] = batch  # writable: a payload filled in place
    assert bytes(made) == payload
    with pytest.raises(codec.CodecError, match="CALIBRATED"):
        codec.check(payload, Kind.CALIBRATED)


@pytest.mark.parametrize("kind", list(Kind))
def test_a_payload_of_one_record_is_made_and_told_by_its_header_alone(kind):
    made = codec.new_payload(kind, 1)
    assert bytes(made) == codec.encode(kind, empty(kind, 1)) and codec.check(bytes(made), kind) == 1
    codec.records(made)["seq"] = 5  # each one its own: filling one leaves the next zeroed
    assert codec.records(codec.new_payload(kind, 1))["seq"][0] == 0
    valid = bytes(made)
    for at in range(codec.HEADER_SIZE):  # any other header byte is refused, as for any other payload
        for value in (valid[at] ^ 0x01, valid[at] ^ 0x80):
            with pytest.raises(codec.CodecError):
                codec.check(valid[:at] + bytes([value]) + valid[at + 1:], kind)
    for wrong in (valid[:-1], valid + b"\0"):
        with pytest.raises(codec.CodecError, match="does not hold"):
            codec.check(wrong, kind)
    other = Kind.RAW if kind != Kind.RAW else Kind.ATTITUDE
    with pytest.raises(codec.CodecError, match=f"where {other.name} was expected"):
        codec.check(valid, other)
