"""Board profiles as TOML files: the shipped ones convert known values; bad files give clear errors."""

import argparse
import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from imubus_calibrate.convert import Conversion
from imubus_calibrate.profiles import (PROFILE_DIR, add_profile_arguments, load_profile, profile_from_args,
                                       profile_names)
from imubus_contract import messages

ACC, GYRO = messages.ACC_SATURATED, messages.GYRO_SATURATED


def counts_of(**slots):
    """(1, 6) counts with the given slots set, e.g. counts_of(s2=16384)."""
    c = np.zeros((1, 6), dtype=np.int64)
    for k, v in slots.items():
        c[0, int(k[1:])] = v
    return c


def raw_batch(counts):
    counts = np.atleast_2d(counts)
    raw = messages.empty(messages.Kind.RAW, len(counts))
    raw["counts"] = counts
    return raw


def sat(profile, counts):
    """ACC/GYRO saturation bits per row."""
    flags = Conversion(profile).calibrate_batch(raw_batch(counts))["flags"]
    return [int(f & (ACC | GYRO)) for f in flags]


def test_shipped_profiles_are_listed_and_load():
    assert profile_names() == ["acc_gyro", "mavlink", "mpu6050"]
    for name in profile_names():
        p = load_profile(name)
        assert p.name == name and len(p.channels) == 6 and len(p.acc_slots) == 3
        assert len(p.gyro_slots) == len(p.gyro_zero) == (2 if p.gyro_kind == "seed_2axis" else 3)
        assert p.source == str(PROFILE_DIR / f"{name}.toml")


def test_acc_gyro_gives_the_seeds_worked_numbers():
    p = load_profile("acc_gyro")
    assert (p.kind, p.gyro_kind, p.adc_bits, p.vref, p.full_scale) == ("analog", "seed_2axis", 10, 3.3, 1023)
    assert p.acc_zero == (1.65,) * 3 and p.acc_per_g == (0.4785,) * 3 and p.gyro_zero == (1.23, 1.23)
    assert p.gyro_per_dps == (0.002, 0.002) and p.gyro_invert == (1, 1)
    assert (p.range_g, p.range_dps, p.end_stops, p.raw_gyro_unit) == (2.0, 500.0, (0, 1023), "V")
    conv = Conversion(p)
    counts = [[586, 630, 561, 571, 323, 0]]
    assert conv.acc_g(counts)[0].tolist() == [(adc * 3.3 / 1023 - 1.65) / 0.4785 for adc in (586, 630, 561)]
    rates = conv.gyro_dps_per_slot(counts)[0]
    assert rates.tolist() == [(adc * 3.3 / 1023 - 1.23) / 0.002 for adc in (571, 323)]
    assert [round(x) for x in rates] == [306, -94]


@pytest.mark.parametrize("acc_range, counts_per_g", [(None, 16384), ("2", 16384), ("4", 8192), ("8", 4096),
                                                    ("16", 2048)])
