"""Properties every registered filter must have, on random and hostile input."""

import math

import numpy as np
import pytest

from imubus_contract import codec, frames, messages
from imubus_contract.messages import ACC_IGNORED, ACC_SATURATED, GAP, HAS_BIAS, INPUT_REJECTED, Kind
from imubus_fuse import attitude, filters
from imubus_fuse.filters.base import REASONS
from imubus_fuse.filters.library import LibraryFilter

ALGORITHMS = filters.names()
LIVE = [n for n in ALGORITHMS if not filters.get(n).offline_only]  # update() one sample at a time
G = 9.81
NAN, INF = math.nan, math.inf
LEVEL = (0.0, 0.0, G)
STILL = (0.0, 0.0, 0.0)


def _unit(v, tol=1e-9):
    v = np.asarray(v, dtype=float)
    return bool(np.all(np.isfinite(v)) and abs(np.linalg.norm(v) - 1) < tol)


def _check_outputs(f):
    up, q = np.array(f.up), np.array(f.quaternion)
    assert _unit(up) and _unit(q), (up, q)
    # q is sensor-to-earth: the sensor's up direction is mapped onto earth z.
    np.testing.assert_allclose(frames.up_from_quat(q), up, atol=1e-9)


def test_an_offline_filter_refuses_one_sample_at_a_time():
    for name in set(ALGORITHMS) - set(LIVE):
        with pytest.raises(TypeError, match="offline-only"):
            filters.create(name).update(STILL, LEVEL, 0.0)


def test_registry_lists_every_module():
    assert "starlino" in ALGORITHMS
    for name in ALGORITHMS:
        cls = filters.get(name)
        assert cls.name == name and issubclass(cls.Params, filters.Params)
    with pytest.raises(ValueError, match="available: .*starlino"):
        filters.get("nope")


@pytest.mark.parametrize("name", LIVE)
def test_before_the_first_usable_accelerometer_sample_up_is_z(name):
    f = filters.create(name)
    assert f.up == (0.0, 0.0, 1.0) and np.allclose(f.quaternion, [1, 0, 0, 0])
    assert f.update(STILL, (NAN, 0, G), 0.0) & INPUT_REJECTED
    assert f.update(STILL, (0, 0, 0), 0.0) & INPUT_REJECTED
    assert f.update(STILL, (50.0, 0, 0), 0.0, acc_trusted=False) & ACC_IGNORED
    assert f.up == (0.0, 0.0, 1.0) and not f.initialised
    f.update(STILL, (0, G, 0), 0.0)  # the first usable reading initialises: up = normalised acc
    np.testing.assert_allclose(f.up, [0, 1, 0], atol=1e-12)


# (gyro rad/s, acc m/s², dt s, reason the base guard must count, or None)
HOSTILE = [
    (STILL, (1.0, 2.0, 9.0), 0.0, None),  # initialises
    ((0.1, 0.2, 0.3), (1.0, 2.0, 9.0), 0.01, None),
    (STILL, (0.0, 0.0, 0.0), 0.01, "acc_zero"),
    ((NAN, 0, 0), LEVEL, 0.01, "gyro_nonfinite"),
    ((0, -INF, 0), LEVEL, 0.01, "gyro_nonfinite"),
    (STILL, (INF, 0, 0), 0.01, "acc_nonfinite"),
    (STILL, (0, NAN, 0), 0.01, "acc_nonfinite"),
    ((1e300, 0, 0), LEVEL, 0.01, "gyro_absurd"),
    ((0, 0, 101.0), LEVEL, 0.01, "gyro_absurd"),
    (STILL, (1e300, 1e300, 0), 0.01, "acc_absurd"),
    (STILL, (0, 0, -1001.0), 0.01, "acc_absurd"),
    (STILL, LEVEL, 0.0, "time_not_increasing"),
    (STILL, LEVEL, -0.005, "time_not_increasing"),
    (STILL, LEVEL, NAN, "time_not_increasing"),
    ((2.0, -3.0, 1.0), (3.0, -4.0, 5.0), 0.02, None),
    (STILL, (1e-300, 0, 0), 0.01, None),  # tiny but a direction
    ((0.5, 0, 0), (0, 9.0, 1.0), 5.0, "time_jump"),  # re-initialises
    (STILL, (9.0, 0, 1.0), -5.0, "time_jump"),  # a clock jumping back re-initialises too
    ((99.0, 0, 0), (999.0, 0, 0), 1.0, None),  # extreme but inside the limits
]


