"""One definition of rest: a steady rotation or a slow rocking is motion for the zero rate (live and
offline), the bias tracking and the guided calibrations alike, with one line naming the motion."""

import logging
import re
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from imubus_acquire.board import Board, BoardParams
from imubus_calibrate import offline
from imubus_calibrate.cli import build_parser
from imubus_calibrate.bias import BiasParams, BiasTracker
from imubus_calibrate.convert import Conversion
from imubus_calibrate.options import still_limits
from imubus_calibrate.profiles import load_profile
from imubus_calibrate.service import LiveCalibration
from imubus_calibrate.stillness import StillLimits, WindowSplitter, assess
from imubus_calibrate.zero_rate import ZeroRateMeter, rest_inputs
from imubus_contract import codec, messages
from imubus_contract.units import DEG, STANDARD_GRAVITY as G

P = load_profile("acc_gyro")
RATE_HZ = 100.0
TRUE_ZERO_V = BoardParams().gyro_zero_rate_v  # the simulated board's zero-rate levels, XZ and YZ
# Enough noise to dither the 1.6 deg/s gyro counts, so that a mean is the true level; the
# accelerometer's is below the Acc_Gyro board's one count.
BOARD = BoardParams(acc_noise_g=0.004, gyro_noise_dps=1.0)
ROTATING = re.compile(r"acc direction turned (\d+\.\d) deg in 1\.0 s, limit 0\.5: the device is rotating")


def roll_counts(roll_deg, rate_dps, seed=0):
    """(t s, counts (n, 6)) of the Acc_Gyro board rolled about X by roll_deg (n,) turning at rate_dps (n,).

    Rolled about X, gravity reads (0, sin roll, cos roll) g and the gyro RateAyz = +wx.
    """
    roll = np.radians(np.asarray(roll_deg, dtype=float))
    acc = np.column_stack([np.zeros_like(roll), np.sin(roll), np.cos(roll)])
    rates = np.column_stack([np.zeros_like(roll), rate_dps])
    t = np.arange(len(roll)) / RATE_HZ
    counts, _ = Board(BOARD, np.random.default_rng(seed)).counts(acc, rates, t)
    return t, counts.astype(np.int64)


def steady_then_rest(rotate_s=2.0, rest_s=2.0, rate_dps=20.0, seed=0):
    """A steady rotation about X from level, then rest where it stopped."""
    t = np.arange(int((rotate_s + rest_s) * RATE_HZ)) / RATE_HZ
    turning = t < rotate_s
    return roll_counts(rate_dps * np.minimum(t, rotate_s), np.where(turning, rate_dps, 0.0), seed)


def rocking(seconds=20.0, amplitude_deg=5.0, hz=0.2, seed=0):
    """A board rocked about X: roll = amplitude·sin(2π·hz·t), the gyro its derivative."""
    t = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
    w = 2 * np.pi * hz
    return roll_counts(amplitude_deg * np.sin(w * t), amplitude_deg * w * np.cos(w * t), seed)


def zero_error_dps(zero_v) -> np.ndarray:
    """How far a measured zero (XZ, YZ volts) is from the board's, deg/s."""
    return (np.asarray(zero_v) - TRUE_ZERO_V) / 0.002


def calibrated(t, counts):
    """What the bias tracker receives: (t s, gyro rad/s, acc m/s²), with the board's true zero in force."""
    cal = Conversion(P.with_gyro_zero(TRUE_ZERO_V)).calibrate_batch(raw_batch(t, counts))
    return t, cal["gyro"].astype(float), cal["acc"].astype(float)


def raw_batch(t, counts):
    raw = messages.empty(messages.Kind.RAW, len(t))
    raw["seq"] = np.arange(len(t))
    raw["t_sensor_ns"] = np.round(np.asarray(t) * 1e9)
    raw["counts"] = counts
    return raw


def track(tracker, t, gyro, acc, batch=10):
    """Feed in batches; (bias_dps, state, rest_time_s) after each."""
    history = []
    for k in range(0, len(t), batch):
        tracker.update(t[k:k + batch], gyro[k:k + batch], acc[k:k + batch])
        history.append((tracker.bias_dps, tracker.state, tracker.rest_time_s))
    return history


# -- a steady rotation ---------------------------------------------------------------------------------
def test_the_zero_rate_meter_refuses_a_steady_rotation_then_measures_the_rest():
    # 20 deg/s about X for 2 s: the gyro is constant and |acc| 1 g; only gravity's direction turns.
    # Judged on the gyro's std and |acc| alone, the first window was taken and the zero was 20 deg/s off.
    t, counts = steady_then_rest()
    meter = ZeroRateMeter(P)
    verdicts = meter.feed(t, counts)
    assert [v.still for v in verdicts] == [False, False, True]
    for v in verdicts[:2]:
        assert len(v.reasons) == 1 and "\n" not in v.reason
        assert float(ROTATING.fullmatch(v.reason).group(1)) == pytest.approx(20.0, abs=0.3)
    assert verdicts[0].stats.turn_deg == pytest.approx(20.0, abs=0.3)
    assert max(verdicts[0].stats.gyro_std_dps) < 2.0  # what the gyro test alone saw: rest
    assert meter.state == "calibrated" and meter.result.stats.t_start_s == pytest.approx(2.0)
    np.testing.assert_allclose(zero_error_dps(meter.zero), 0.0, atol=0.4)


