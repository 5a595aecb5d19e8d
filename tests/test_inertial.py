"""The almost-inertial low-pass filter: bias in motion, the warm-up, the 2-axis gyro, the simulator."""

import math

import numpy as np

from imubus_contract import frames
from imubus_fuse import attitude, filters

G = 9.81


def _rot(axis, angle):
    """Rotation matrix about a unit axis (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _turning(n=12000, dt=0.01, bias=(0.0, 0.0, 0.0), seed=0):
    """A sensor turning about a wandering axis (no rest): t, gyro (+ bias), acc, true up."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    rates = np.column_stack([0.8 * np.sin(0.5 * t), 0.6 * np.cos(0.37 * t), 0.3 * np.sin(0.23 * t)])
    up = np.empty((n, 3))
    u = np.array([0.0, 0.0, 1.0])
    for i in range(n):
        if i:
            u = _rot(rates[i], -np.linalg.norm(rates[i]) * dt) @ u
        up[i] = u
    acc = G * up + rng.normal(0, 0.05, (n, 3))
    gyro = rates + np.asarray(bias) + rng.normal(0, 0.002, (n, 3))
    return t, gyro, acc, up


def _err_deg(res, up):
    return np.degrees(frames.angle_between(res.up, up))


def test_the_bias_is_learnt_while_turning():
    bias = np.array([0.01, -0.006, 0.004])  # rad/s; never at rest, so only the motion estimator can see it
    t, gyro, acc, up = _turning(bias=bias)
    res = attitude.run(filters.create("inertial"), t, gyro, acc)
    np.testing.assert_allclose(res.bias[-1], bias, atol=1e-3)
    without = attitude.run(filters.create("inertial", ["bias_sigma_motion_dps=1000"]), t, gyro, acc)
    assert _err_deg(res, up)[6000:].mean() < 0.3 < _err_deg(without, up)[6000:].mean()


def test_one_wrong_first_reading_is_averaged_away_at_once():
    # The low-pass starts from the mean of the first tau_acc seconds, not from the first reading.
    rng = np.random.default_rng(0)
    up_true = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    acc = G * up_true + rng.normal(0, 0.2, (1000, 3))
    acc[0] = [G, 0.0, 0.0]  # 60° off
    res = attitude.run(filters.create("inertial"), np.arange(1000) * 0.01, rng.normal(0, 0.005, (1000, 3)), acc)
    err = np.degrees(frames.angle_between(res.up, up_true))
    assert err[100] < 1.0 and err[-1] < 0.3
    assert np.abs(np.degrees(res.bias[-1])).max() < 0.1  # the start's correction was not taken for a bias


def test_linear_acceleration_lengthens_the_time_constant():
    # Still and level, sideways bursts of ±3 m/s² (17° of accelerometer error) every 3 s.
    n = 3000
    lin = np.zeros((n, 3))
    for start in range(1000, 2800, 300):
        lin[start:start + 50, 0] = 3.0
        lin[start + 50:start + 100, 0] = -3.0
    rng = np.random.default_rng(1)
    acc = np.array([0.0, 0.0, G]) + lin + rng.normal(0, 0.05, (n, 3))
    gyro = rng.normal(0, 0.002, (n, 3))
    t = np.arange(n) * 0.01
    adaptive = np.degrees(np.arccos(np.clip(attitude.run(filters.create("inertial"), t, gyro, acc).up[:, 2], -1, 1)))
    fixed = attitude.run(filters.create("inertial", ["tau_acc=1", "tau_min=1"]), t, gyro, acc)
    fixed = np.degrees(np.arccos(np.clip(fixed.up[:, 2], -1, 1)))
    assert adaptive.max() < 0.4 * fixed.max(), (adaptive.max(), fixed.max())


def test_gyro_z_absent_ignores_gz_and_keeps_the_z_bias_at_zero():
    t, gyro, acc, up = _turning(n=3000)
    gyro[:, 2] = 0.0
    noisy = gyro.copy()
    noisy[:, 2] = 5.0  # whatever the missing channel carries
    a = attitude.run(filters.create("inertial", ["gyro_z_absent=true"]), t, gyro, acc)
    b = attitude.run(filters.create("inertial", ["gyro_z_absent=true"]), t, noisy, acc)
    np.testing.assert_array_equal(a.up, b.up)
    assert np.all(a.bias[:, 2] == 0.0)
    assert np.all(np.isfinite(_err_deg(a, up)))


def test_simulator_recording_beats_the_faithful_filter_and_vqf(tmp_path):
    from imubus.evaluate import loaders
    from imubus_acquire.record import record_csv
    from imubus_acquire.sim import Simulator

    path = tmp_path / "sim.csv"
    record_csv(Simulator(200.0, seed=7), path, 60.0)  # one period of the scripted motion, raw ADC counts
    rec = loaders.load(path)
    scored = rec.moving & rec.has_truth
    up_true = frames.up_from_quat(rec.q_true[scored])

    def rmse(name):
        res = attitude.run(filters.create(name), np.round(rec.t * 1e9).astype(np.int64), rec.gyro, rec.acc)
        return float(np.degrees(np.sqrt(np.mean(frames.angle_between(res.up[scored], up_true) ** 2))))

    ours, seed, vqf = rmse("inertial"), rmse("starlino"), rmse("vqf")
    assert ours < 0.4 and ours < seed / 5 and ours < 0.8 * vqf, (ours, seed, vqf)