def test_mpu6050_accelerometer_ranges(acc_range, counts_per_g):
    p = load_profile("mpu6050", None if acc_range is None else {"acc_range_g": acc_range})
    assert p.range_g == float(acc_range or 2) and p.options == (() if acc_range is None else (("acc_range_g", acc_range),))
    conv = Conversion(p)
    np.testing.assert_allclose(conv.acc_g(counts_of(s0=counts_per_g, s1=-counts_per_g, s2=counts_per_g // 2))[0],
                               [1.0, -1.0, 0.5], rtol=0, atol=1e-15)
    cal = conv.calibrate_batch(raw_batch(counts_of(s2=counts_per_g)))
    np.testing.assert_allclose(cal["acc"][0], [0, 0, 9.80665], atol=1e-12)
    assert not cal["flags"][0] & messages.GYRO_Z_ABSENT  # a 3-axis gyro


@pytest.mark.parametrize("gyro_range, counts_per_dps", [(None, 131), ("500", 65.5), ("1000", 32.8),
                                                       ("2000", 16.4)])
def test_mpu6050_gyro_ranges(gyro_range, counts_per_dps):
    p = load_profile("mpu6050", None if gyro_range is None else {"gyro_range_dps": gyro_range})
    assert p.range_dps == float(gyro_range or 250)
    conv = Conversion(p)
    if gyro_range is None:  # ±250 deg/s: 131 counts = 1 deg/s
        np.testing.assert_allclose(conv.gyro_dps_per_slot(counts_of(s3=131, s4=-131, s5=262))[0], [1, -1, 2])
    counts = counts_of(s3=round(10 * counts_per_dps), s4=0, s5=-round(10 * counts_per_dps))
    np.testing.assert_allclose(conv.body_rates(counts)[0], np.radians([10, 0, -10]), rtol=2e-3)


def test_mpu6050_int16_end_stops_and_over_range():
    p = load_profile("mpu6050", {"acc_range_g": "4"})
    assert p.end_stops == (-32768, 32767) and p.raw_gyro_unit == "counts" and p.counts_per_raw_unit == 1.0
    rows = np.array([
        [0, 0, 8192, 0, 0, 0],  # 1 g, at rest
        [-32768, 0, 8192, 0, 0, 0],  # acc at the low stop (-4 g exactly: not over range, but at the stop)
        [0, 32767, 8192, 0, 0, 0],  # acc at the high stop
        [0, 32760, 8192, 0, 0, 0],  # 3.999 g: within ±4 g
        [0, 0, 8192, 0, -32768, 0],  # gyro at the low stop
        [0, 0, 8192, 0, 0, 32766],  # 250.1 deg/s: over ±250
        [0, 0, 8192, 32000, 0, 0],  # 244.3 deg/s: within
    ])
    assert sat(p, rows) == [0, ACC, ACC, 0, GYRO, GYRO, 0]
    # The int16 span at ±16 g: 32760 counts are 15.996 g, within range; 32767 is the end stop.
    assert sat(load_profile("mpu6050", {"acc_range_g": "16"}), rows[1:4]) == [ACC, ACC, 0]


def test_mavlink_is_si_with_no_end_stops():
    p = load_profile("mavlink")
    assert (p.kind, p.gyro_kind, p.end_stops, p.range_g, p.range_dps) == ("digital", "3axis", None, None, None)
    conv = Conversion(p)
    np.testing.assert_allclose(conv.acc_g(counts_of(s0=98066, s2=-98066))[0], [1, 0, -1], atol=1e-5)
    np.testing.assert_allclose(conv.gyro_dps_per_slot(counts_of(s3=17453, s4=-17453))[0], [1, -1, 0], atol=1e-4)
    cal = conv.calibrate_batch(raw_batch(counts_of(s2=98067, s5=1_000_000)))  # 9.8067 m/s², 1 rad/s
    np.testing.assert_allclose(cal["acc"][0], [0, 0, 9.8067], atol=1e-9)
    np.testing.assert_allclose(cal["gyro"][0], [0, 0, 1.0], atol=1e-12)
    # Huge values are neither end stops nor over range: the messages say no range.
    assert sat(p, [[2**31 - 1, -2**31, 0, 2**31 - 1, 0, -2**31]]) == [0]


def test_analog_over_range_and_end_stops():
    p = load_profile("acc_gyro")
    assert sat(p, [[512, 512, 700, 380, 380, 0], [0, 512, 700, 380, 380, 0], [512, 512, 700, 380, 1023, 0],
                   [809, 512, 512, 512, 380, 0], [512, 512, 512, 692, 380, 0]]) == [0, ACC, GYRO, ACC, GYRO]


def test_profile_from_a_toml_path_and_the_cli_arguments(tmp_path):
    text = (PROFILE_DIR / "mpu6050.toml").read_text().replace('name = "mpu6050"', 'name = "my_board"')
    text = text.replace('axes = ["+x", "+y", "+z"]', 'axes = ["+y", "-x", "+z"]')
    path = tmp_path / "my_board.toml"
    path.write_text(text)
    parser = argparse.ArgumentParser()
    add_profile_arguments(parser)
    assert profile_from_args(parser.parse_args([])).name == "acc_gyro"
    args = parser.parse_args(["--profile", str(path), "--profile-option", "gyro_range_dps=500",
                              "--profile-option", "acc_range_g=16"])
    p = profile_from_args(args)
    assert (p.name, p.source, p.range_dps, p.range_g, p.acc_per_g[0]) == ("my_board", str(path), 500, 16, 2048)
    # Slot 3 measures +y, slot 4 -x.
    np.testing.assert_allclose(Conversion(p).body_rates(counts_of(s3=655, s4=1310))[0],
                               np.radians([-20, 10, 0]), atol=1e-12)
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        profile_from_args(parser.parse_args(["--profile", "mpu6050", "--profile-option", "acc_range_g"]))
    help_text = parser.format_help()
    assert "--profile NAME|PATH" in help_text and "mpu6050" in help_text and "KEY=VALUE" in help_text


ANALOG = (PROFILE_DIR / "acc_gyro.toml").read_text()
DIGITAL = (PROFILE_DIR / "mpu6050.toml").read_text()


@pytest.mark.parametrize("base, old, new, message", [
    (ANALOG, "vref = 3.3", "vref = 3.3\nvoltage = 5", "unknown key voltage"),
    (ANALOG, "range_g = 2", "range_g = 2\nrange = 3", "unknown key accelerometer.range "),
    (ANALOG, "invert = [1, 1]", "invert = [1, 1]\naxes = [\"+x\", \"+y\"]", "unknown key gyroscope.axes"),
    (ANALOG, "adc_bits = 10\n", "", "missing field adc_bits"),
    (ANALOG, "sensitivity_v_per_dps = 0.002\n", "", "missing field gyroscope.sensitivity_v_per_dps"),
    (ANALOG, ANALOG[ANALOG.index("[gyroscope]"):], "", "missing table [gyroscope]"),
    (ANALOG, "vref = 3.3", 'vref = "3.3"', "vref: expected a finite number, got '3.3'"),
    (ANALOG, "adc_bits = 10", "adc_bits = 10.5", "adc_bits: expected an integer, got 10.5"),
    (ANALOG, "zero_v = 1.65", "zero_v = [1.65, 1.65]", "accelerometer.zero_v: expected a number or a list of 3"),
    (ANALOG, "slots = [3, 4]", "slots = [3, 2]", "must be distinct"),
    (ANALOG, "invert = [1, 1]", "invert = [2, 1]", "gyroscope.invert: [2, 1] must be +1 or -1"),
    (ANALOG, 'kind = "analog"', 'kind = "optical"', "kind: expected \"analog\" or \"digital\""),
    (ANALOG, '"AdcGyroYZ", ""]', '"AdcGyroYZ"]', "channels: expected a list of 6 strings"),
    (ANALOG, '"AdcGyroYZ", ""]', '"", ""]', "channels: slot 4 is used but has no name"),
    (ANALOG, "sensitivity_v_per_g = 0.4785", "sensitivity_v_per_g = 0", "sensitivities must be nonzero"),
    (DIGITAL, 'axes = ["+x", "+y", "+z"]', 'axes = ["+x", "+x", "+z"]', "gyroscope.axes"),
    (DIGITAL, "range_g = 2  #", "range_g = 3  #", "accelerometer.range_g: default 3 is not one of the ranges"),
    (DIGITAL, "{ range_g = 4, counts_per_g = 8192 }", "{ range_g = 4, count_per_g = 8192 }",
     "unknown key accelerometer.ranges[1].count_per_g"),
    (DIGITAL, "end_stops = [-32768, 32767]", "end_stops = [-32768]", "end_stops: expected a list of 2 integers"),
    (DIGITAL, 'kind = "3axis"', 'kind = "4axis"', "gyroscope.kind: expected \"seed_2axis\" or \"3axis\""),
    (DIGITAL, "zero_counts = 0\naxes", "zero_counts = 0\nzero_v = 1\naxes", "unknown key gyroscope.zero_v"),
])
def test_profile_errors_name_the_file_and_field(tmp_path, base, old, new, message):
    assert old in base
    path = tmp_path / "board.toml"
    path.write_text(base.replace(old, new, 1))
    with pytest.raises(ValueError) as e:
        load_profile(str(path))
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value)


def test_option_errors_and_unreadable_files(tmp_path):
    with pytest.raises(ValueError, match=r"mpu6050.toml: option acc_range_g=3: not one of the ranges in "
                                         r"accelerometer.ranges \(2, 4, 8, 16\)"):
        load_profile("mpu6050", {"acc_range_g": "3"})
    with pytest.raises(ValueError, match=r"option gyro_range_dps=fast: not one of the ranges in gyroscope.ranges"):
        load_profile("mpu6050", {"gyro_range_dps": "fast"})
    with pytest.raises(ValueError, match="unknown profile option acc_range \\(known: acc_range_g, gyro_range_dps\\)"):
        load_profile("mpu6050", {"acc_range": "4"})
    with pytest.raises(ValueError, match="acc_gyro.toml: option acc_range_g: the profile has no accelerometer.ranges"):
        load_profile("acc_gyro", {"acc_range_g": "2"})
    with pytest.raises(ValueError, match="unknown profile 'mpu9250': expected one of acc_gyro, mavlink, mpu6050"):
        load_profile("mpu9250")
    with pytest.raises(ValueError, match="cannot read the profile"):
        load_profile(str(tmp_path / "absent.toml"))
    (tmp_path / "broken.toml").write_text("name = \n")
    with pytest.raises(ValueError, match="broken.toml: not valid TOML"):
        load_profile(str(tmp_path / "broken.toml"))


def test_axis_map_rewires_the_gyro():
    p = load_profile("acc_gyro").with_gyro_zero((1.23, 1.25))
    m = p.with_axis_map([4, 3], [1, -1])
    assert m.gyro_slots == (4, 3) and m.gyro_invert == (1, -1) and m.gyro_zero == (1.25, 1.23)  # zero follows its slot
    with pytest.raises(ValueError, match=r"slot\(s\) \[5\] are not gyro slots"):
        p.with_axis_map([3, 5], [1, 1])
    with pytest.raises(ValueError, match="must be distinct"):
        p.with_axis_map([3, 3], [1, 1])
    # 3-axis: x and y only keep the profile's z channel.
    q = load_profile("mpu6050").with_axis_map([4, 3], [-1, 1])
    assert (q.gyro_slots, q.gyro_invert, q.gyro_axes) == ((4, 3, 5), (-1, 1, 1), ("+x", "+y", "+z"))
    np.testing.assert_allclose(Conversion(q).gyro_dps_per_slot(counts_of(s3=131, s4=262, s5=393))[0], [-2, 1, 3])


def test_the_docs_list_every_shipped_profile_and_their_examples_load(tmp_path):
    text = (Path(__file__).parents[1] / "docs" / "profiles.md").read_text()
    for name in profile_names():
        assert f"| `{name}` |" in text
    examples = re.findall(r"```toml\n(.*?)```", text, re.S)
    assert len(examples) == 2
    for i, example in enumerate(examples):
        (tmp_path / f"{i}.toml").write_text(example)
    mine, seed = load_profile(str(tmp_path / "0.toml")), load_profile(str(tmp_path / "1.toml"))
    assert mine.gyro_axes == ("+y", "-x", "+z") and load_profile(str(tmp_path / "0.toml"), {"acc_range_g": "2"})
    shipped = load_profile("acc_gyro")
    assert dataclasses.replace(seed, description=shipped.description, source=shipped.source) == shipped