def test_offline_refuses_a_steady_rotation_in_the_zero_rate_window():
    t, counts = steady_then_rest()
    conversion = Conversion(P)
    with pytest.raises(offline.OfflineError) as e:
        offline.measure_zero_rate(t, counts, conversion, StillLimits())
    message = str(e.value)
    assert "\n" not in message and message.startswith("cannot measure the gyro zero rate: the device moves in the "
                                                      "first 1 s (acc direction turned ")
    assert message.endswith(": the device is rotating)")
    rest = t >= 2.0
    cal = offline.measure_zero_rate(t[rest], counts[rest], conversion, StillLimits())
    np.testing.assert_allclose(zero_error_dps(cal.gyro.zero), 0.0, atol=0.4)


def test_the_bias_tracker_does_not_learn_a_steady_rotation():
    t, counts = steady_then_rest(rotate_s=10.0, rest_s=0.0)
    rest_t, rest_counts = roll_counts(np.zeros(int(20 * RATE_HZ)), np.zeros(int(20 * RATE_HZ)), seed=1)
    # FusionOffset's gyro threshold alone would catch 20 deg/s; raised out of the way, the rest test must.
    for params in (BiasParams(), BiasParams(threshold_dps=50.0)):
        tracker = BiasTracker(axes=(True, True, False), params=params)
        track(tracker, *calibrated(rest_t, rest_counts))
        assert tracker.state == "tracking"
        before = tracker.bias_dps
        history = track(tracker, *calibrated(t + 20.0, counts))
        assert all(state == "moving" for _, state, _ in history[10:])  # once the rest window has seen it
        assert np.abs(np.array([b for b, _, _ in history]) - before).max() < 0.01
        assert tracker.reason.endswith(": the device is rotating")
    assert ROTATING.fullmatch(tracker.reason)


def test_the_live_service_refuses_a_steady_rotation(tmp_path):
    svc = SimpleNamespace(log=logging.getLogger("test_stillness"), device="still0", detail=None,
                          count=lambda *a, **k: None, drop=lambda *a, **k: None, count_seen=lambda *a: None)
    live = LiveCalibration(svc, P, StillLimits(), save_dir=tmp_path)
    t, counts = steady_then_rest()
    raw = raw_batch(t, counts)
    live.process(codec.encode(messages.Kind.RAW, raw), len(raw))
    assert live.zero_rate_state == "calibrated"
    assert live.meter.result.stats.t_start_s == pytest.approx(2.0)
    np.testing.assert_allclose(zero_error_dps(live.meter.zero), 0.0, atol=0.4)
    assert live.meter.limits is live.tracker.limits  # one definition of rest for both


# -- a slow rocking ------------------------------------------------------------------------------------
@pytest.mark.parametrize("amplitude_deg, hz", [(5.0, 0.2), (20.0, 0.16)])
def test_a_slow_rocking_is_never_rest(amplitude_deg, hz):
    # ±20° at 0.16 Hz turns at up to 20 deg/s, nearly constant around its middle: where a window
    # fell there, the zero was 18-21 deg/s off.
    t, counts = rocking(amplitude_deg=amplitude_deg, hz=hz)
    meter = ZeroRateMeter(P, timeout_s=15.0)
    verdicts = meter.feed(t, counts)
    assert meter.state == "timed_out" and len(verdicts) == 15 and not any(v.still for v in verdicts)
    assert all(v.reason.endswith(": the device is rotating") for v in verdicts)
    # Offline, whatever the phase the recording starts at.
    for start in range(0, int(1 / hz * RATE_HZ), 10):
        with pytest.raises(offline.OfflineError, match="the device is rotating"):
            offline.measure_zero_rate(t[start:], counts[start:], Conversion(P), StillLimits())
    # The bias tracker, even with FusionOffset's gyro threshold out of the way.
    tracker = BiasTracker(axes=(True, True, False), params=BiasParams(threshold_dps=50.0))
    history = track(tracker, *calibrated(t, counts))
    assert all(state == "moving" and rest == 0.0 for _, state, rest in history)
    assert tracker.bias_dps == [0.0, 0.0, 0.0]
    # The guided calibrations' windows.
    acc_g, gyro = rest_inputs(counts, Conversion(P))
    assert not any(w.still for w in WindowSplitter().feed(t, acc_g, gyro))


def test_a_board_at_rest_is_rest():
    t, counts = roll_counts(np.full(400, 30.0), np.zeros(400))  # resting on a slope
    meter = ZeroRateMeter(P)
    (verdict,) = meter.feed(t, counts)
    assert verdict.still and verdict.reason == "" and verdict.stats.turn_deg < 0.5
    np.testing.assert_allclose(zero_error_dps(meter.zero), 0.0, atol=0.4)


