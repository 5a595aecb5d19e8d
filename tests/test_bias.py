"""Online gyro-bias tracking (imubus_calibrate.bias): convergence at rest, immunity to slow rotation, clamp."""

import logging
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from imubus_acquire.board import BoardParams
from imubus_acquire.sim import Simulator
from imubus_calibrate.bias import DEG, BiasParams, BiasTracker
from imubus_calibrate.convert import Conversion
from imubus_calibrate.profiles import load_profile
from imubus_calibrate.service import LiveCalibration
from imubus_calibrate.stillness import StillLimits
from imubus_contract import codec, messages
from imubus_contract.sequence import SeqWatch

G = 9.80665
RATE_HZ = 100.0


def samples(seconds, bias_dps=(0.5, 0.0, 0.0), rotation_dps=0.0, axis=0, t0=0.0, up0=(0.0, 0.0, 1.0),
            gyro_noise_dps=0.2, acc_noise_g=0.005, seed=0, rate_hz=RATE_HZ):
    """(t s, gyro rad/s, acc m/s²) of a sensor turning at rotation_dps about body `axis` (0 rest).

    The gyro reads the rotation plus the bias plus white noise; the accelerometer reads gravity,
    whose direction in the sensor frame turns the other way, plus white noise.
    """
    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate_hz))
    t = t0 + np.arange(n) / rate_hz
    w = np.zeros(3)
    w[axis] = rotation_dps * DEG
    gyro = w + (np.asarray(bias_dps) + rng.normal(0, gyro_noise_dps, (n, 3))) * DEG
    # d(up)/dt = -w × up in the sensor frame: a rotation of up by -angle about the axis.
    angle = -w[axis] * (t - t0)
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    up = np.tile(np.asarray(up0, dtype=float), (n, 1))
    up[:, i], up[:, j] = c * up0[i] - s * up0[j], s * up0[i] + c * up0[j]
    acc = (up + rng.normal(0, acc_noise_g, (n, 3))) * G
    return t, gyro, acc


def feed(tracker, t, gyro, acc, batch=10):
    """Feed in batches; returns (corrected gyro, bias_dps after each batch)."""
    out, history = [], []
    for k in range(0, len(t), batch):
        out.append(tracker.update(t[k:k + batch], gyro[k:k + batch], acc[k:k + batch]))
        history.append(tracker.bias_dps)
    return np.concatenate(out), np.array(history)


def converged(bias_dps=(0.5, 0.0, 0.0), seconds=30.0, **kw) -> BiasTracker:
    tracker = BiasTracker(**kw)
    feed(tracker, *samples(seconds, bias_dps))
    return tracker


def test_converges_at_rest_within_0_05_dps_after_25_s():
    tracker = BiasTracker()
    t, gyro, acc = samples(30.0, bias_dps=(0.5, -0.3, 0.2))
    out, history = feed(tracker, t, gyro, acc)
    err = np.abs(history - [0.5, -0.3, 0.2]).max(axis=1)  # one row per 0.1 s
    # Nothing moves during the first rest_s (FusionOffset's timer) plus confirm_s.
    assert np.all(history[:40] == 0.0)
    # Then a first-order approach, time constant 1/(2π·0.02 Hz) ≈ 8 s: 0.5 deg/s -> 0.05 in ~22 s.
    assert err[100] > 0.15  # 10 s: still on its way
    assert err[250:].max() < 0.05, err[250:].max()  # from 25 s of rest on
    assert tracker.state == "tracking" and tracker.reason == ""
    # The bias is removed from the gyro it returns: the last 5 s average zero.
    assert np.abs(out[-500:].mean(axis=0) / DEG).max() < 0.05


def test_the_result_does_not_depend_on_batching():
    t, gyro, acc = samples(12.0)
    a, b = BiasTracker(), BiasTracker()
    out_a, _ = feed(a, t, gyro, acc, batch=1)
    out_b, _ = feed(b, t, gyro, acc, batch=37)
    np.testing.assert_array_equal(out_a, out_b)
    assert a.bias_dps == b.bias_dps and a.updates == b.updates > 0


def test_at_1_khz_it_converges_as_at_100_hz_whatever_the_batching():
    # A window of 1000 samples and a second of increments waiting: more than the buffers start with.
    t, gyro, acc = samples(30.0, bias_dps=(0.5, -0.3, 0.2), rate_hz=1000.0)
    a, b = BiasTracker(), BiasTracker()
    out_a, history = feed(a, t, gyro, acc, batch=100)
    out_b, _ = feed(b, t, gyro, acc, batch=1)
    np.testing.assert_array_equal(out_a, out_b)
    assert np.all(history[:40] == 0.0)  # rest_s + confirm_s, as at 100 Hz
    assert np.abs(np.array(a.bias_dps) - [0.5, -0.3, 0.2]).max() < 0.05 and a.state == "tracking"


