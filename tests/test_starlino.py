"""The seed's filter against an independent step-by-step transcription of SPEC §2."""

import math

import numpy as np
import pytest

from imubus_contract.messages import ACC_IGNORED, ACC_SATURATED, GYRO_SKIPPED
from imubus_fuse import attitude, filters
from imubus_fuse.filters.starlino import Starlino, StarlinoParams

G = 9.81


def reference(t, gyro, acc, w_gyro=10.0, threshold=0.1, average=False, acc_used=None):
    """SPEC §2 written out with loops and math only; returns (Rest per sample, skipped steps, negative-Rz steps)."""
    def norm(v):
        r = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
        return [v[0] / r, v[1] / r, v[2] / r]

    n = len(t)
    acc_used = [True] * n if acc_used is None else acc_used
    rest = norm(acc[0])  # Rest(0) = Racc(0), normalised
    out, skipped, negative = [rest], [], []
    prev_rate_axz, prev_rate_ayz = -gyro[0][1], gyro[0][0]
    for k in range(1, n):
        T = t[k] - t[k - 1]
        rate_axz, rate_ayz = -gyro[k][1], gyro[k][0]  # RateAxz = -wy, RateAyz = +wx
        if average:
            use_axz, use_ayz = (rate_axz + prev_rate_axz) / 2, (rate_ayz + prev_rate_ayz) / 2
        else:
            use_axz, use_ayz = rate_axz, rate_ayz
        prev_rate_axz, prev_rate_ayz = rate_axz, rate_ayz
        rx_est, ry_est, rz_est = rest
        if abs(rz_est) < threshold:
            rgyro = list(rest)
            skipped.append(k)
        else:
            axz = math.atan2(rx_est, rz_est) + use_axz * T
            ayz = math.atan2(ry_est, rz_est) + use_ayz * T
            rx_gyro = math.sin(axz) / math.sqrt(1 + math.cos(axz) ** 2 * math.tan(ayz) ** 2)
            ry_gyro = math.sin(ayz) / math.sqrt(1 + math.cos(ayz) ** 2 * math.tan(axz) ** 2)
            if rz_est >= 0:
                sign = 1
            else:
                sign = -1
                negative.append(k)
            rz_gyro = sign * math.sqrt(max(0.0, 1 - rx_gyro ** 2 - ry_gyro ** 2))
            rgyro = [rx_gyro, ry_gyro, rz_gyro]
        if acc_used[k]:
            racc = norm(acc[k])
            rest = norm([(racc[i] + w_gyro * rgyro[i]) / (1 + w_gyro) for i in range(3)])
        else:
            rest = norm(rgyro)
        out.append(rest)
    return np.array(out), skipped, negative


def _rotate(r, w, dt):
    """R·exp([w]× dt): the body turns by w (rad/s, body frame) for dt s."""
    angle = np.linalg.norm(w) * dt
    if angle == 0:
        return r
    k = w / np.linalg.norm(w)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return r @ (np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx)


def synthetic(seed=0):
    """Rest, a turn about Y to 120° and back, a linear-acceleration bump, a turn about X to 120° and back."""
    rng = np.random.default_rng(seed)
    rate = math.radians(40)
    segments = [((0, 0, 0), 1.0), ((0, rate, 0), 3.0), ((0, 0, 0), 1.0), ((0, -rate, 0), 3.0),
                ((rate, 0, 0), 3.0), ((0, 0, 0), 1.0), ((-rate, 0.2 * rate, 0.5), 3.0)]
    w_true = np.concatenate([np.tile(w, (int(d * 100), 1)) for w, d in segments]).astype(float)
    n = len(w_true)
    dt = 0.01 + rng.uniform(-1e-3, 1e-3, n)  # jittered sensor clock: T comes from the times
    t = np.concatenate([[0.0], np.cumsum(dt[1:])])
    r = np.eye(3)
    up = np.empty((n, 3))
    for k in range(n):
        if k:
            r = _rotate(r, w_true[k], t[k] - t[k - 1])
        up[k] = r.T @ [0, 0, 1]
    acc = G * up + rng.normal(0, 0.3, (n, 3))
    acc[450:480] += [5.0, 0, 2.0]  # a linear-acceleration bump while held at 120°
    gyro = w_true + 0.005 + rng.normal(0, 0.01, (n, 3))
    return t, gyro, acc, up


@pytest.mark.parametrize("average", [False, True])
def test_matches_the_transcription_on_every_sample(average):
    t, gyro, acc, _ = synthetic()
    ref, skipped, negative = reference(t.tolist(), gyro.tolist(), acc.tolist(), average=average)
    f = Starlino(StarlinoParams(average_rate=average))
    res = attitude.run(f, t, gyro, acc)
    np.testing.assert_allclose(res.up, ref, rtol=0, atol=1e-9)
    # Both delicate branches really ran: the skip near the horizon and the gyro with Rz < 0.
    assert len(skipped) > 10 and len(negative) > 100
    got_skipped = np.flatnonzero(res.flags & GYRO_SKIPPED)
    assert got_skipped.tolist() == [0] + skipped  # sample 0 initialises: no gyro either
    assert f.rejected == dict.fromkeys(f.rejected, 0)


