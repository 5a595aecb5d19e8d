"""The live path, CALIBRATED records in and ATTITUDE records out (Runner.fuse), gives what run() and records()
give for the same messages, for every filter a live fuse runs: one compiled call does their work."""

import argparse

import numpy as np
import pytest

from imubus_contract import codec, messages
from imubus_contract.service import Service
from imubus_contract.messages import ACC_SATURATED, GYRO_SATURATED, GYRO_Z_ABSENT, RESTART
from imubus_fuse import attitude, filters, service

LIVE = [n for n in filters.names() if not filters.create(n).offline_only]


def _stream(kind: str, n=900, rate=300.0) -> np.ndarray:
    """A turning, shaken sensor as CALIBRATED records; 'faults', 'restarts' or 'no z gyro' add what they say."""
    rng = np.random.default_rng(11)
    s = np.arange(n) / rate
    b = messages.empty(messages.Kind.CALIBRATED, n)
    b["seq"] = np.arange(n)
    b["t_sensor_ns"] = np.round(s * 1e9).astype(np.int64)
    b["t_host_ns"] = b["t_sensor_ns"] + 1_700_000_000_000_000_000
    b["gyro"] = np.column_stack([np.sin(0.7 * s), 0.5 * np.cos(0.3 * s), 0.2 * np.sin(1.1 * s)])
    b["acc"] = np.array([0.5, 3.0, 9.3]) + rng.normal(0, 0.4, (n, 3))
    b["calibration_id"] = 5
    if kind == "faults":
        b["gyro"][100:103] = np.nan
        b["acc"][200] = 0.0
        b["flags"][300:320] |= ACC_SATURATED
        b["flags"][400:405] |= GYRO_SATURATED
        b["t_sensor_ns"][500:] += 3_000_000_000  # a time jump
        b["t_sensor_ns"][700] = b["t_sensor_ns"][699]  # time not increasing
    elif kind == "restarts":
        b["flags"][[0, 450]] |= RESTART
        b["t_sensor_ns"][450:] -= 1_000_000_000  # the source started again: its time went back
        b["calibration_id"][600:] = 6
        b["calibration_id"][800:] = 7
    elif kind == "no z gyro":
        b["flags"] |= GYRO_Z_ABSENT
        b["gyro"][:, 2] = 0.0
    return b


def _messages(stream: np.ndarray, rng) -> list[np.ndarray | bytes]:
    """The stream cut into messages of 1 to 17 samples, half of them payloads (as the live service fuses them)."""
    parts, i = [], 0
    while i < len(stream):
        part = stream[i:i + int(rng.choice([1, 1, 1, 2, 5, 17]))]
        i += len(part)
        parts.append(codec.encode(messages.Kind.CALIBRATED, part) if rng.random() < 0.5 else part)
    return parts


@pytest.mark.parametrize("kind", ["clean", "faults", "restarts", "no z gyro"])
@pytest.mark.parametrize("name", LIVE)
def test_fuse_equals_run_and_records_message_by_message(name, kind):
    stream = _stream(kind)
    arrays, live = attitude.Runner(filters.create(name)), attitude.Runner(filters.create(name))
    expected, got = [], []
    for m in _messages(stream, np.random.default_rng(3)):
        records = m if isinstance(m, np.ndarray) else codec.decode(m)[1]
        result = arrays.run(records["t_sensor_ns"], records["gyro"], records["acc"], records["flags"],
                            records["calibration_id"])
        expected.append(attitude.records(result, records))
        if isinstance(m, np.ndarray):
            got.append(live.fuse(m))
        else:  # into an ATTITUDE payload
            got.append(codec.view(live.fuse(m, codec.new_payload(messages.Kind.ATTITUDE, len(records))))[1])
    assert np.concatenate(got).tobytes() == np.concatenate(expected).tobytes()
    assert (live.restarts, live.stream_restarts) == (arrays.restarts, arrays.stream_restarts)
    assert live.filter.rejected == arrays.filter.rejected
    assert live.filter.params == arrays.filter.params  # 'no z gyro' switched gyro_z_absent on in both, where it exists
    assert live.filter.up == arrays.filter.up and live.filter.quaternion == arrays.filter.quaternion
    if kind == "restarts":
        assert (live.restarts, live.stream_restarts) == (2, 1)
    if kind == "faults":
        assert sum(live.filter.rejected.values()) > 0


def test_an_empty_message_gives_no_records():
    runner = attitude.Runner(filters.create(LIVE[0]))
    assert len(runner.fuse(messages.empty(messages.Kind.CALIBRATED, 0))) == 0


def test_a_batch_larger_than_a_payload_is_published_in_parts(monkeypatch):
    # A worker that fell behind merges its queued batches; what one ATTITUDE payload cannot hold goes in the next.
    monkeypatch.setattr(service, "MOST_ATTITUDE", 400)
    sent = []
    publisher = argparse.Namespace(put=sent.append)
    svc = Service("fuse", argparse.Namespace(device="parts", log_level="WARNING", duration=None, status_period=1.0))
    svc.session = argparse.Namespace(declare_publisher=lambda *a, **k: publisher)
    pipeline = service.Pipeline(svc, filters.create("inertial"), None, 10)
    batch = _stream("restarts")
    pipeline.fuse(codec.encode(messages.Kind.CALIBRATED, batch), len(batch))  # as a payload
    parts = [codec.decode(bytes(p), expected=messages.Kind.ATTITUDE)[1] for p in sent]
    assert [len(p) for p in parts] == [400, 400, 100]
    expected = attitude.Runner(filters.create("inertial")).fuse(batch)
    expected["flags"][0] |= RESTART  # the stream's first sample
    np.testing.assert_array_equal(np.concatenate(parts), expected)
    assert pipeline.samples == svc.counters["samples"] == 900 and svc.counters["batches"] == 1