@pytest.mark.parametrize("batch", [1, 7])
def test_records_corrected_in_place_match_update(batch):
    # The live path: CALIBRATED records in ns, corrected in place, through window assessments and buffer growth.
    t, gyro, acc = samples(12.0, bias_dps=(0.5, -0.3, 0.2), rate_hz=1000.0)
    records = messages.empty(messages.Kind.CALIBRATED, len(t))
    records["t_sensor_ns"] = np.round(t * 1e9).astype(np.int64)
    records["gyro"], records["acc"] = gyro, acc
    a, b = BiasTracker(), BiasTracker()
    expected, _ = feed(a, records["t_sensor_ns"], records["gyro"], records["acc"], batch=batch)
    for k in range(0, len(t), batch):
        b.correct(records[k:k + batch])
    np.testing.assert_array_equal(records["gyro"], expected)
    assert not np.array_equal(expected, gyro)
    assert a.bias_dps == b.bias_dps and a.updates == b.updates > 0


@pytest.mark.parametrize("finish", [True, False])
def test_the_live_service_tracks_message_by_message_as_the_offline_tracker(finish):
    # LiveCalibration converts and tracks a payload's records in one compiled call, resumed from Python at
    # each window assessment (after the payload is sent: finish(); or, without it, before the next message):
    # the same samples as the conversion then the tracker over the whole stream.
    # 3 s at rest, then moving; the gyro's zero 0.75 and -0.5 deg/s off the datasheet's, a bias to track.
    raw, _ = Simulator(1000.0, seed=3, params=BoardParams(gyro_zero_rate_v=(1.2315, 1.229))).next_batch(6000, 0)
    params = BiasParams(rest_s=1.0, confirm_s=0.5)
    svc = SimpleNamespace(log=logging.getLogger("test_bias"), device="live0", detail=None,
                          count=lambda *a: None, drop=lambda *a: None, count_seen=lambda *a: None)
    live = LiveCalibration(svc, load_profile("acc_gyro"), StillLimits(), measure=False, bias=params)
    got, left = [], 0
    for i in range(len(raw)):  # as the service does: the payload, then what is left of the tracker's work
        got.append(codec.view(live.process(codec.encode(messages.Kind.RAW, raw[i:i + 1]), 1)[0])[1])
        left += live._rest is not None
        if finish:
            live.finish()
    live.finish()
    got = np.concatenate(got)
    assert left >= 50  # a window assessed every 0.1 s, once its sample was out
    conversion = Conversion(load_profile("acc_gyro"))
    expected = conversion.calibrate_batch(raw, extra_flags=messages.ZERO_RATE_UNCALIBRATED)
    offline = BiasTracker(axes=(True, True, conversion.has_z), params=params)
    expected["gyro"] = offline.update(expected["t_sensor_ns"], expected["gyro"], expected["acc"])
    np.testing.assert_array_equal(got, expected)
    assert live.tracker.updates == offline.updates > 0


TOP_SEQ = 2**64 - 1


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1, 1, 1, 2, 0, -3, "top", "zero"]), st.booleans()), min_size=1,
                max_size=25))
@example([(1, False), ("top", False), ("zero", False), (1, False), (1, True), (1, False)])
def test_the_live_service_follows_one_sample_messages_as_seq_watch(steps):
    # calibrate tells a one-sample message that goes on from its compiled call, on SeqWatch's state: the same
    # flags and counts as SeqWatch.follow() over the same records, through holes, steps back, RESTART flags, and
    # the largest seq followed by 0 (a step back, not the next seq).
    raw, _ = Simulator(1000.0, seed=4).next_batch(len(steps), 0)
    seq = 100
    for k, (step, flagged) in enumerate(steps):
        seq = TOP_SEQ if step == "top" else 0 if step == "zero" else (seq + step) % 2**64  # as u8
        raw["seq"][k], raw["flags"][k] = seq, messages.RESTART if flagged else 0
    seen = []
    svc = SimpleNamespace(log=logging.getLogger("test_bias"), device="live0", detail=None,
                          count=lambda *a: None, drop=lambda *a: None, count_seen=seen.append)
    live = LiveCalibration(svc, load_profile("acc_gyro"), StillLimits(), measure=False)
    got = np.concatenate([codec.view(live.process(codec.encode(messages.Kind.RAW, raw[k:k + 1]), 1)[0])[1]
                          for k in range(len(raw))])
    expected, watch = Conversion(load_profile("acc_gyro")).calibrate_batch(raw), SeqWatch()
    shown = [watch.follow(expected[k:k + 1]) for k in range(len(raw))]
    assert got["flags"].tolist() == (expected["flags"] | messages.ZERO_RATE_UNCALIBRATED).tolist()
    assert [(s.missing, s.restarts) for s in seen] == [(s.missing, s.restarts) for s in shown if not s.in_order]
    assert live.seqs.last == watch.last == int(raw["seq"][-1])


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("rotation_dps", [1.0, 1.5, 2.0])
def test_a_slow_rotation_is_not_taken_for_bias(rotation_dps, axis):
    # Below the 3 deg/s gyro threshold, so FusionOffset alone would learn it; the rest window sees
    # the accelerometer's direction turn 0.5 deg within about 0.5 s, before an increment is confirmed (1 s).
    tracker = converged()
    before = tracker.bias_dps
    _, history = feed(tracker, *samples(30.0, rotation_dps=rotation_dps, axis=axis, t0=30.0, seed=1))
    moved = np.abs(history - before).max()
    assert moved < 0.01, moved  # stated bound: 0.01 deg/s for 1-2 deg/s rotations
    assert tracker.state == "moving"
    assert tracker.reason.startswith("acc direction turned ") and tracker.reason.endswith(": the device is rotating")


