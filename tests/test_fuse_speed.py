"""Prints the offline speed of every filter through the batch path (no timing asserts; bench/fusion_speed.py
has the figures, test_fuse_conformance the batch path's equality with update())."""

import time

import numpy as np
import pytest

from imubus_fuse import attitude, filters


@pytest.mark.parametrize("name", filters.names())
def test_print_offline_speed(name):
    n = 20_000
    rng = np.random.default_rng(3)
    t = np.arange(n) * 3_500_000
    gyro = rng.normal(0, 0.5, (n, 3))
    acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.5, (n, 3))
    f = filters.create(name)
    attitude.run(f, t[:100], gyro[:100], acc[:100])  # compiled code loaded before the clock starts
    start = time.perf_counter()
    res = attitude.run(f, t, gyro, acc)
    rate = n / (time.perf_counter() - start)
    print(f"\n{name}: {rate:,.0f} samples/s")
    assert np.all(np.isfinite(res.up)) and np.allclose(np.linalg.norm(res.up, axis=1), 1, atol=1e-9)
