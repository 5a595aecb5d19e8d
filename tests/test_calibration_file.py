"""Calibration files: exact round trip, content ids, refusals, and their effect on the conversion."""

import math
import re
from pathlib import Path

import numpy as np
import pytest

from imubus_calibrate import calibration as calmod
from imubus_calibrate.calibration import AxisMap, Calibration, default_dir, default_path
from imubus_calibrate.convert import Conversion
from imubus_calibrate.offline import calibrate_file
from imubus_calibrate.profiles import load_profile
from imubus_contract import messages
from imubus_contract.csvio import read_columns

P = load_profile("acc_gyro")
CREATED = "2026-12-12T08:30:00Z"


def full(**changes) -> Calibration:
    """A calibration using every section; keyword arguments override Calibration.new's."""
    kw = dict(board="acc_gyro", device="imu0", methods=["zero-rate", "accel-6pos", "axis-map"],
              gyro_zero=[1.2452, 1.2186], gyro_slots=[3, 4], accel_offset_g=[0.01, -0.02, 0.005],
              accel_matrix=[[1.01, 0.002, 0.0], [0.0, 0.99, -0.003], [0.001, 0.0, 1.0]],
              residual_g=[0.001, 0.0004, 0.0021, 1e-05, 0.003, 0.0], axis_map=([3, 4], [1, 1]), created=CREATED)
    kw.update(changes)
    return Calibration.new(**kw)


EXPECTED = """format = "imubus-calibration"
version = 1
id = "{id}"
created = "2026-12-12T08:30:00Z"
board = "acc_gyro"
device = "imu0"
methods = ["zero-rate", "accel-6pos", "axis-map"]

[gyro]
slots = [3, 4]
zero = [1.2452, 1.2186]

[accel]
offset_g = [0.01, -0.02, 0.005]
matrix = [[1.01, 0.002, 0.0], [0.0, 0.99, -0.003], [0.001, 0.0, 1.0]]
residual_g = [0.001, 0.0004, 0.0021, 1e-05, 0.003, 0.0]

[axis_map]
slots = [3, 4]
invert = [1, 1]
"""


def test_the_documented_example_is_a_valid_file():
    text = (Path(__file__).parents[1] / "docs" / "calibration.md").read_text()
    example = re.findall(r"```toml\n(.*?)```", text, re.S)[0]
    cal = Calibration.from_toml(example)
    assert cal.to_toml() == example and cal.axis_map == AxisMap((4, 3), (-1, 1))


def test_the_file_layout_and_byte_exact_round_trip(tmp_path):
    cal = full()
    text = cal.to_toml()
    assert text == EXPECTED.format(id=cal.id)
    assert len(cal.id) == 8 and int(cal.id, 16) == cal.bus_id != 0
    back = Calibration.from_toml(text)
    assert back == cal and back.to_toml() == text
    path = cal.save(tmp_path / "sub" / "imu0.toml")
    assert path.read_text() == text and Calibration.load(path).to_toml() == text
    # Each optional section alone round-trips too.
    for c in (Calibration.new("mpu6050", "imu1", ["zero-rate"], gyro_zero=[-12.5, 3.0, 40.25], gyro_slots=[3, 4, 5]),
              Calibration.new("acc_gyro", "imu0", ["accel-6pos"], accel_offset_g=[0, 0, 0.1]),
              Calibration.new("acc_gyro", "imu0", ["axis-map"], axis_map=AxisMap((4, 3), (-1, 1)))):
        assert Calibration.from_toml(c.to_toml()).to_toml() == c.to_toml()