@pytest.mark.parametrize("name", LIVE)
def test_hostile_input_is_counted_and_never_breaks_the_output(name):
    f = filters.create(name)
    expected = dict.fromkeys(REASONS, 0)
    for gyro, acc, dt, reason in HOSTILE:
        before = f.up
        flags = f.update(gyro, acc, dt)
        _check_outputs(f)
        if reason is not None:
            expected[reason] += 1
        if reason == "time_jump":
            assert flags & GAP and not flags & INPUT_REJECTED
            np.testing.assert_allclose(f.up, np.array(acc) / np.linalg.norm(acc), atol=1e-9)
        elif reason is not None:
            assert flags & INPUT_REJECTED and f.up == before  # state unchanged, previous output
        else:
            assert not flags & INPUT_REJECTED
        assert f.rejected == expected, (gyro, acc, dt)


@pytest.mark.parametrize("name", ALGORITHMS)
def test_time_going_backwards_through_the_runner(name):
    t = np.array([0, 10, 20, 15, 20, 30, 5000, 5010], dtype=np.int64) * 1_000_000  # ns
    gyro = np.zeros((len(t), 3))
    acc = np.tile(LEVEL, (len(t), 1))
    res = attitude.run(filters.create(name), t, gyro, acc)
    rejected = (res.flags & INPUT_REJECTED) != 0
    # 15 < 20 and 20 == 20 are refused; 30 follows the last accepted 20; 5 s later is a jump.
    assert rejected.tolist() == [False, False, False, True, True, False, False, False]
    assert res.flags[6] & GAP
    assert np.all(np.isfinite(res.up)) and np.allclose(np.linalg.norm(res.up, axis=1), 1, atol=1e-9)


def _random_stream(seed, n=1500):
    rng = np.random.default_rng(seed)
    gyro = rng.normal(0, 3.0, (n, 3))
    acc = rng.normal(0, 10.0, (n, 3))
    dt = rng.uniform(1e-4, 0.05, n)
    bad = rng.random(n) < 0.1
    pool = [NAN, INF, -INF, 0.0, 1e308, -1e308, 1e-310]
    for k in np.flatnonzero(bad):
        target = (gyro, acc)[rng.integers(2)]
        target[k, rng.integers(3)] = pool[rng.integers(len(pool))]
    dt[rng.random(n) < 0.03] = 0.0
    dt[rng.random(n) < 0.01] = 3.0
    trusted = rng.random(n) > 0.1
    return gyro, acc, dt, trusted


@pytest.mark.parametrize("name", LIVE)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_input_keeps_unit_finite_outputs(name, seed):
    gyro, acc, dt, trusted = _random_stream(seed)
    f = filters.create(name)
    for k in range(len(dt)):
        f.update(gyro[k], acc[k], dt[k], bool(trusted[k]))
        _check_outputs(f)
    assert sum(f.rejected.values()) > 0
    assert set(f.rejected) == set(REASONS)


@pytest.mark.parametrize("name", ALGORITHMS)
def test_runner_outputs_are_unit_and_finite(name):
    gyro, acc, dt, trusted = _random_stream(7)
    t = np.cumsum(dt)
    in_flags = np.where(trusted, 0, ACC_SATURATED).astype(np.uint32)
    res = attitude.run(filters.create(name), t, gyro, acc, in_flags)
    for a in (res.up, res.q):
        assert np.all(np.isfinite(a)) and np.allclose(np.linalg.norm(a, axis=1), 1, atol=1e-9)
    rec = attitude.records(res)
    for field in rec.dtype.names:
        assert np.all(np.isfinite(rec[field])), field
    # An untrusted accelerometer is always ignored; a filter may also ignore a trusted one (its own
    # linear-acceleration gate), but never on a rejected sample, which changes nothing at all.
    ignored = (res.flags & ACC_IGNORED) != 0
    accepted = (res.flags & INPUT_REJECTED) == 0
    assert np.array_equal(ignored & ~trusted, ~trusted & accepted)
    assert not np.any(ignored & ~accepted)


def _static(n, up_true, seed=0, start=None):
    rng = np.random.default_rng(seed)
    acc = G * np.asarray(up_true) + rng.normal(0, 0.2, (n, 3))
    if start is not None:
        acc[0] = G * np.asarray(start)
    gyro = rng.normal(0, 0.005, (n, 3))
    return np.arange(n) * 0.01, gyro, acc


@pytest.mark.parametrize("name", ALGORITHMS)
def test_static_convergence_from_a_wrong_start(name):
    up_true = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    t, gyro, acc = _static(3000, up_true, start=[1.0, 0.0, 0.0])  # the first reading is 60° off
    res = attitude.run(filters.create(name), t, gyro, acc)
    if name in LIVE:
        assert math.degrees(frames.angle_between(res.up[0], up_true)) > 50
    else:  # a smoother's first estimate has already seen the readings after it
        assert math.degrees(frames.angle_between(res.up[0], up_true)) < 45
    assert math.degrees(frames.angle_between(res.up[-1], up_true)) < 1.0


