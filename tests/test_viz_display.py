"""viz at a display rate: min/max envelopes per bucket, open buckets kept for the next flush, the options."""

import argparse

import numpy as np
import pytest

from imubus_contract.messages import RESTART, Kind, empty
from imubus_viz import display, service
from imubus_viz.outlets import Outlet


def _calibrated(n, rate_hz=1000.0, start=0):
    b = empty(Kind.CALIBRATED, n)
    b["seq"] = np.arange(start, start + n)
    b["t_sensor_ns"] = (np.arange(start, start + n) * 1e9 / rate_hz).astype(np.int64)
    b["t_host_ns"] = b["t_sensor_ns"] + 1_700_000_000_000_000_000
    return b


def test_each_bucket_keeps_its_extremes_in_time_order_and_its_first_and_last_samples():
    b = _calibrated(100)  # 100 ms at 1 kHz: ten 10 ms buckets at 100 Hz
    b["acc"][:, 0] = np.sin(np.arange(100) / 5.0)
    b["acc"][37, 0] = 50.0  # a one-sample spike survives
    b["gyro"][:, 2] = -np.arange(100)  # falling: the maximum comes first in every bucket
    b["flags"][55] = RESTART
    out = display.envelope(b, "calibrated", 100.0)
    assert len(out) == 20
    assert list(out["seq"]) == [s for k in range(10) for s in (10 * k, 10 * k + 9)]  # real samples' times
    assert out["acc"][:, 0].max() == 50.0
    for k in range(10):
        seg = b["acc"][10 * k:10 * k + 10, 0]
        pair = out["acc"][2 * k:2 * k + 2, 0]
        assert sorted(pair) == [seg.min(), seg.max()]
        assert (pair[0] == seg.min()) == (seg.argmin() <= seg.argmax())
    assert list(out["gyro"][:2, 2]) == [0, -9]
    assert out["flags"][10] & RESTART and out["flags"][11] & RESTART  # bucket 5 carries the flag on both rows


def test_a_rate_of_zero_or_a_single_sample_keeps_every_row():
    b = _calibrated(7)
    assert display.envelope(b, "calibrated", 0.0) is b
    one = display.envelope(b[:1], "calibrated", 30.0)
    assert len(one) == 1


def test_a_clock_that_jumps_back_starts_new_buckets():
    b = _calibrated(40)
    b["t_sensor_ns"][20:] -= 10_000_000_000
    out = display.envelope(b, "calibrated", 100.0)
    assert len(out) == 8 and list(out["seq"]) == [0, 9, 10, 19, 20, 29, 30, 39]


def test_the_open_bucket_waits_for_the_next_flush_unless_final():
    outlet = Outlet("t", drawer=None, rate_hz=100.0)
    outlet.add("calibrated", None, _calibrated(15))  # 0..14 ms: bucket 0 complete, bucket 1 open
    (kind, name, rows), = outlet.take()
    assert (kind, name) == ("calibrated", None) and list(rows["seq"]) == [0, 9]
    outlet.add("calibrated", None, _calibrated(10, start=15))  # 15..24 ms closes bucket 1
    (_, _, rows), = outlet.take()
    assert list(rows["seq"]) == [10, 19]
    (_, _, rows), = outlet.take(final=True)
    assert list(rows["seq"]) == [20, 24]
    assert outlet.take(final=True) == []


def test_1khz_becomes_twice_the_display_rate():
    b = _calibrated(10_000)  # 10 s
    out = display.envelope(b, "calibrated", 30.0)
    assert 590 <= len(out) <= 602


@pytest.mark.parametrize("text, limit", [("256MB", "256MB"), ("1 GiB", "1GiB"), ("10%", "10%"),
                                         ("10s", "600kB"), ("60s", "3600kB"), ("1h", "216000kB")])
def test_viewer_history_takes_a_size_or_a_duration(text, limit):
    args = service.build_parser().parse_args(["--viewer-history", text])
    assert service.server_memory_limit(args) == limit


@pytest.mark.parametrize("argv", [["--viewer-history", "forever"], ["--viewer-history", "0s"],
                                  ["--display-rate", "-1"], ["--rrd-rate", "fast"]])
def test_bad_rates_and_histories_are_refused(argv, capsys):
    p = service.build_parser()
    with pytest.raises(SystemExit) as e:
        p.parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and argv[0] in err[0]


def test_history_type_errors_say_what_is_accepted():
    with pytest.raises(argparse.ArgumentTypeError, match="memory size .* duration"):
        service.history("lots")