def test_step_by_step_update_equals_the_runner():
    t, gyro, acc, _ = synthetic(1)
    f = filters.create("starlino", ["w_gyro=5", "rz_threshold=0.2"])
    ref, _, _ = reference(t.tolist(), gyro.tolist(), acc.tolist(), w_gyro=5, threshold=0.2)
    f.reset()
    for k in range(len(t)):
        f.update(gyro[k], acc[k], t[k] - t[k - 1] if k else 0.0)
        assert max(abs(a - b) for a, b in zip(f.up, ref[k])) < 1e-9


def test_saturated_accelerometer_propagates_with_the_gyro_only():
    t, gyro, acc, _ = synthetic(2)
    in_flags = np.zeros(len(t), dtype=np.uint32)
    in_flags[440:500] = ACC_SATURATED
    acc[440:500] = [200.0, -150.0, 0.0]  # the end-stop reading must not pull the estimate
    used = (in_flags == 0).tolist()
    ref, _, _ = reference(t.tolist(), gyro.tolist(), acc.tolist(), acc_used=used)
    res = attitude.run(Starlino(), t, gyro, acc, in_flags)
    np.testing.assert_allclose(res.up, ref, rtol=0, atol=1e-9)
    assert np.array_equal((res.flags & ACC_IGNORED) != 0, in_flags != 0)


def test_tracks_the_truth_through_both_turns():
    t, gyro, acc, up = synthetic(3)
    res = attitude.run(Starlino(), t, gyro, acc)
    err = np.degrees(np.arccos(np.clip(np.sum(res.up * up, axis=1), -1, 1)))
    assert np.percentile(err, 95) < 10


def test_sign_of_zero_rz_is_plus_one():
    f = Starlino(StarlinoParams(rz_threshold=0.0))
    f.update((0, 0, 0), (G, 0, 0), 0.0)  # Rest(0) = (1, 0, 0): RzEst = 0 exactly
    assert f.up == (1.0, 0.0, 0.0)
    f.update((0, -1.0, 0), (G, 0, 0), 0.1)  # RateAxz = +1 rad/s: Axz = π/2 + 0.1
    rgyro = np.array([math.cos(0.1), 0, +math.sin(0.1)])  # Sign(0) = +1
    expected = (np.array([1, 0, 0]) + 10 * rgyro) / 11
    np.testing.assert_allclose(f.up, expected / np.linalg.norm(expected), rtol=0, atol=1e-12)


def test_one_hand_computed_step():
    # Level, 0.5 rad/s about X for 0.1 s, accelerometer still level: Ayz = 0.05, Axz = 0.
    f = Starlino()
    f.update((0, 0, 0), (0, 0, 2 * G), 0.0)  # |Racc| does not matter: it is normalised
    f.update((0.5, 0, 0), (0, 0, G), 0.1)
    rgyro = np.array([0, math.sin(0.05), math.cos(0.05)])
    expected = (np.array([0, 0, 1]) + 10 * rgyro) / 11
    np.testing.assert_allclose(f.up, expected / np.linalg.norm(expected), rtol=0, atol=1e-12)


def test_defaults_are_the_seeds():
    p = StarlinoParams()
    assert (p.w_gyro, p.rz_threshold, p.average_rate, p.max_dt) == (10.0, 0.1, False, 1.0)
    assert filters.get("starlino") is Starlino


def test_a_reading_far_from_one_g_is_flagged_but_used_as_the_seed_does():
    from imubus_contract.messages import ACC_DISTURBED

    f = filters.create("starlino")
    assert not f.update((0.0, 0.0, 0.0), (0.0, 0.0, 9.81), 0.0) & ACC_DISTURBED  # initialises at rest
    assert not f.update((0.0, 0.0, 0.0), (0.0, 0.0, 9.81), 0.01) & ACC_DISTURBED
    before = f.up
    flags = f.update((0.0, 0.0, 0.0), (0.01, 0.01, 0.01), 0.01)  # free fall: the seed still takes its direction
    assert flags & ACC_DISTURBED
    w = f.params.w_gyro
    expected = np.add(np.full(3, 1 / np.sqrt(3)), w * np.array(before)) / (1 + w)
    np.testing.assert_allclose(f.up, expected / np.linalg.norm(expected), atol=1e-15)
    assert f.update((0.0, 0.0, 0.0), (0.0, 0.0, 1.3 * 9.80665), 0.01) & ACC_DISTURBED
    assert not f.update((0.0, 0.0, 0.0), (0.0, 0.0, 1.2 * 9.80665), 0.01) & ACC_DISTURBED