def test_the_id_follows_every_value_but_not_created():
    base = full()
    assert full(created="2030-01-01T00:00:00Z").id == base.id
    changed = [full(device="imu1"), full(board="mpu6050", gyro_slots=[3, 4]), full(methods=["zero-rate"]),
               full(gyro_zero=[1.2452, 1.2187]), full(gyro_slots=[4, 3]), full(accel_offset_g=[0.01, -0.02, 0.006]),
               full(accel_matrix=[[1.01, 0.002, 0.0], [0.0, 0.99, -0.003], [0.001, 0.0, 1.0001]]),
               full(residual_g=[0.001] * 6), full(axis_map=([4, 3], [1, 1])), full(axis_map=([3, 4], [1, -1])),
               full(gyro_zero=None), full(accel_offset_g=None, accel_matrix=None, residual_g=None), full(axis_map=None)]
    ids = {c.id for c in changed}
    assert base.id not in ids and len(ids) == len(changed)


def test_merge_joins_methods_and_lets_the_newer_sections_win():
    old = full()
    zero = Calibration.new("acc_gyro", "imu0", ["zero-rate"], gyro_zero=[1.25, 1.22], gyro_slots=[3, 4])
    m = old.merged(zero)
    assert m.methods == old.methods and m.gyro.zero == (1.25, 1.22) and m.accel == old.accel
    assert m.axis_map == old.axis_map and m.id != old.id
    m2 = zero.merged(Calibration.new("acc_gyro", "imu0", ["axis-map"], axis_map=([4, 3], [-1, 1])))
    assert m2.methods == ("zero-rate", "axis-map") and m2.gyro == zero.gyro and m2.axis_map.slots == (4, 3)
    with pytest.raises(ValueError, match="board 'mpu6050'"):
        old.merged(Calibration.new("mpu6050", "imu0", ["zero-rate"], gyro_zero=[1, 2, 3], gyro_slots=[3, 4, 5]))


def replace_line(text, old, new):
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize("old, new, message", [
    ("version = 1", "version = 2", "version: 2 is not supported (this imubus reads version 1)"),
    ('format = "imubus-calibration"', 'format = "other"', "format: expected 'imubus-calibration'"),
    ("zero = [1.2452, 1.2186]", "zero = [1.2453, 1.2186]", "does not match the contents"),
    ("zero = [1.2452, 1.2186]", "zero = [1.2452]", "gyro.zero: expected 2 finite numbers"),
    ("zero = [1.2452, 1.2186]", 'zero = ["a", 1.2186]', "gyro.zero: expected 2 finite numbers"),
    ("slots = [3, 4]\nzero", "slots = [3, 9]\nzero", "gyro.slots: [3, 9]: expected 2 or 3 values"),
    ("invert = [1, 1]", "invert = [1, 0]", "axis_map.invert: [1, 0]: expected 2 values, each +1 or -1"),
    ("offset_g = [0.01, -0.02, 0.005]", "offset = [0.01, -0.02, 0.005]", "unknown key accel.offset"),
    ("offset_g = [0.01, -0.02, 0.005]\n", "", "missing field accel.offset_g"),
    ('device = "imu0"\n', "", "missing field device"),
    ('device = "imu0"', 'device = "imu0"\nowner = "me"', "unknown key owner"),
    ('created = "2026-12-12T08:30:00Z"', 'created = "yesterday"', "created: 'yesterday' must be a UTC time"),
    ('methods = ["zero-rate", "accel-6pos", "axis-map"]', 'methods = ["magic"]', "methods: ['magic']"),
    ("matrix = [[1.01, 0.002, 0.0], ", "matrix = [", "accel.matrix: expected 3 rows"),
    ("version = 1", "version = [", "not valid TOML"),
])
def test_bad_files_are_refused_naming_the_file_and_field(tmp_path, old, new, message):
    path = tmp_path / "imu0-x.toml"
    path.write_text(replace_line(full().to_toml(), old, new))
    with pytest.raises(ValueError) as e:
        Calibration.load(path)
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value)


