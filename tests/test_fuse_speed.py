"""Every filter's batch path equals update() sample by sample; prints the offline speed of each (no timing asserts)."""

import math
import time

import numpy as np
import pytest

from imubus_contract.messages import ACC_SATURATED, GYRO_SATURATED, HAS_BIAS, INPUT_REJECTED
from imubus_fuse import attitude, filters

LIVE = [name for name in filters.names() if not filters.get(name).offline_only]
NAN, INF = math.nan, math.inf


def _per_sample(f, t, gyro, acc, in_flags):
    """The reference: update() for each sample, dt since the last accepted one (what Runner did per sample)."""
    f.reset()
    n = len(t)
    up, q, bias, flags = np.zeros((n, 3)), np.zeros((n, 4)), np.zeros((n, 3)), np.zeros(n, dtype=np.uint32)
    t_last = None
    for i in range(n):
        dt = 0.0 if t_last is None else (t[i] - t_last) * 1e-9
        fl = f.update(gyro[i].tolist(), acc[i].tolist(), dt, not in_flags[i] & ACC_SATURATED,
                      not in_flags[i] & GYRO_SATURATED)
        if not fl & INPUT_REJECTED:
            t_last = t[i]
        flags[i], up[i] = fl, f.up
        q[i] = f.quaternion
        if fl & HAS_BIAS:
            bias[i] = f.bias
    return up, q, bias, flags


def _hostile(seed, n=3000):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.integers(1_000_000, 20_000_000, n))  # ns, 1-20 ms apart
    t[rng.random(n) < 0.02] -= 30_000_000  # back in time, within max_dt: rejected
    t[rng.integers(n)] += 3_000_000_000  # a jump: re-initialises
    up_true = np.array([0.2, -0.3, 0.93]) / np.linalg.norm([0.2, -0.3, 0.93])
    acc = 9.81 * up_true + rng.normal(0, 2.0, (n, 3))
    gyro = rng.normal(0, 1.0, (n, 3))
    pool = [NAN, INF, -INF, 0.0, 1e308, 1e-310]
    for k in np.flatnonzero(rng.random(n) < 0.05):
        (gyro, acc)[rng.integers(2)][k, rng.integers(3)] = pool[rng.integers(len(pool))]
    acc[rng.random(n) < 0.01] = 0.0
    in_flags = np.zeros(n, dtype=np.uint32)
    in_flags[rng.random(n) < 0.05] |= ACC_SATURATED
    in_flags[rng.random(n) < 0.05] |= GYRO_SATURATED
    return t, gyro, acc, in_flags


@pytest.mark.parametrize("name", LIVE)
@pytest.mark.parametrize("seed", [0, 1])
def test_run_batch_equals_update_sample_by_sample(name, seed):
    t, gyro, acc, in_flags = _hostile(seed)
    ref = filters.create(name)
    up, q, bias, flags = _per_sample(ref, t, gyro, acc, in_flags)
    f = filters.create(name)
    runner = attitude.Runner(f)
    # Uneven batches: the state and the time of the last accepted sample carry over between them.
    cuts = [0, 1, 7, 500, 501, 1700, len(t)]
    parts = [runner.run(t[a:b], gyro[a:b], acc[a:b], in_flags[a:b]) for a, b in zip(cuts, cuts[1:])]
    got_flags = np.concatenate([p.flags for p in parts])
    assert np.array_equal(got_flags, flags)
    for field, want in (("up", up), ("q", q), ("bias", bias)):
        np.testing.assert_allclose(np.concatenate([getattr(p, field) for p in parts]), want, atol=1e-9, rtol=0,
                                   err_msg=field)
    assert f.rejected == ref.rejected
    assert f.rejected["time_jump"] >= 1 and f.rejected["time_not_increasing"] > 0
    np.testing.assert_allclose(f.up, ref.up, atol=1e-9, rtol=0)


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
