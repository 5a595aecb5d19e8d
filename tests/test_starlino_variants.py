"""The improved seed filters: each beats the faithful one where it should (BROAD: test_fuse_conformance)."""

import math

import numpy as np
import pytest

from imubus_acquire.board import readings
from imubus_acquire.motion import G0, Motion
from imubus_contract import frames
from imubus_contract.messages import ACC_SATURATED, HAS_BIAS
from imubus_fuse import attitude, filters


FAITHFUL = ("starlino", ["w_gyro=10"])


def simulate(rate_hz, t0, t1, bias_dps=(0.0, 0.0, 0.0), seed=3):
    """The simulator's nominal script sampled at rate_hz: t, gyro rad/s (no Z), acc m/s², true up."""
    rng = np.random.default_rng(seed)
    t = np.arange(round(t0 * rate_hz), round(t1 * rate_hz)) / rate_hz
    m = Motion(None).at(t)
    acc_g, _ = readings(m.q, m.omega, m.acc)
    acc = (acc_g + rng.normal(0.0, 0.005, acc_g.shape)) * G0  # the board's 0.005 g rms
    gyro = m.omega + np.radians(bias_dps) + rng.normal(0.0, math.radians(0.2), m.omega.shape)  # 0.2 deg/s rms
    gyro[:, 2] = 0.0  # the seed's board has no Z gyro (and the script never turns about Z)
    return t, gyro, acc, frames.up_from_quat(m.q)


def errors_deg(name, params, t, gyro, acc, up, in_flags=None):
    """Inclination error per sample (deg) and the run's Result."""
    res = attitude.run(filters.create(name, params), t, gyro, acc, in_flags)
    return np.degrees(frames.angle_between(res.up, up)), res


def rms(e):
    return float(np.sqrt(np.mean(np.square(e))))


# -- starlino_dcm: no blind spot at the horizon ------------------------------------------------------
def test_dcm_turns_through_the_horizon():
    # The script's roll 0 -> +120° -> -120° -> 0 (4-20 s, 75 deg/s peak) passes |Rz| < 0.1 four times.
    t, gyro, acc, up = simulate(100.0, 0.0, 21.0)
    assert np.sum(np.abs(up[:, 2]) < 0.1) > 50
    e_seed, _ = errors_deg(*FAITHFUL, t, gyro, acc, up)
    e_dcm, _ = errors_deg("starlino_dcm", ["w_gyro=10"], t, gyro, acc, up)
    print(f"roll through the horizon, w_gyro=10: faithful max {e_seed.max():.2f} rms {rms(e_seed):.2f} deg; "
          f"dcm max {e_dcm.max():.2f} rms {rms(e_dcm):.2f} deg")  # measured 6.35 / 1.08 vs 0.93 / 0.10
    assert e_seed.max() > 5.0 and e_dcm.max() < 1.5 and rms(e_dcm) < rms(e_seed) / 5
    # The gyro alone (accelerometer saturated from 4 s) through 0 -> 120°: the faithful filter stops
    # at the horizon and stays there; the rotation-vector step follows the whole turn.
    n = 700
    flags = np.where(t[:n] >= 4.0, ACC_SATURATED, 0).astype(np.uint32)
    e_seed, _ = errors_deg(*FAITHFUL, t[:n], gyro[:n], acc[:n], up[:n], flags)
    e_dcm, _ = errors_deg("starlino_dcm", ["w_gyro=10"], t[:n], gyro[:n], acc[:n], up[:n], flags)
    print(f"gyro only to roll 120°: faithful ends {e_seed[-1]:.2f} deg off, dcm {e_dcm[-1]:.2f}")  # 35.09 vs 0.09
    assert e_seed[-1] > 25.0 and e_dcm[-1] < 0.5


# -- starlino_tau: the same at any sample rate ---------------------------------------------------------
def _step_response(name, params, rate_hz, seconds=3.0):
    """Error (deg) every 50 ms after the accelerometer jumps to a 30° tilt the gyro did not see."""
    n = int(seconds * rate_hz) + 1
    t = np.arange(n) / rate_hz
    tilt = math.radians(30.0)
    acc = np.tile([0.0, math.sin(tilt) * G0, math.cos(tilt) * G0], (n, 1))
    acc[0] = [0.0, 0.0, G0]
    res = attitude.run(filters.create(name, params), t, np.zeros((n, 3)), acc)
    e = np.degrees(frames.angle_between(res.up, acc / G0))
    return np.interp(np.arange(0.05, seconds, 0.05), t, e)


