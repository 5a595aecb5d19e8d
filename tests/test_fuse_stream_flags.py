"""The stream configures a filter: a board without a Z gyro; a new calibration restarts it."""

import numpy as np
import pytest

from imubus_contract.messages import GYRO_Z_ABSENT
from imubus_fuse import attitude, filters

WITH_OPTION = [n for n in filters.names() if hasattr(filters.create(n).params, "gyro_z_absent")]


def _stream(n=600, rate=200.0):
    rng = np.random.default_rng(5)
    t = np.round(np.arange(n) / rate * 1e9).astype(np.int64)
    gyro = rng.normal(0, 0.01, (n, 3))
    gyro[:, 2] = 0.0  # what a 2-axis board's calibrated stream carries
    acc = np.tile([0.0, 3.0, 9.33], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    return t, gyro, acc


def test_some_filters_have_the_option():
    assert {"kalman", "inertial"} <= set(WITH_OPTION)


@pytest.mark.parametrize("name", WITH_OPTION)
def test_a_stream_without_z_gyro_sets_gyro_z_absent(name):
    t, gyro, acc = _stream()
    flags = np.full(len(t), GYRO_Z_ABSENT, dtype=np.uint32)
    runner = attitude.Runner(filters.create(name))
    got = runner.run(t, gyro, acc, flags)
    assert runner.filter.params.gyro_z_absent is True
    explicit = attitude.Runner(filters.create(name, ["gyro_z_absent=true"])).run(t, gyro, acc, flags)
    np.testing.assert_array_equal(got.up, explicit.up)


@pytest.mark.parametrize("name", WITH_OPTION)
def test_a_stream_with_z_gyro_keeps_the_setting(name):
    t, gyro, acc = _stream()
    runner = attitude.Runner(filters.create(name))
    runner.run(t, gyro, acc, np.zeros(len(t), dtype=np.uint32))
    assert runner.filter.params.gyro_z_absent is False


def _biased_start(n=800, change=300):
    """A still, tilted sensor whose first `change` samples carry a 7 deg/s gyro error (an unmeasured zero)."""
    t, gyro, acc = _stream(n)
    gyro[:change, 0] += np.radians(7.0)
    ids = np.where(np.arange(n) < change, 0, 0x1234).astype(np.uint32)
    return t, gyro, acc, ids


@pytest.mark.parametrize("name", filters.names())
def test_a_new_calibration_restarts_the_filter_at_that_sample(name):
    t, gyro, acc, ids = _biased_start()
    runner = attitude.Runner(filters.create(name))
    got = runner.run(t, gyro, acc, None, ids)
    fresh = attitude.run(filters.create(name), t[300:], gyro[300:], acc[300:])
    np.testing.assert_array_equal(got.up[300:], fresh.up)
    assert runner.restarts == 1


@pytest.mark.parametrize("cut", [1, 299, 300, 301, 799])
def test_the_restart_does_not_depend_on_batching(cut):
    t, gyro, acc, ids = _biased_start()
    whole = attitude.Runner(filters.create("vqf")).run(t, gyro, acc, None, ids)
    runner = attitude.Runner(filters.create("vqf"))
    parts = [runner.run(t[s], gyro[s], acc[s], None, ids[s]) for s in (slice(0, cut), slice(cut, None))]
    np.testing.assert_array_equal(whole.up, np.concatenate([p.up for p in parts]))
    assert runner.restarts == 1


def test_without_a_restart_the_old_zero_lingers():
    # What the restart is for: VQF (a 3 s time constant) is still degrees off a second after the change.
    t, gyro, acc, ids = _biased_start()
    up = np.array([0.0, 3.0, 9.33]) / np.hypot(3.0, 9.33)
    err = {}
    for label, cal in (("kept", None), ("restarted", ids)):
        res = attitude.Runner(filters.create("vqf")).run(t, gyro, acc, None, cal)
        err[label] = np.degrees(np.arccos(np.clip(res.up[300:] @ up, -1, 1)))[200]
    assert err["kept"] > 2.0 and err["restarted"] < 0.5, err
