"""Gyro axis mapping: the pure detection on simulated turns, its refusals, and the axis-map wizard on files."""

import numpy as np
import pytest

from imubus_acquire.board import BoardParams
from imubus_acquire.motion import Motion
from imubus_acquire.sim import Simulator
from imubus_calibrate import axis_map as am
from imubus_calibrate import wizard
from imubus_calibrate.calibration import Calibration
from imubus_calibrate.convert import Conversion
from imubus_calibrate.profiles import load_profile
from imubus_contract import csvio, frames

ACC_GYRO = load_profile("acc_gyro")
MPU = load_profile("mpu6050")
PITCH = (4.0, 10.5)  # the axis-map script's turn about Y, s
ROLL = (14.5, 21.0)  # and about X


def _sim_data(params=BoardParams(), seed=0):
    raw, truth = Simulator(seed=seed, params=params, motion="axis-map").next_batch(5000, 0)
    conv = Conversion(ACC_GYRO)
    t = raw["t_sensor_ns"] / 1e9
    rates = (conv.gyro_raw(raw["counts"]) - ACC_GYRO.gyro_zero) / ACC_GYRO.gyro_per_dps
    return t, conv.acc_g(raw["counts"]), rates, raw


def _detect(t, acc, rates, span, about, slots=ACC_GYRO.gyro_slots):
    inside = (t >= span[0]) & (t < span[1])
    return am.detect(t[inside], acc[inside], rates[inside], slots, about)


@pytest.mark.parametrize("swap, invert, slots, signs", [
    (False, (1, 1), (3, 4), (1, 1)),
    (True, (1, 1), (4, 3), (1, 1)),
    (False, (1, -1), (3, 4), (1, -1)),
    (True, (-1, 1), (4, 3), (-1, 1)),
])
def test_detects_the_simulated_wiring(swap, invert, slots, signs):
    t, acc, rates, _ = _sim_data(BoardParams(gyro_swap=swap, gyro_channel_invert=invert))
    about_y, about_x = _detect(t, acc, rates, PITCH, "y"), _detect(t, acc, rates, ROLL, "x")
    for d in (about_y, about_x):
        assert d.problems == ()
        assert abs(d.correlation) > 0.99 and abs(d.gain) == pytest.approx(1.0, abs=0.02)
        assert d.other_share < 0.01 and d.swing_deg == pytest.approx(80, abs=1)
    result = am.combine(about_y, about_x, "seed_2axis")
    assert (result.slots, result.invert, result.problems) == (slots, signs, ())


def test_two_channels_moving_alike_are_ambiguous():
    t, acc, rates, _ = _sim_data()
    both = np.column_stack([rates[:, 0], 0.9 * rates[:, 0]])
    d = _detect(t, acc, both, PITCH, "y")
    assert any("ambiguous: slots 3 and 4 moved alike" in p for p in d.problems), d.problems


def test_a_channel_that_does_not_follow_the_accelerometer_is_refused():
    t, acc, rates, _ = _sim_data()
    noise = np.column_stack([np.random.default_rng(0).normal(0, 50, len(t)), rates[:, 1]])
    d = _detect(t, acc, noise, PITCH, "y")
    assert any("weak correlation" in p for p in d.problems), d.problems


def test_the_same_slot_for_both_turns_is_refused():
    t, acc, rates, _ = _sim_data()
    about_y = _detect(t, acc, rates, PITCH, "y")
    # The roll turn seen only on slot 3 as well.
    only3 = np.column_stack([rates[:, 1], np.zeros(len(t))])
    about_x = _detect(t, acc, only3, ROLL, "x")
    result = am.combine(about_y, about_x, "seed_2axis")
    assert any("the same slot 3 moved for both turns" in p for p in result.problems), result.problems


def test_a_turn_about_the_wrong_axis_or_too_small_is_refused():
    t, acc, rates, _ = _sim_data()
    wrong = _detect(t, acc, rates, ROLL, "y")  # the roll, analysed as the turn about Y
    assert any("changed by only" in p for p in wrong.problems)
    assert any("not about Y alone" in p for p in wrong.problems)
    short = _detect(t, acc, rates, (PITCH[0] - 2, PITCH[0] + 0.4), "y")  # 13° of the first swing
    assert any("changed by only" in p for p in short.problems), short.problems


def test_angles_follow_the_seed():
    acc = np.array([[np.sin(0.3), 0, np.cos(0.3)], [0, np.sin(-0.2), np.cos(-0.2)]])
    assert am.angle_deg(acc, "y") == pytest.approx([np.degrees(0.3), 0])
    assert am.angle_deg(acc, "x") == pytest.approx([0, np.degrees(-0.2)])


def test_three_axis_roles_are_body_x_and_y():
    # Pitch: up = (-sin p, 0, cos p), so d(Axz)/dt = -wy; a slot reading +wy correlates negatively.
    motion = Motion(script="axis-map")
    t = np.arange(0, 25, 0.005)
    state = motion.at(t)
    up = frames.up_from_quat(state.q)
    w = np.degrees(state.omega)
    slot_rates = np.column_stack([w[:, 1], -w[:, 0], w[:, 2]])  # slot 3 = +wy, slot 4 = -wx, slot 5 = wz
    about_y = _detect(t, up, slot_rates, PITCH, "y", slots=(3, 4, 5))
    about_x = _detect(t, up, slot_rates, ROLL, "x", slots=(3, 4, 5))
    assert (about_y.slot, about_y.sign, about_x.slot, about_x.sign) == (3, -1, 4, -1)
    result = am.combine(about_y, about_x, "3axis")
    assert (result.slots, result.invert, result.problems) == ((4, 3), (-1, 1), ())