def test_tau_behaves_the_same_at_100_hz_and_1_khz():
    seed_100, seed_1k = _step_response(*FAITHFUL, 100.0), _step_response(*FAITHFUL, 1000.0)
    tau_100, tau_1k = _step_response("starlino_tau", [], 100.0), _step_response("starlino_tau", [], 1000.0)
    print(f"30° step: faithful curves differ by up to {np.abs(seed_100 - seed_1k).max():.2f} deg, "
          f"tau curves by {np.abs(tau_100 - tau_1k).max():.3f} deg; tau at 1 s: {tau_100[19]:.2f} deg")
    assert np.abs(seed_100 - seed_1k).max() > 10.0  # measured 18.6
    assert np.abs(tau_100 - tau_1k).max() < 0.05  # measured 0.004
    assert tau_100[19] == pytest.approx(30.0 * math.exp(-1.0), rel=0.05)  # tau_acc = 1 s: e^-1 after 1 s
    # The whole simulator script at both rates: the error curves agree for tau, not for the faithful filter.
    curves = {}
    for name, params in (FAITHFUL, ("starlino_tau", [])):
        for rate in (100.0, 1000.0):
            t, gyro, acc, up = simulate(rate, 0.0, 60.0)
            e, _ = errors_deg(name, params, t, gyro, acc, up)
            curves[name, rate] = np.interp(np.arange(5.0, 60.0, 0.01), t, e)
    gap_seed = rms(curves["starlino", 100.0] - curves["starlino", 1000.0])
    gap_tau = rms(curves["starlino_tau", 100.0] - curves["starlino_tau", 1000.0])
    print(f"simulator script, rms gap between the 100 Hz and 1 kHz error curves: faithful {gap_seed:.2f}, "
          f"tau {gap_tau:.2f} deg")  # measured 3.58 vs 0.13
    assert gap_seed > 2.0 and gap_tau < 0.3


# -- starlino_adaptive: linear acceleration ---------------------------------------------------------
def test_adaptive_rides_out_the_shaking():
    # The script's shaking (48-52 s, 2 Hz, ~1 g horizontal) and bouncing (53-57 s, 1.5 Hz, 0.5 g).
    t, gyro, acc, up = simulate(200.0, 0.0, 60.0)
    shaking = (t >= 48.0) & (t < 57.5)
    figures = {}
    for name, params in (FAITHFUL, ("starlino_tau", []), ("starlino_adaptive", []), ("starlino_plus", [])):
        e, _ = errors_deg(name, params, t, gyro, acc, up)
        figures[name] = rms(e[shaking])
    print("shaking, rms deg: " + ", ".join(f"{k} {v:.2f}" for k, v in figures.items()))  # 11.28, 1.03, 0.17, 0.07
    assert figures["starlino_adaptive"] < figures["starlino_tau"] / 3 < figures["starlino"] / 10
    assert figures["starlino_plus"] <= figures["starlino_adaptive"] < 0.4


def test_adaptive_on_a_synthetic_linear_acceleration():
    # Level sensor, 0.5 g horizontal at 1 Hz for 6 s: the specific force is up + a_lin/g.
    rate = 200.0
    t = np.arange(int(10 * rate)) / rate
    rng = np.random.default_rng(5)
    lin = np.where((t > 2) & (t < 8), 0.5 * np.sin(2 * np.pi * (t - 2)), 0.0)
    acc = np.column_stack([lin, np.zeros_like(t), np.ones_like(t)]) * G0 + rng.normal(0, 0.005 * G0, (len(t), 3))
    gyro = rng.normal(0, math.radians(0.2), (len(t), 3))
    up = np.tile([0.0, 0.0, 1.0], (len(t), 1))
    window = (t > 2) & (t < 9)
    figures = {name: rms(errors_deg(name, params, t, gyro, acc, up)[0][window])
               for name, params in (FAITHFUL, ("starlino_tau", []), ("starlino_adaptive", []))}
    print("0.5 g at 1 Hz, rms deg: " + ", ".join(f"{k} {v:.2f}" for k, v in figures.items()))  # 16.8, 3.11, 1.16
    assert figures["starlino_adaptive"] < figures["starlino_tau"] / 2 < figures["starlino"] / 8


