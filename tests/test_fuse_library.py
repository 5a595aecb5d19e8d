"""The library filters (vqf, fusion) and our mahony/madgwick: frame conventions, units, bias."""

import math

import numpy as np
import pytest

from imubus_contract import frames
from imubus_contract.messages import HAS_BIAS
from imubus_fuse import attitude, filters

G = 9.81
FILTERS = ["vqf", "fusion", "mahony", "madgwick"]


def _static(up, n=3000, bias=(0.0, 0.0, 0.0), rate=100.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    acc = G * np.asarray(up) + rng.normal(0, 0.05, (n, 3))
    gyro = np.asarray(bias) + rng.normal(0, 0.002, (n, 3))
    return t, gyro, acc


@pytest.mark.parametrize("name", FILTERS)
def test_tilted_at_rest_up_is_the_accelerometer_direction(name):
    up_true = np.array([0.4, -0.5, 0.77]) / np.linalg.norm([0.4, -0.5, 0.77])
    res = attitude.run(filters.create(name), *_static(up_true))
    err = np.degrees(frames.angle_between(res.up[-500:], up_true))
    assert err.max() < 0.5
    # The quaternion is sensor-to-earth: it maps the sensor's up onto earth z.
    np.testing.assert_allclose(frames.up_from_quat(res.q[-1]), res.up[-1], atol=1e-9)


@pytest.mark.parametrize("name", FILTERS)
def test_a_turn_about_x_moves_up_the_right_way(name):
    # 0.5 s at +1 rad/s about x from level with the accelerometer saturated: up turns to (0, sin .5, cos .5).
    n0, n1 = 300, 50
    t = np.arange(n0 + n1) * 0.01
    gyro = np.zeros((n0 + n1, 3))
    gyro[n0:, 0] = 1.0
    acc = np.tile([0.0, 0.0, G], (n0 + n1, 1))
    flags = np.zeros(n0 + n1, dtype=np.uint32)
    flags[n0:] = 1 << 2  # ACC_SATURATED
    res = attitude.run(filters.create(name), t, gyro, acc, flags)
    want = [0.0, math.sin(0.5), math.cos(0.5)]
    assert math.degrees(frames.angle_between(res.up[-1], want)) < 1.0


@pytest.mark.parametrize("name", ["vqf", "fusion"])
def test_a_constant_gyro_bias_is_estimated_at_rest(name):
    bias = np.array([0.01, -0.008, 0.005])  # rad/s, about 0.5 deg/s
    res = attitude.run(filters.create(name), *_static([0, 0, 1.0], n=6000, bias=bias))
    assert res.flags[-1] & HAS_BIAS
    np.testing.assert_allclose(res.bias[-1], bias, atol=0.002)


def test_mahony_learns_the_bias_across_up():
    # The accelerometer reveals only the bias component perpendicular to up; the integral learns that one.
    bias = np.array([0.01, -0.008, 0.005])
    up = np.array([0.6, 0.0, 0.8])
    res = attitude.run(filters.create("mahony"), *_static(up, n=60000, bias=bias))
    seen = bias - bias.dot(up) * up
    got = res.bias[-1] - res.bias[-1].dot(up) * up
    np.testing.assert_allclose(got, seen, atol=0.001)


def test_vqf_parameters_reach_the_library():
    f = filters.create("vqf", ["tau_acc=1.5", "motion_bias=false", "rest_bias=false", "rate=200"])
    attitude.run(f, *_static([0, 0, 1.0], n=10))
    params = f._vqf.params
    assert params["tauAcc"] == 1.5 and not params["motionBiasEstEnabled"] and not params["restBiasEstEnabled"]
    assert f._vqf.coeffs["gyrTs"] == pytest.approx(1 / 200)


def test_vqf_is_exact_under_a_jittering_interval():
    # The same 90° turn about y sampled unevenly: VQF is built for the first interval, every rate is scaled by dt/Ts.
    rng = np.random.default_rng(5)
    dt = rng.uniform(0.005, 0.015, 200)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    gyro = np.zeros((len(t), 3))
    gyro[1:, 1] = (math.pi / 2) / t[-1]
    acc = np.tile([0.0, 0.0, G], (len(t), 1))
    flags = np.full(len(t), 1 << 2, dtype=np.uint32)
    flags[0] = 0
    res = attitude.run(filters.create("vqf", ["rest_bias=false", "motion_bias=false"]), t, gyro, acc, flags)
    np.testing.assert_allclose(res.up[-1], [-1.0, 0.0, 0.0], atol=1e-6)


def test_fusion_takes_degrees_and_g():
    # 1 rad/s for 1 s must turn 1 rad whatever Fusion's internal units are.
    t = np.arange(101) * 0.01
    gyro = np.zeros((101, 3))
    gyro[1:, 0] = 1.0
    acc = np.tile([0.0, 0.0, G], (101, 1))
    flags = np.full(101, 1 << 2, dtype=np.uint32)
    flags[0] = 0
    res = attitude.run(filters.create("fusion", ["bias_estimation=false"]), t, gyro, acc, flags)
    np.testing.assert_allclose(res.up[-1], [0.0, math.sin(1.0), math.cos(1.0)], atol=1e-4)  # Fusion is single precision


def test_fusion_rejects_a_disagreeing_accelerometer_then_recovers():
    n = 2500
    t = np.arange(n) * 0.01
    acc = np.tile([0.0, 0.0, G], (n, 1))
    acc[200:] = G * np.array([math.sin(0.5), 0.0, math.cos(0.5)])  # 29° off, for good
    f = filters.create("fusion", ["rejection_timeout=2", "bias_estimation=false"])
    res = attitude.run(f, t, np.zeros((n, 3)), acc)
    tilt = np.degrees(frames.angle_between(res.up, [0.0, 0.0, 1.0]))
    assert tilt[250] < 1.0  # rejected: the attitude holds
    assert abs(tilt[-1] - math.degrees(0.5)) < 1.0  # after the timeout the accelerometer wins
