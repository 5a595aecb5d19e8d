"""The stream's own flags configure a filter: a board without a Z gyro."""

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