def test_a_deliberate_edit_is_accepted_with_the_id_the_message_gives(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(replace_line(full().to_toml(), "zero = [1.2452, 1.2186]", "zero = [1.2453, 1.2186]"))
    with pytest.raises(ValueError) as e:
        Calibration.load(path)
    fixed = str(e.value).split('set id = "')[1][:8]
    path.write_text(replace_line(path.read_text(), f'id = "{full().id}"', f'id = "{fixed}"'))
    assert Calibration.load(path).gyro.zero == (1.2453, 1.2186)
    with pytest.raises(ValueError, match="cannot read the calibration"):
        Calibration.load(tmp_path / "absent.toml")


def test_default_directory_and_file_name(tmp_path, monkeypatch):
    monkeypatch.delenv(calmod.ENV_DIR, raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert default_dir() == tmp_path / "data" / "imubus" / "calibrations"  # per user, not the working directory
    monkeypatch.delenv("XDG_DATA_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_dir() == tmp_path / "home" / ".local" / "share" / "imubus" / "calibrations"
    monkeypatch.setenv(calmod.ENV_DIR, str(tmp_path / "cals"))
    cal = full()
    assert default_path("imu0", cal.id) == tmp_path / "cals" / f"imu0-{cal.id}.toml"
    assert cal.save() == tmp_path / "cals" / f"imu0-{cal.id}.toml"
    assert Calibration.load(tmp_path / "cals" / f"imu0-{cal.id}.toml") == cal


def test_new_needs_the_slots_of_a_gyro_zero():
    with pytest.raises(ValueError, match="gyro_zero needs gyro_slots"):
        Calibration.new("acc_gyro", "imu0", ["zero-rate"], gyro_zero=[1.2, 1.2])
    c = Calibration.new("acc_gyro", "imu0", ["zero-rate", "axis-map"], gyro_zero=[1.2, 1.3],
                        axis_map={"slots": [4, 3], "invert": [1, 1]})
    assert c.gyro.slots == (4, 3)
    # numpy numbers, as fits give them, are stored as plain ones.
    c = Calibration.new("acc_gyro", "imu0", ["zero-rate", "axis-map"], gyro_zero=np.array([1.2, 1.3]),
                        gyro_slots=np.array([3, 4]), axis_map=(np.array([4, 3]), np.array([-1, 1])))
    assert c == Calibration.from_toml(c.to_toml()) and type(c.axis_map.slots[0]) is int
    assert calmod._CREATED.match(Calibration.new("acc_gyro", "imu0", ["axis-map"], axis_map=([3, 4], [1, 1])).created)


# -- the calibration in the conversion --------------------------------------------------------------
def raw_batch(counts):
    counts = np.atleast_2d(counts)
    raw = messages.empty(messages.Kind.RAW, len(counts))
    raw["counts"][:, :counts.shape[1]] = counts
    return raw


ZERO = 382  # a whole count near 1.23 V, so that zero levels of ZERO counts make exact rates
ZERO_V = ZERO * 3.3 / 1023


def test_axis_map_swaps_and_inverts_the_gyro_slots():
    counts = np.array([[512, 512, 700, ZERO + 31, ZERO, 0], [512, 512, 700, ZERO, ZERO + 62, 0]])
    rate = math.radians(31 * 3.3 / 1023 / 0.002)
    zero = Calibration.new("acc_gyro", "imu0", ["zero-rate"], gyro_zero=[ZERO_V, ZERO_V], gyro_slots=[3, 4])
    plain = Conversion(P, zero).body_rates(counts)
    np.testing.assert_allclose(plain, [[0, -rate, 0], [2 * rate, 0, 0]], atol=1e-9)
    # Swap the two gyro slots and invert the (new) RateAxz channel: slot 4 feeds RateAxz inverted.
    mapped = zero.merged(Calibration.new("acc_gyro", "imu0", ["axis-map"], axis_map=([4, 3], [-1, 1])))
    conv = Conversion(P, mapped)
    np.testing.assert_allclose(conv.body_rates(counts), [[rate, 0, 0], [0, 2 * rate, 0]], atol=1e-9)
    batch = conv.calibrate_batch(raw_batch(counts))
    assert (batch["calibration_id"] == mapped.bus_id).all() and mapped.bus_id != zero.bus_id
    assert Conversion(P).calibration_id == 0


def test_the_gyro_zero_follows_its_slot_through_the_axis_map():
    counts = np.array([[512, 512, 700, 400, 390, 0]])
    cal = Calibration.new("acc_gyro", "imu0", ["zero-rate", "axis-map"], gyro_zero=[390 * 3.3 / 1023, 400 * 3.3 / 1023],
                          gyro_slots=[4, 3], axis_map=([4, 3], [1, 1]))
    conv = Conversion(P, cal)
    assert conv.profile.gyro_slots == (4, 3)
    np.testing.assert_allclose(conv.gyro_dps_per_slot(counts), [[0, 0]], atol=1e-12)
    assert conv.gyro_raw(counts)[0].tolist() == [390 * 3.3 / 1023, 400 * 3.3 / 1023]
    wrong = Calibration.new("acc_gyro", "imu0", ["zero-rate"], gyro_zero=[1.2, 1.2], gyro_slots=[3, 5])
    with pytest.raises(ValueError, match=r"gyro zero for slot\(s\) \[5\]"):
        Conversion(P, wrong)
    with pytest.raises(ValueError, match="is for board 'mpu6050', not profile 'acc_gyro'"):
        Conversion(P, Calibration.new("mpu6050", "imu0", ["zero-rate"], gyro_zero=[0, 0, 0], gyro_slots=[3, 4, 5]))


def test_accel_correction_offset_and_matrix():
    offset = np.array([0.05, -0.03, 0.02])
    matrix = np.array([[1.02, 0.01, 0.0], [-0.01, 0.98, 0.005], [0.0, 0.002, 1.01]])
    cal = Calibration.new("acc_gyro", "imu0", ["accel-6pos"], accel_offset_g=offset, accel_matrix=matrix,
                          residual_g=[0.002] * 6)
    counts = np.array([[586, 630, 561, 380, 380, 0], [512, 512, 700, 380, 380, 0]])
    conv, plain = Conversion(P, cal), Conversion(P)
    expected = (matrix @ (plain.acc_g(counts) - offset).T).T
    np.testing.assert_allclose(conv.acc_g(counts), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(conv.calibrate_batch(raw_batch(counts))["acc"], expected * 9.80665, atol=1e-12)
    np.testing.assert_array_equal(conv.body_rates(counts), plain.body_rates(counts))
    # Over-range is judged on the sensor's own reading, before the correction.
    assert np.array_equal(conv.saturation_flags(counts), plain.saturation_flags(counts))


def test_offline_conversion_with_a_calibration(tmp_path):
    src, dst = tmp_path / "raw.csv", tmp_path / "cal.csv"
    src.write_text("t,AdcRx,AdcRy,AdcRz,AdcGyroXZ,AdcGyroYZ\n0,512,512,700,413,382\n0.01,512,512,700,382,444\n")
    cal = Calibration.new("acc_gyro", "imu0", ["zero-rate", "axis-map", "accel-6pos"], gyro_zero=[ZERO_V, ZERO_V],
                          gyro_slots=[3, 4], axis_map=([4, 3], [-1, 1]), accel_offset_g=[0, 0, 0.1])
    summary = calibrate_file(str(src), str(dst), P, calibration=cal)
    assert f"calibration {cal.id}" in summary and "XZ 1.2323 V" in summary
    out = read_columns(dst, ["ax", "ay", "az", "gx", "gy", "gz"])
    rate = math.radians(31 * 3.3 / 1023 / 0.002)
    np.testing.assert_allclose(np.column_stack([out["gx"], out["gy"], out["gz"]]), [[rate, 0, 0], [0, 2 * rate, 0]],
                               rtol=1e-9)
    np.testing.assert_allclose(out["az"], (Conversion(P).acc_g([[512, 512, 700, 0, 0, 0]])[0, 2] - 0.1) * 9.80665,
                               rtol=1e-9)
