"""Calibrate: the seed's formulas and worked numbers, SI mapping, flags, zero rate, offline CLI."""

import math

import numpy as np
import pytest

from imubus_calibrate import convert
from imubus_calibrate.cli import main
from imubus_calibrate.convert import Conversion
from imubus_calibrate.profiles import load_profile
from imubus_calibrate.stillness import StillLimits, window_end
from imubus_calibrate.zero_rate import ZeroRateMeter, measure
from imubus_contract import messages
from imubus_contract.csvio import read_columns

P = load_profile("acc_gyro")
COUNTS_PER_V = 1023 / 3.3


def raw_batch(counts, t_s=None, flags=0):
    """A RAW batch of the given counts (n, 5 or 6) at sensor times t_s (s)."""
    counts = np.atleast_2d(counts)
    raw = messages.empty(messages.Kind.RAW, len(counts))
    raw["counts"][:, :counts.shape[1]] = counts
    raw["seq"] = np.arange(len(counts)) + 100
    raw["t_sensor_ns"] = np.round((np.arange(len(counts)) * 0.01 if t_s is None else t_s) * 1e9)
    raw["t_host_ns"] = 1_700_000_000_000_000_000 + np.arange(len(counts))
    raw["flags"] = flags
    return raw


def synthetic(n, rate_hz=100.0, acc=(0.0, 0.0, 1.0), zero_v=(1.245, 1.23), gyro_dps=(0.0, 0.0),
              noise_counts=0.4, t0=0.0, seed=0):
    """(t s, counts (n, 6)) of the acc_gyro board: acc in g, gyro rates (RateAxz, RateAyz) deg/s."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate_hz
    acc_v = 1.65 + np.broadcast_to(np.asarray(acc, dtype=float), (n, 3)) * 0.4785
    gyro_v = np.asarray(zero_v) + np.broadcast_to(np.asarray(gyro_dps, dtype=float), (n, 2)) * 0.002
    volts = np.concatenate([acc_v, gyro_v], axis=1)
    counts = np.zeros((n, 6), dtype=np.int64)
    counts[:, :5] = np.clip(np.round(volts * COUNTS_PER_V + rng.normal(0, noise_counts, (n, 5))), 0, 1023)
    return t, counts


# -- the seed's worked numbers ----------------------------------------------------------------------
def test_seed_accelerometer_example():
    r = convert.acc_g([[586, 630, 561, 0, 0, 0]], P)[0]
    # Formula 2 written out.
    exact = [(adc * 3.3 / 1023 - 1.65) / 0.4785 for adc in (586, 630, 561)]
    np.testing.assert_allclose(r, exact, rtol=0, atol=1e-12)
    # The seed rounds volts to two decimals at each step: 1.89-1.65=0.24 -> ~0.50 g etc.
    seed = [round(round(round(adc * 3.3 / 1023, 2) - 1.65, 2) / 0.4785, 2) for adc in (586, 630, 561)]
    assert seed == [0.50, 0.79, 0.33]
    np.testing.assert_allclose(r, seed, atol=0.01)


def test_seed_gyro_example():
    rates = convert.gyro_dps([[0, 0, 0, 571, 323, 0]], P)[0]
    exact = [(adc * 3.3 / 1023 - 1.23) / 0.002 for adc in (571, 323)]
    np.testing.assert_allclose(rates, exact, rtol=0, atol=1e-12)
    assert [round(x) for x in rates] == [306, -94]


# -- SI conversion, mapping, flags -------------------------------------------------------------------
def test_si_conversion_and_gyro_mapping():
    counts = np.array([[586, 630, 561, 571, 323, 0]])
    raw = raw_batch(counts, flags=messages.GAP)
    cal = convert.calibrate_batch(raw, P, calibration_id=7, extra_flags=messages.ZERO_RATE_UNCALIBRATED)
    assert cal.dtype == messages.CALIBRATED
    np.testing.assert_allclose(cal["acc"][0], convert.acc_g(counts, P)[0] * 9.80665, atol=1e-12)
    rate_axz, rate_ayz = convert.gyro_dps(counts, P)[0]
    # RateAxz = -wy, RateAyz = +wx; no Z gyro.
    np.testing.assert_allclose(cal["gyro"][0], [math.radians(rate_ayz), -math.radians(rate_axz), 0.0], atol=1e-12)
    for name in ("seq", "t_sensor_ns", "t_host_ns"):
        assert cal[name][0] == raw[name][0]
    assert cal["calibration_id"][0] == 7
    assert cal["flags"][0] == messages.GAP | messages.GYRO_Z_ABSENT | messages.ZERO_RATE_UNCALIBRATED


def test_rotation_about_each_axis_lands_on_the_right_body_axis():
    # +50 deg/s on the XZ channel only: rotation about -Y. +50 on YZ only: rotation about +X.
    zero = round(1.23 * COUNTS_PER_V)
    # Zero rate set to a whole count's voltage so that 31 counts are an exact rate.
    prof = P.with_gyro_zero((zero * 3.3 / 1023,) * 2)
    counts = np.array([[512, 512, 512, zero + 31, zero, 0], [512, 512, 512, zero, zero + 31, 0]])
    gyro = convert.calibrate_batch(raw_batch(counts), prof)["gyro"]
    rate = math.radians(31 * 3.3 / 1023 / 0.002)
    np.testing.assert_allclose(gyro, [[0, -rate, 0], [rate, 0, 0]], atol=1e-12)
    # Inverting a channel flips its sign; the slots can be rewired by an axis map.
    gyro2 = convert.calibrate_batch(raw_batch(counts), prof.with_axis_map([4, 3], [-1, 1]))["gyro"]
    np.testing.assert_allclose(gyro2, [[rate, 0, 0], [0, rate, 0]], atol=1e-12)


def test_flags_saturation_and_gyro_z_absent():
    counts = np.array([
        [512, 512, 700, 380, 380, 0],  # normal
        [0, 512, 700, 380, 380, 0],  # acc at the low stop
        [512, 512, 1023, 380, 380, 0],  # acc at the high stop
        [512, 512, 700, 1023, 380, 0],  # gyro at the high stop
        [512, 512, 700, 380, 0, 0],  # gyro at the low stop
        [512, 2000, 700, 380, -5, 0],  # beyond the range on both
        [1, 512, 1022, 1, 1022, 0],  # one count inside the stops, but beyond ±2 g and ±500 deg/s
        [808, 512, 512, 691, 512, 0],  # 1.999 g and 499.5 deg/s: within range
        [809, 512, 512, 692, 512, 0],  # 2.006 g and 502.7 deg/s: over range
    ])
    flags = convert.calibrate_batch(raw_batch(counts), P)["flags"]
    acc, gyro = messages.ACC_SATURATED, messages.GYRO_SATURATED
    assert np.all(flags & messages.GYRO_Z_ABSENT)
    assert [int(f & (acc | gyro)) for f in flags] == [0, acc, acc, gyro, gyro, acc | gyro, acc | gyro, 0, acc | gyro]
    np.testing.assert_array_equal(convert.calibrate_batch(raw_batch(counts), P)["gyro"][:, 2], 0.0)


def test_empty_batch_and_finite_guard():
    cal = convert.calibrate_batch(messages.empty(messages.Kind.RAW, 0), P)
    assert len(cal) == 0 and cal.dtype == messages.CALIBRATED
    cal = convert.calibrate_batch(raw_batch([[512, 512, 700, 380, 380, 0]] * 3), P)
    cal["acc"][1, 0] = np.nan
    assert convert.finite_rows(cal).tolist() == [True, False, True]


# -- the Conversion object -------------------------------------------------------------------------
def test_conversion_matches_the_seed_formulas_and_reports_raw_units():
    conv = Conversion(P)
    counts = np.array([[586, 630, 561, 571, 323, 0]])
    np.testing.assert_allclose(conv.gyro_raw(counts)[0], [571 * 3.3 / 1023, 323 * 3.3 / 1023], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(conv.gyro_dps_per_slot(counts), convert.gyro_dps(counts, P))
    rate_axz, rate_ayz = conv.gyro_dps_per_slot(counts)[0]
    np.testing.assert_allclose(conv.body_rates(counts)[0], [math.radians(rate_ayz), -math.radians(rate_axz), 0])
    assert conv.calibration_id == 0 and P.raw_gyro_unit == "V" and P.counts_per_raw_unit == 1023 / 3.3
    cal = conv.calibrate_batch(raw_batch(counts), bias_rad_s=[0.01, -0.02, 0.5])
    np.testing.assert_allclose(cal["gyro"][0], conv.body_rates(counts)[0] - [0.01, -0.02, 0.0], atol=1e-15)


# -- zero rate --------------------------------------------------------------------------------------
def feed_in_batches(meter, t, counts, sizes=(7, 13, 50, 1)):
    verdicts, i, k = [], 0, 0
    while i < len(t) and meter.state == "measuring":
        n = sizes[k % len(sizes)]
        verdicts += meter.feed(t[i:i + n], counts[i:i + n])
        i, k = i + n, k + 1
    return verdicts, i


def test_zero_rate_recovered_from_still_data():
    t, counts = synthetic(300, zero_v=(1.245, 1.2217), acc=(0.1, -0.2, 0.97))
    meter = ZeroRateMeter(P)
    verdicts, used = feed_in_batches(meter, t, counts)
    assert meter.state == "calibrated" and len(verdicts) == 1 and verdicts[0].still
    assert abs(meter.zero_v[0] - 1.245) < 0.002 and abs(meter.zero_v[1] - 1.2217) < 0.002
    stats = meter.result.stats
    assert stats.n == 100 and stats.t_end_s == pytest.approx(0.99)  # one 1.0 s window at 100 Hz
    assert max(stats.gyro_std_dps) < 1.0 and 0.9 < stats.acc_norm_min_g <= stats.acc_norm_max_g < 1.1
    assert used <= 101 + 50
    assert meter.feed(t[:10], counts[:10]) == []  # done: further samples are ignored


def test_moving_device_is_refused_with_the_reason_then_retried():
    t1, moving = synthetic(200, gyro_dps=(0.0, 0.0))
    moving[:, 3] += np.round(8 * np.sin(np.arange(200) / 5)).astype(int)  # XZ channel swings ±13 deg/s
    t2, still = synthetic(100, t0=2.0, seed=1)
    t3, shaken = synthetic(100, acc=(0.0, 0.0, 1.3), t0=3.0, seed=2)
    meter = ZeroRateMeter(P, StillLimits(window_s=1.0, gyro_std_dps=1.0, acc_norm_tol_g=0.1))
    verdicts = meter.feed(t1, moving)
    assert [v.still for v in verdicts] == [False, False]
    assert verdicts[0].reasons[0].startswith("gyro XZ std ") and "deg/s > 1" in verdicts[0].reason
    assert verdicts[0].stats.gyro_std_dps[0] > 5 and verdicts[0].stats.gyro_std_dps[1] < 1
    assert meter.state == "measuring" and meter.zero_v is None
    # |acc| far from 1 g is refused too, naming the figure.
    v = measure(t3, shaken, P, StillLimits())
    assert not v.still and v.reasons == (f"|acc| {v.stats.acc_norm_max_g:.3f} g outside 1 ± 0.1 g",)
    assert v.stats.acc_norm_max_g == pytest.approx(1.3, abs=0.03)
    # The next still window is accepted.
    assert [v.still for v in meter.feed(t2, still)] == [True]
    assert abs(meter.zero_v[0] - 1.245) < 0.002


def test_zero_rate_times_out_with_a_clear_message():
    t, counts = synthetic(1200, rate_hz=100.0)
    counts[:, 4] += np.round(10 * np.sin(np.arange(1200) / 3)).astype(int)
    meter = ZeroRateMeter(P, StillLimits(window_s=1.0), timeout_s=5.0)
    verdicts, used = feed_in_batches(meter, t, counts)
    assert meter.state == "timed_out" and meter.zero_v is None
    assert len(verdicts) == 5 and not any(v.still for v in verdicts)
    assert 5.0 <= t[used - 1] < 5.6
    msg = meter.timeout_message()
    assert "no still window of 1 s in 5 s of sensor time" in msg and "gyro YZ std" in msg


def test_time_going_back_restarts_the_window():
    t, counts = synthetic(200)
    meter = ZeroRateMeter(P)
    assert meter.feed(t[:80], counts[:80]) == []  # 0 .. 0.79 s: not a full window yet
    assert meter.feed(t[:70], counts[80:150]) == []  # back to 0 s: the window restarts there
    assert meter.state == "measuring"
    assert [v.still for v in meter.feed(t[70:100], counts[150:180])] == [True]
    assert meter.result.stats.n == 100 and meter.result.stats.t_start_s == 0.0
    assert meter.elapsed_s == pytest.approx(0.79 + 0.69 + 0.30)


def test_window_end():
    assert window_end(np.array([0.0]), 1.0) is None
    assert window_end(np.arange(99) / 100, 1.0) is None
    assert window_end(np.arange(150) / 100, 1.0) == 99
    with pytest.raises(ValueError):
        StillLimits(window_s=0)


# -- offline CLI ------------------------------------------------------------------------------------
HEADER = "t,AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ"


def write_raw(path, t, counts, extra=False):
    with open(path, "w") as f:
        f.write(HEADER + (",note\n" if extra else "\n"))
        for ti, c in zip(t, counts):
            f.write(f"{ti:.6f}," + ",".join(str(int(x)) for x in c[:5]) + (",x\n" if extra else "\n"))


def run_cli(capsys, *argv):
    code = main(list(argv))
    err = capsys.readouterr().err
    return code, err


def test_offline_round_trip_with_datasheet_values(tmp_path, capsys):
    t, counts = synthetic(50, acc=(0.5, 0.79, 0.33), gyro_dps=(30.0, -10.0))
    counts[3] = [586, 630, 561, 571, 323, 0]
    write_raw(tmp_path / "raw.csv", t, counts, extra=True)
    code, err = run_cli(capsys, "--profile", "acc_gyro", "--input", str(tmp_path / "raw.csv"),
                        "--output", str(tmp_path / "cal.csv"))
    assert code == 0
    assert err.count("\n") == 1 and "50 samples" in err and "0.490 s" in err and "datasheet" in err
    assert "XZ 1.2300 V" in err
    out = read_columns(tmp_path / "cal.csv", ["t", "ax", "ay", "az", "gx", "gy", "gz"])
    assert list(out) == ["t", "ax", "ay", "az", "gx", "gy", "gz"]
    np.testing.assert_allclose(out["t"], t, atol=1e-9)
    cal = convert.calibrate_batch(raw_batch(counts), P)
    got = np.column_stack([out[c] for c in ("ax", "ay", "az", "gx", "gy", "gz")])
    np.testing.assert_allclose(got, np.column_stack([cal["acc"], cal["gyro"]]), rtol=1e-9, atol=1e-12)
    # The seed's worked sample: (0.50, 0.79, 0.33) g and RateAxz 306, RateAyz -94 deg/s.
    np.testing.assert_allclose(got[3, :3] / 9.80665, [0.502, 0.799, 0.334], atol=1e-3)
    np.testing.assert_allclose(np.degrees(got[3, 3:5]), [-94.03, -305.97], atol=0.01)


def test_offline_measured_zero_rate(tmp_path, capsys):
    t1, still = synthetic(100, zero_v=(1.245, 1.235))
    t2, turning = synthetic(100, zero_v=(1.245, 1.235), gyro_dps=(40.0, 0.0), t0=1.0, seed=3)
    write_raw(tmp_path / "raw.csv", np.concatenate([t1, t2]), np.concatenate([still, turning]))
    code, err = run_cli(capsys, "--input", str(tmp_path / "raw.csv"), "--output", str(tmp_path / "cal.csv"),
                        "--measure-zero-rate", "0.5")
    assert code == 0 and "measured over the first 0.5 s" in err
    out = read_columns(tmp_path / "cal.csv", ["gx", "gy", "gz"])
    assert abs(np.degrees(out["gy"][:100].mean())) < 0.3 and abs(np.degrees(out["gx"][:100].mean())) < 0.3
    assert np.degrees(out["gy"][100:].mean()) == pytest.approx(-40.0, abs=1.0)  # RateAxz = -wy


def test_offline_refuses_to_measure_while_moving(tmp_path, capsys):
    t, counts = synthetic(100, gyro_dps=(0.0, 0.0))
    counts[:, 3] += np.round(8 * np.sin(np.arange(100) / 4)).astype(int)
    write_raw(tmp_path / "raw.csv", t, counts)
    code, err = run_cli(capsys, "--input", str(tmp_path / "raw.csv"), "--output", str(tmp_path / "cal.csv"),
                        "--measure-zero-rate", "0.5")
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "device moves in the first 0.5 s" in err and "gyro XZ std" in err
    assert not (tmp_path / "cal.csv").exists()


@pytest.mark.parametrize("content, message", [
    ("t,AdcRx,AdcRy,AdcRz,AdcGyroXZ\n0,1,2,3,4\n", "missing column(s) AdcGyroYZ"),
    (HEADER + "\n0,512,512,700,380,380\n0.01,512,abc,700,380,380\n", "column AdcRy: 'abc' is not a number"),
    (HEADER + "\n0,512,512,700,380,380\n0.01,512,512,700,380,380\n0.01,512,512,700,380,380\n",
     "time does not increase"),
    (HEADER + "\n0,512,512,700,380.5,380\n", "column AdcGyroXZ: 380.5 in data row 1 is not an ADC count"),
    (HEADER + "\n0,512,512,700,380,380\n0.01,512,512,1024,380,380\n",
     "column AdcRz: 1024 in data row 2 is not an ADC count"),
    (HEADER + "\n", "no data rows"),
    (None, "cannot open"),
])
def test_offline_errors(tmp_path, capsys, content, message):
    src = tmp_path / "raw.csv"
    if content is not None:
        src.write_text(content)
    code, err = run_cli(capsys, "--input", str(src), "--output", str(tmp_path / "cal.csv"))
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("imubus-calibrate: error: ") and "Traceback" not in err
    assert message in err


def test_offline_recording_too_short_and_unwritable_output(tmp_path, capsys):
    t, counts = synthetic(20)
    write_raw(tmp_path / "raw.csv", t, counts)
    code, err = run_cli(capsys, "--input", str(tmp_path / "raw.csv"), "--output", str(tmp_path / "cal.csv"),
                        "--measure-zero-rate", "2")
    assert code == 2 and "shorter than the 2 s asked for by --measure-zero-rate" in err
    code, err = run_cli(capsys, "--input", str(tmp_path / "raw.csv"), "--output", str(tmp_path / "no/cal.csv"))
    assert code == 2 and "cannot write" in err and err.count("\n") == 1


def test_offline_option_misuse_is_a_usage_error(tmp_path, capsys):
    assert main(["--output", str(tmp_path / "cal.csv")]) == 2
    assert main(["--input", str(tmp_path / "raw.csv")]) == 2
    assert capsys.readouterr().err.count("\n") == 2  # one line each
    with pytest.raises(SystemExit) as e:
        main(["--input", "x", "--output", "y", "--measure-zero-rate", "-1"])
    assert e.value.code == 2