def test_a_rotation_at_rest_then_rest_again_tracks_again():
    tracker = converged()
    feed(tracker, *samples(10.0, rotation_dps=1.5, t0=30.0, seed=1))
    assert tracker.state != "tracking"
    up = (0.0, -math.sin(math.radians(15)), math.cos(math.radians(15)))  # where 10 s at 1.5 deg/s left it
    feed(tracker, *samples(6.0, t0=40.0, up0=up, seed=2))
    assert tracker.state == "tracking"


def test_linear_acceleration_is_not_rest():
    tracker = BiasTracker()
    t, gyro, acc = samples(10.0)
    acc *= 1.2  # |acc| 1.2 g: the device is being accelerated
    _, history = feed(tracker, t, gyro, acc)
    assert np.all(history == 0.0) and tracker.state == "moving"
    assert tracker.reason.startswith("|acc| 1.")
    assert tracker.reason.endswith(" g outside 1 ± 0.1 g: the device is accelerating")


def test_a_fast_rotation_is_not_rest():
    tracker = BiasTracker()
    _, history = feed(tracker, *samples(10.0, rotation_dps=10.0))
    assert np.all(history == 0.0)
    assert tracker.reason.startswith("gyro x +10.") and "beyond ±3" in tracker.reason


def test_the_clamp_stops_tracking():
    # A zero rate 6 deg/s off but tracked from 4.9 deg/s: the bias reaches the 5 deg/s limit and stays.
    tracker = BiasTracker(bias_rad_s=(4.9 * DEG, 0.0, 0.0))
    _, history = feed(tracker, *samples(30.0, bias_dps=(6.0, 0.0, 0.0)))
    assert tracker.state == "clamped"
    assert math.hypot(*tracker.bias_dps) == pytest.approx(5.0, abs=1e-9)
    assert history.max() <= 5.0 + 1e-9
    clamped = tracker.bias_dps
    feed(tracker, *samples(10.0, bias_dps=(6.0, 0.0, 0.0), t0=30.0, seed=3))
    assert tracker.state == "clamped" and tracker.bias_dps == clamped
    tracker.reset()  # e.g. after a new zero-rate measurement
    assert tracker.state == "moving" and tracker.bias_dps == [0.0, 0.0, 0.0]


def test_a_two_axis_gyro_keeps_z_untouched():
    tracker = BiasTracker(axes=(True, True, False))
    t, gyro, acc = samples(30.0, bias_dps=(0.5, -0.4, 0.0))
    gyro[:, 2] = 0.0  # no Z gyro: the board reads 0
    out, _ = feed(tracker, t, gyro, acc)
    assert tracker.bias_dps[2] == 0.0 and np.all(out[:, 2] == 0.0)
    np.testing.assert_allclose(tracker.bias_dps[:2], [0.5, -0.4], atol=0.05)


def test_gaps_and_bad_samples_restart_the_rest_timer():
    tracker = BiasTracker()
    t, gyro, acc = samples(20.0)
    t[1000:] += 5.0  # a 5 s hole in sensor time
    gyro[1500] = np.nan
    out, history = feed(tracker, t, gyro, acc)
    assert np.isnan(out[1500]).all() and np.isfinite(np.delete(out, 1500, axis=0)).all()
    # Tracking started at 4 s, stopped at the hole (10 s), and again at the NaN (15 s): 4 s rest each.
    changed = np.flatnonzero(np.diff(history[:, 0]) != 0) + 1  # 0.1 s batches in which the bias changed
    assert changed.min() == 40 and not np.any((changed >= 100) & (changed < 140))
    assert not np.any((changed >= 150) & (changed < 190)) and changed.max() > 190


def test_parameters_are_checked():
    with pytest.raises(ValueError, match="rest_s must be a positive number"):
        BiasParams(rest_s=0)
    with pytest.raises(ValueError, match="threshold_dps"):
        BiasParams(threshold_dps=math.nan)
    with pytest.raises(ValueError, match="axes"):
        BiasTracker(axes=(False, False, False))
    with pytest.raises(ValueError, match="times"):
        BiasTracker().update([0.0], np.zeros((2, 3)), np.zeros((2, 3)))
