"""The gravity Kalman filter: bias at rest, robustness to linear acceleration, the 2-axis gyro."""

import math

import numpy as np

from imubus_contract import frames
from imubus_contract.messages import HAS_BIAS
from imubus_fuse import attitude, filters

G = 9.81


def _rot(axis, angle):
    """Rotation matrix about a unit axis (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _simulate(rates, dt, up0, lin_acc=None, seed=0, gyro_noise=0.002, acc_noise=0.05):
    """Body rates (n, 3) rad/s → true up (n, 3), gyro and accelerometer readings (sensor frame)."""
    rng = np.random.default_rng(seed)
    n = len(rates)
    up = np.empty((n, 3))
    u = np.asarray(up0, dtype=float) / np.linalg.norm(up0)
    for i in range(n):
        if i:
            w = rates[i]
            a = np.linalg.norm(w) * dt
            u = _rot(w, -a) @ u if a > 0 else u  # a fixed earth vector seen from the turning sensor
        up[i] = u
    acc = G * up + (0 if lin_acc is None else lin_acc) + rng.normal(0, acc_noise, (n, 3))
    gyro = rates + rng.normal(0, gyro_noise, (n, 3))
    return np.arange(n) * dt, gyro, acc, up


def _err_deg(res, up):
    return np.degrees(frames.angle_between(res.up, up))


def test_the_bias_is_learnt_at_rest_in_every_axis():
    bias = np.array([0.01, -0.006, 0.004])  # rad/s; z too: at rest the gyro itself reads the bias
    t, gyro, acc, up = _simulate(np.zeros((3000, 3)), 0.01, [0.0, 0.3, 0.95])
    res = attitude.run(filters.create("kalman"), t, gyro + bias, acc)
    assert res.flags[-1] & HAS_BIAS
    np.testing.assert_allclose(res.bias[-1], bias, atol=5e-4)
    assert _err_deg(res, up)[-1] < 0.3


def test_a_learnt_bias_keeps_a_turn_accurate():
    bias = np.array([0.01, -0.006, 0.004])
    n = 4000
    rates = np.zeros((n, 3))
    rates[2000:3000, 0] = 1.0  # 10 s at 1 rad/s about x, after 20 s at rest
    t, gyro, acc, up = _simulate(rates, 0.01, [0, 0, 1.0])
    res = attitude.run(filters.create("kalman"), t, gyro + bias, acc)
    assert _err_deg(res, up)[2000:].max() < 1.5


def test_linear_acceleration_bursts_barely_move_the_estimate():
    # 0.5 s bursts of 3 m/s² sideways while still: the accelerometer's direction is 17° wrong during them.
    n = 3000
    lin = np.zeros((n, 3))
    for start in range(1000, 2800, 300):
        lin[start:start + 50, 0] = 3.0
        lin[start + 50:start + 100, 0] = -3.0
    t, gyro, acc, up = _simulate(np.zeros((n, 3)), 0.01, [0, 0, 1.0], lin_acc=lin)
    kalman = _err_deg(attitude.run(filters.create("kalman"), t, gyro, acc), up)
    seed = _err_deg(attitude.run(filters.create("starlino"), t, gyro, acc), up)
    assert kalman.max() < 1.5 and seed.max() > 5 * kalman.max()


def test_a_tap_is_bounded_by_the_huber_weighting():
    n = 1500
    lin = np.zeros((n, 3))
    lin[1000:1003] = [60.0, -40.0, 30.0]  # a 30 ms knock of several g
    t, gyro, acc, up = _simulate(np.zeros((n, 3)), 0.01, [0.3, 0, 0.95], lin_acc=lin)
    err = _err_deg(attitude.run(filters.create("kalman"), t, gyro, acc), up)
    assert err[1000:].max() < 1.0


def _z_turn_while_tilted():
    # Tilted 35° and turning about the sensor's own z at 1 rad/s: up circles in the sensor frame.
    n = 2000
    rates = np.zeros((n, 3))
    rates[300:, 2] = 1.0
    t, gyro, acc, up = _simulate(rates, 0.01, [math.sin(0.6), 0, math.cos(0.6)])
    gyro[:, 2] = 0.0  # a 2-axis gyro: no z channel
    return t, gyro, acc, up


def test_a_two_axis_gyro_needs_gyro_z_absent():
    t, gyro, acc, up = _z_turn_while_tilted()
    absent = _err_deg(attitude.run(filters.create("kalman", ["gyro_z_absent=true"]), t, gyro, acc), up)
    trusting = _err_deg(attitude.run(filters.create("kalman"), t, gyro, acc), up)
    # Taking gz = 0 as a measurement makes the filter hold a wrong attitude; as unknown, the accelerometer leads.
    assert absent[500:].max() < 3.0
    assert trusting[500:].max() > 3 * absent[500:].max()


def test_gyro_z_absent_keeps_the_z_bias_at_zero_and_ignores_gz():
    t, gyro, acc, up = _z_turn_while_tilted()
    gyro[:, 2] = 5.0  # whatever the missing channel carries is ignored
    res = attitude.run(filters.create("kalman", ["gyro_z_absent=true"]), t, gyro, acc)
    assert np.all(res.bias[:, 2] == 0.0)
    assert _err_deg(res, up)[500:].max() < 3.0