# -- starlino_bias: a constant gyro bias ---------------------------------------------------------------
def test_bias_is_learned_and_lowers_the_error():
    # 1 deg/s on X and Y for three periods of the script (rotations, shaking, rests) at 100 Hz.
    t, gyro, acc, up = simulate(100.0, 0.0, 180.0, bias_dps=(1.0, 1.0, 0.0))
    last = t >= 120.0
    figures = {}
    for name, params in (FAITHFUL, ("starlino_tau", []), ("starlino_plus", []), ("starlino_bias", [])):
        e, res = errors_deg(name, params, t, gyro, acc, up)
        figures[name] = rms(e[last])
    estimate = np.degrees(res.bias)
    print("1 deg/s bias, last minute rms deg: " + ", ".join(f"{k} {v:.2f}" for k, v in figures.items())
          + f"; estimate at 60 s {estimate[6000].round(3)}, at the end {estimate[-1].round(3)} deg/s")
    # measured 3.37, 1.32, 0.18 (plus), 0.43; estimate (0.90, 0.89, 0) at 60 s, (0.995, 1.000, 0) at 180 s
    assert np.all(res.flags & HAS_BIAS)
    np.testing.assert_allclose(estimate[-1], [1.0, 1.0, 0.0], atol=0.05)
    assert np.all(np.abs(estimate[6000, :2] - 1.0) < 0.2)  # settles in about tau_bias = 20 s
    assert figures["starlino_bias"] < figures["starlino_tau"] / 2 < figures["starlino"] / 4
    assert figures["starlino_plus"] < figures["starlino_bias"]


def test_a_contradiction_faster_than_any_bias_is_not_learned():
    # A wrong accelerometer (a constant 45° lie the gyro contradicts at 17 deg/s, beyond bias_max)
    # is a transient: only the first moments, before the contradiction outgrows bias_max, count.
    n = 20_000
    t = np.arange(n) * 0.01
    acc = np.tile([0.0, G0 * math.sin(0.8), G0 * math.cos(0.8)], (n, 1))
    fast = attitude.run(filters.create("starlino_bias", ["bias_max_dps=2"]), t, np.tile([0.3, 0.0, 0.0], (n, 1)), acc)
    assert np.degrees(np.abs(fast.bias)).max() < 0.01  # counted up to bias_max, it was wound to the bound
    slow_dps = 1.5
    slow = attitude.run(filters.create("starlino_bias", ["bias_max_dps=2"]), t,
                        np.tile([math.radians(slow_dps), 0.0, 0.0], (n, 1)), acc)
    assert np.degrees(slow.bias[-1, 0]) == pytest.approx(slow_dps, abs=0.01)


@pytest.mark.parametrize("name", ["starlino_bias", "starlino_plus"])
def test_bias_z_learns_the_z_gyro_only_while_tilted_and_only_when_asked(name):
    # Still, tilted 45° about X, a 1 deg/s bias on Z only: a Z bias turns Rest only because of the tilt.
    n = 12000
    t = np.arange(n) * 0.01
    tilt = math.radians(45.0)
    acc = np.tile([0.0, G0 * math.sin(tilt), G0 * math.cos(tilt)], (n, 1))
    gyro = np.tile([0.0, 0.0, math.radians(1.0)], (n, 1))
    rest = ["rest_time=1000"] if name == "starlino_plus" else []  # the motion learning, not the rest detector
    on = attitude.run(filters.create(name, ["bias_z=true"] + rest), t, gyro, acc)
    off = attitude.run(filters.create(name, ["bias_z=false"] + rest), t, gyro, acc)
    up = acc[0] / G0
    # Only the part of the bias across up is observable: (0, 0, 1) deg/s shows as (0, -0.5, 0.5).
    across = np.radians([0.0, 0.0, 1.0]) - np.radians(math.cos(tilt)) * up
    np.testing.assert_allclose(np.degrees(on.bias[-1] - on.bias[-1].dot(up) * up), np.degrees(across), atol=0.02)
    assert np.all(off.bias[:, 2] == 0.0)  # (it answers with a Y bias that holds the same tilt: static, no better)