# -- the wizard on recordings -------------------------------------------------------------------------
def _acc_gyro_csv(path, params=BoardParams(), seconds=25.0):
    raw, _ = Simulator(seed=1, params=params, motion="axis-map").next_batch(int(seconds * 200), 0)
    columns = {"t": raw["t_sensor_ns"] / 1e9}
    columns.update({name: raw["counts"][:, k] for k, name in enumerate(ACC_GYRO.channels[:5])})
    csvio.write_columns(path, columns)
    return raw


def _run(argv, capsys):
    code = wizard.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_wizard_maps_a_swapped_and_inverted_board_and_the_result_corrects_it(tmp_path, capsys):
    params = BoardParams(gyro_swap=True, gyro_channel_invert=(-1, 1))
    raw = _acc_gyro_csv(tmp_path / "raw.csv", params)
    out_file = tmp_path / "map.toml"
    code, out, err = _run(["axis-map", "--input", str(tmp_path / "raw.csv"), "--output", str(out_file)], capsys)
    assert code == 0, out + err
    assert "RateAxz = slot 4 (AdcGyroYZ), invert -1; RateAyz = slot 3 (AdcGyroXZ), invert +1" in out
    assert "saved calibration" in out and str(out_file) in out
    cal = Calibration.load(out_file)
    assert cal.methods == ("axis-map",) and cal.axis_map.slots == (4, 3) and cal.axis_map.invert == (-1, 1)
    # With the map the body rates follow the truth; with the datasheet wiring they do not.
    truth = Simulator(seed=1, params=params, motion="axis-map").motion.at(raw["seq"] / 200.0).omega
    moving = np.abs(truth[:, :2]).max(axis=1) > np.radians(20)
    mapped = Conversion(ACC_GYRO, cal).body_rates(raw["counts"])
    plain = Conversion(ACC_GYRO).body_rates(raw["counts"])
    # The datasheet zero (1.23 V, not the board's own) leaves an offset of a few deg/s.
    assert np.degrees(np.abs(mapped[moving, :2] - truth[moving, :2])).max() < 12
    assert np.degrees(np.abs(plain[moving, :2] - truth[moving, :2])).max() > 100


def test_wizard_finds_the_default_board_and_prints_the_evidence(tmp_path, capsys):
    _acc_gyro_csv(tmp_path / "raw.csv")
    code, out, err = _run(["axis-map", "--input", str(tmp_path / "raw.csv"), "--output", str(tmp_path / "m.toml"),
                           "--device", "bench"], capsys)
    assert code == 0, out + err
    assert "about Y: slot 3 (AdcGyroXZ) moved" in out and "correlation +1.000 with d(Axz)/dt" in out
    assert "about X: slot 4 (AdcGyroYZ) moved" in out and "correlation +1.000 with d(Ayz)/dt" in out
    cal = Calibration.load(tmp_path / "m.toml")
    assert (cal.axis_map.slots, cal.axis_map.invert, cal.device, cal.board) == ((3, 4), (1, 1), "bench", "acc_gyro")


def test_wizard_refuses_a_recording_without_the_turns(tmp_path, capsys):
    _acc_gyro_csv(tmp_path / "raw.csv", seconds=12.0)  # the rest and the turn about Y only
    code, out, err = _run(["axis-map", "--input", str(tmp_path / "raw.csv"), "--output", str(tmp_path / "m.toml")],
                          capsys)
    assert code == 1
    assert "ended with the turns about Y and X still missing" in err
    assert not (tmp_path / "m.toml").exists()


def test_wizard_maps_a_three_axis_board_and_keeps_its_z(tmp_path, capsys):
    motion = Motion(script="axis-map")
    t = np.arange(0, 25, 0.005)
    state = motion.at(t)
    rng = np.random.default_rng(0)
    acc = frames.up_from_quat(state.q) * 16384 + rng.normal(0, 30, (len(t), 3))
    w = np.degrees(state.omega) * 131 + rng.normal(0, 5, (len(t), 3))
    # gx wired to body -y, gy to body +x, gz to +z.
    columns = {"t": t, "ax": acc[:, 0], "ay": acc[:, 1], "az": acc[:, 2],
               "gx": -w[:, 1], "gy": w[:, 0], "gz": w[:, 2]}
    csvio.write_columns(tmp_path / "mpu.csv", {k: np.rint(v) if k != "t" else v for k, v in columns.items()})
    code, out, err = _run(["axis-map", "--profile", "mpu6050", "--input", str(tmp_path / "mpu.csv"),
                           "--output", str(tmp_path / "m.toml")], capsys)
    assert code == 0, out + err
    assert "body x = slot 4 (gy), invert +1; body y = slot 3 (gx), invert -1" in out
    assert "Z is not observable by the accelerometer" in out and "slot 5" in out
    cal = Calibration.load(tmp_path / "m.toml")
    counts = np.zeros((len(t), 6), dtype=np.int64)
    for k, name in enumerate(MPU.channels):
        counts[:, k] = np.rint(columns[name])
    body = Conversion(MPU, cal).body_rates(counts)
    assert np.degrees(np.abs(body - state.omega)).max() < 0.5