@pytest.mark.parametrize("name", LIVE)
def test_untrusted_accelerometer_follows_the_gyro(name):
    f = filters.create(name)
    for k in range(200):
        f.update(STILL, LEVEL, 0.01 if k else 0.0)
    for _ in range(50):  # 0.5 s at 1 rad/s about X, the accelerometer saturated and wrong
        flags = f.update((1.0, 0, 0), (NAN, 500.0, 0), 0.01, acc_trusted=False)
        assert flags & ACC_IGNORED and not flags & INPUT_REJECTED
    assert math.degrees(frames.angle_between(f.up, [0, math.sin(0.5), math.cos(0.5)])) < 2.0


@pytest.mark.parametrize("name", ALGORITHMS)
def test_reset_and_determinism(name):
    gyro, acc, dt, trusted = _random_stream(11, n=800)
    t = np.cumsum(dt)
    f = filters.create(name)
    first = attitude.run(f, t, gyro, acc)
    second = attitude.run(filters.create(name), t, gyro, acc)
    f.reset()
    assert f.up == (0.0, 0.0, 1.0) and not f.initialised and not any(f.rejected.values())
    third = attitude.run(f, t, gyro, acc)
    for other in (second, third):
        assert np.array_equal(first.up, other.up) and np.array_equal(first.q, other.q)
        assert np.array_equal(first.flags, other.flags)


class _Broken(LibraryFilter):
    """A filter whose step goes wrong on demand (a gyro x above 1 rad/s: its quaternion; above 2: its bias), to
    exercise the driver's safety net."""

    name = "broken"
    has_bias = True

    def _initialise(self, acc):
        self._row[0:4] = frames.quat_from_up(np.array(acc) / np.linalg.norm(acc))
        self._row[4:7] = frames.up_from_quat(self._row[0:4])

    def _step(self, dt, use_gyro, use_acc):
        rate = self._in["gyro"][0, 0]
        quat = np.array([NAN, 0.0, 0.0, 0.0]) if 1 < rate <= 2 else self._row[0:4].copy()
        return quat, np.array([NAN if rate > 2 else 0.01, 0.0, 0.0])


@pytest.mark.parametrize("rate", [1.5, 2.5], ids=["quaternion", "bias"])
def test_a_broken_step_restarts_from_the_last_good_state(rate):
    f = _Broken()
    f.update(STILL, (0, 3.0, 4.0), 0.0)
    assert f.update(STILL, LEVEL, 0.01) == HAS_BIAS and f.bias == (0.01, 0.0, 0.0)
    assert f.update((rate, 0, 0), LEVEL, 0.01) & INPUT_REJECTED
    assert f.rejected["numeric"] == 1 and f.initialised
    np.testing.assert_allclose(f.up, [0, 0.6, 0.8], atol=1e-12)
    assert f.bias == (0.0, 0.0, 0.0)  # a fresh library's: never a non-finite one published


@pytest.mark.parametrize("rate", [1.5, 2.5], ids=["quaternion", "bias"])
def test_a_broken_step_of_a_live_message_restarts_it_the_same(rate):
    runner = attitude.Runner(_Broken())
    batch = messages.empty(Kind.CALIBRATED, 3)
    batch["seq"], batch["t_sensor_ns"] = [0, 1, 2], [0, 10_000_000, 20_000_000]
    batch["acc"], batch["gyro"][2] = [(0, 3.0, 4.0), LEVEL, LEVEL], (rate, 0, 0)
    out = [codec.records(runner.fuse(codec.encode(Kind.CALIBRATED, batch[i:i + 1]),
                                     codec.new_payload(Kind.ATTITUDE, 1)))[0] for i in range(3)]  # one a message
    assert out[1]["flags"] & HAS_BIAS and not out[1]["flags"] & INPUT_REJECTED and out[1]["bias"][0] == 0.01
    assert out[2]["flags"] & INPUT_REJECTED and runner.filter.rejected["numeric"] == 1
    np.testing.assert_allclose(out[2]["rest"], [0, 0.6, 0.8], atol=1e-12)  # the last good up, never NaN
    np.testing.assert_allclose(out[2]["q"], frames.quat_from_up(np.array([0, 0.6, 0.8])), atol=1e-12)
    assert list(out[2]["bias"]) == [0.0, 0.0, 0.0]


def test_register_refuses_bad_or_duplicate_names():
    class Twin(_Broken):
        name = "starlino"

    class Spaced(_Broken):
        name = "has space"

    with pytest.raises(ValueError, match="registered twice"):
        filters.register(Twin)
    with pytest.raises(ValueError, match="invalid algorithm"):
        filters.register(Spaced)
    assert filters.get("starlino").__name__ == "Starlino"