@pytest.mark.parametrize("name", ["starlino_bias", "starlino_plus"])
def test_a_start_90_degrees_off_neither_winds_the_bias_up_nor_lingers(name):
    # The first reading turned 90° about X, then the simulator's script; compared with a normal start.
    t, gyro, acc, _ = simulate(200.0, 0.0, 60.0)
    c, s = math.cos(math.pi / 2), math.sin(math.pi / 2)
    a = acc[0]
    wrong = [a[0], a[1] * c - a[2] * s, a[1] * s + a[2] * c]
    normal = attitude.run(filters.create(name), t, gyro, acc)
    off = attitude.run(filters.create(name), np.r_[t[0] - 0.005, t], np.vstack([[0, 0, 0], gyro]),
                       np.vstack([wrong, acc]))
    deviation = np.degrees(frames.angle_between(off.up[1:], normal.up))
    converged_s = t[np.flatnonzero(deviation >= 2.0)[-1] + 1]
    # Measured 4.0 s and 5.5 s, bias 0.20 and 0.25 deg/s apart; counting the transient up to
    # bias_max wound it 0.9 and 1.2 deg/s apart, and starlino_plus took 11.5 s.
    assert converged_s < 8.0
    assert np.degrees(np.abs(off.bias[1:] - normal.bias)).max() < 0.4


# -- starlino_plus: linear acceleration averaged out, the bias learnt while turning -----------------------
def _rotation(axis, angle):
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def turning(seconds=60.0, rate=200.0, bias_dps=(0.0, 0.0, 0.0), translation=0.0, seed=0):
    """A sensor turning about a wandering axis (never at rest), optionally translated back and forth.

    translation: peak linear acceleration, m/s², in the earth frame along three axes at 0.7..2.1 Hz.
    Returns t, gyro (rad/s, + bias), acc (m/s²), true up.
    """
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    t = np.arange(n) / rate
    rates = np.column_stack([0.8 * np.sin(0.5 * t), 0.6 * np.cos(0.37 * t), 0.3 * np.sin(0.23 * t)])
    to_earth = np.empty((n, 3, 3))
    r = np.eye(3)
    for i in range(n):
        if i:
            r = r @ _rotation(rates[i], np.linalg.norm(rates[i]) / rate)
        to_earth[i] = r
    up = to_earth[:, 2, :]  # R(q)ᵀ·z
    lin = translation * np.column_stack([np.sin(2 * np.pi * 1.3 * t), 0.7 * np.sin(2 * np.pi * 0.7 * t + 1),
                                         0.4 * np.sin(2 * np.pi * 2.1 * t)])
    acc = G0 * up + np.einsum("nji,nj->ni", to_earth, lin) + rng.normal(0, 0.05, (n, 3))
    gyro = rates + np.radians(bias_dps) + rng.normal(0, 0.002, (n, 3))
    return t, gyro, acc, up


def test_plus_averages_out_a_translation_while_turning():
    # Up to 6 m/s² of back-and-forth translation: read raw, the accelerometer is up to 35° off.
    t, gyro, acc, up = turning(translation=6.0)
    after = t >= 10.0
    figures = {name: rms(errors_deg(name, [], t, gyro, acc, up)[0][after])
               for name in ("starlino_tau", "starlino_adaptive", "starlino_plus", "vqf")}
    print("translation while turning, rms deg: " + ", ".join(f"{k} {v:.2f}" for k, v in figures.items()))
    # measured: starlino_tau 4.39, starlino_adaptive 3.36, starlino_plus 0.19, vqf 0.37
    assert figures["starlino_plus"] < min(0.3, figures["starlino_adaptive"] / 10, figures["vqf"])
    _, res = errors_deg("starlino_plus", [], t, gyro, acc, up)
    assert np.degrees(np.abs(res.bias)).max() < 0.05  # the acceleration was not taken for a bias


def test_plus_learns_the_bias_while_turning():
    # Never at rest: only the motion can teach the bias, in axes that keep turning.
    bias = (0.5, -0.3, 0.2)
    t, gyro, acc, up = turning(bias_dps=bias)
    e, res = errors_deg("starlino_plus", [], t, gyro, acc, up)
    np.testing.assert_allclose(np.degrees(res.bias[-1]), bias, atol=0.05)  # measured (0.47, -0.28, 0.18)
    assert rms(e[t >= 40.0]) < 0.3