# -- one definition ------------------------------------------------------------------------------------
def test_the_limits_decide_for_every_user():
    # 1 deg/s about X: a turn of 1 deg per window, over the default 0.5 but under a 2 deg limit.
    t, counts = steady_then_rest(rotate_s=20.0, rest_s=0.0, rate_dps=1.0)
    conversion = Conversion(P)
    acc_g, gyro = rest_inputs(counts, conversion)
    for limits, at_rest in ((StillLimits(), False), (StillLimits(max_turn_deg=2.0), True)):
        meter = ZeroRateMeter(P, limits)
        meter.feed(t, counts)
        assert (meter.state == "calibrated") == at_rest
        try:
            offline.measure_zero_rate(t, counts, conversion, limits)
            measured = True
        except offline.OfflineError:
            measured = False
        assert measured == at_rest
        tracker = BiasTracker(axes=(True, True, False), limits=limits)
        states = [state for _, state, _ in track(tracker, *calibrated(t, counts))]
        assert ("tracking" in states) == at_rest
        windows = WindowSplitter(limits).feed(t, acc_g, gyro)
        assert all(w.still == at_rest for w in windows)
    # The same samples give the same verdict, whichever user asks.
    first = assess(t[:100], acc_g[:100], gyro[:100], StillLimits(), ["XZ", "YZ"])
    assert ZeroRateMeter(P).feed(t[:100], counts[:100])[0].reason == first.reason != ""


def test_the_bias_tracker_assesses_the_last_window_ten_times_a_window():
    t, counts = steady_then_rest(rotate_s=1.5, rest_s=2.0)
    _, gyro_si, acc_si = calibrated(t, counts)
    acc_g, gyro = acc_si / G, gyro_si[:, :2] / DEG  # what the rest test sees: the x and y gyro
    tracker = BiasTracker(axes=(True, True, False))
    seen = []
    for i in range(len(t)):
        before = tracker.window
        tracker.update(t[i:i + 1], gyro_si[i:i + 1], acc_si[i:i + 1])
        if tracker.window is not before:
            seen.append((i, tracker.window))
    # Ten assessments per window once the first is full, each of exactly the last 1 s of samples.
    assert [i for i, _ in seen[:3]] == [99, 109, 119]
    for i, w in seen:
        expected = assess(t[i - 99:i + 1], acc_g[i - 99:i + 1], gyro[i - 99:i + 1], StillLimits(), ["x", "y"])
        assert w.n == 100 and w.reason == expected.reason
    assert not seen[0][1].still and seen[-1][1].still
    # A gap starts the window again: the next assessment comes a whole window after it.
    tracker.update(t[-1:] + 10.0, gyro_si[-1:], acc_si[-1:])
    assert tracker.reason == "a time step of 10 s"
    for k in range(98):
        tracker.update(t[-1:] + 10.01 + k / 100, gyro_si[-1:], acc_si[-1:])
    assert tracker.window is seen[-1][1] and tracker.reason.startswith("less than 1 s of samples")


def test_the_command_line_sets_one_rest_test():
    defaults = still_limits(build_parser().parse_args([]))
    assert defaults == StillLimits()
    args = build_parser().parse_args(["--zero-rate-window", "2", "--still-max-turn", "1.5", "--still-acc-std", "0.03",
                                      "--still-gyro-std", "3", "--still-acc-tol", "0.2"])
    assert still_limits(args) == replace(StillLimits(), window_s=2.0, max_turn_deg=1.5, acc_std_g=0.03,
                                         gyro_std_dps=3.0, acc_norm_tol_g=0.2)
    assert still_limits(build_parser().parse_args(["--still-window", "0.5"])).window_s == 0.5
    with pytest.raises(ValueError, match="max_turn_deg must be a positive number"):
        StillLimits(max_turn_deg=0)
    help_text = build_parser().format_help()
    for flag, unit in (("--still-max-turn", "deg"), ("--still-acc-std", "g"), ("--still-gyro-std", "deg/s"),
                       ("--still-acc-tol", "g")):
        assert flag in help_text and f", {unit} (else: " in " ".join(help_text.split())



def test_a_window_of_a_row_buffers_columns_keeps_its_figures_and_reasons_once_the_buffer_moves_on():
    # The bias tracker assesses columns of its window's rows in place, and reads the reason later.
    rng = np.random.default_rng(5)
    rows = np.column_stack([np.arange(500) / 500, rng.normal(0, 0.05, (500, 3)) + [0, 0, 1],
                            rng.normal(0, 5, (500, 2))])
    window = assess(rows[:, 0], rows[:, 1:4], rows[:, 4:], StillLimits(), ["XZ", "YZ"])
    copied = assess(rows[:, 0].copy(), rows[:, 1:4].copy(), rows[:, 4:].copy(), StillLimits(), ["XZ", "YZ"])
    rows[:] = 0.0  # the buffer moves on before the status reads the reason
    assert not window.still and window.reason == copied.reason and "gyro XZ std" in window.reason
    assert window.duration_s == copied.duration_s == pytest.approx(1.0)
