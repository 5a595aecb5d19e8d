"""imubus-fuse offline: CSV in, CSV out, and a one-line error with exit code 2 for every bad input."""

import subprocess
import sys

import numpy as np
import pytest

from imubus_contract import csvio
from imubus_fuse.cli import main

G = 9.81
UP = np.array([0.2, -0.4, 0.9]) / np.linalg.norm([0.2, -0.4, 0.9])


def _cli(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own errors
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def _write(path, text):
    path.write_text(text)
    return str(path)


def _static_csv(tmp_path, n=50):
    rows = ["t,ax,ay,az,gx,gy,gz,extra"]
    for k in range(n):
        a = G * UP
        rows.append(f"{k * 0.01},{a[0]},{a[1]},{a[2]},0,0,0,7")
    return _write(tmp_path / "cal.csv", "\n".join(rows) + "\n")


def _rotate(q, v):
    w, x, y, z = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return r @ v


def test_static_tilted_device(tmp_path, capsys):
    src, dst = _static_csv(tmp_path), str(tmp_path / "att.csv")
    code, out, err = _cli(["--algorithm", "starlino", "--input", src, "--output", dst,
                           "--param", "w_gyro=5", "--param", "average_rate=true"], capsys)
    assert code == 0, err
    assert "starlino: 50 samples" in err and "samples/s" in err and "rejected: none" in err
    att = csvio.read_columns(dst, ["t", "qw", "qx", "qy", "qz", "rx", "ry", "rz"])
    r = np.column_stack([att["rx"], att["ry"], att["rz"]])
    q = np.column_stack([att["qw"], att["qx"], att["qy"], att["qz"]])
    np.testing.assert_allclose(att["t"], np.arange(50) * 0.01, atol=1e-12)
    np.testing.assert_allclose(r, np.tile(UP, (50, 1)), atol=1e-9)  # Rest = normalised acc
    for qk, rk in zip(q, r):
        np.testing.assert_allclose(_rotate(qk, rk), [0, 0, 1], atol=1e-9)  # q maps up to earth z


def test_rejections_are_summarised(tmp_path, capsys):
    src = _write(tmp_path / "cal.csv", "t,ax,ay,az,gx,gy,gz\n0,0,0,9.8,0,0,0\n0.01,nan,0,9.8,0,0,0\n"
                                        "0.02,0,0,0,0,0,0\n0.03,0,0,9.8,0,0,0\n")
    code, _, err = _cli(["--input", src, "--output", str(tmp_path / "att.csv")], capsys)
    assert code == 0 and "rejected: acc_nonfinite=1, acc_zero=1" in err


def _one_line_error(code, err, *needles):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.parametrize("content, needles", [
    ("t,ax,ay,az,gx,gy\n0,0,0,1,0,0\n", ["missing column(s) gz"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,1,0,0,0\n0.01,0,x,1,0,0,0\n", [":3:", "column ay", "'x' is not a number"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,1,0,0,0\n0,0,0,1,0,0,0\n", ["column t", "time does not increase"]),
    ("t,ax,ay,az,gx,gy,gz\n", ["no data rows"]),
])
def test_bad_files(tmp_path, capsys, content, needles):
    src = _write(tmp_path / "cal.csv", content)
    _one_line_error(*_cli(["--input", src, "--output", str(tmp_path / "att.csv")], capsys)[::2], *needles)
    assert not (tmp_path / "att.csv").exists()


@pytest.mark.parametrize("extra, needles", [
    (["--algorithm", "nope"], ["invalid choice: 'nope'", "starlino"]),
    (["--param", "bogus=1"], ["unknown parameter 'bogus'", "w_gyro"]),
    (["--param", "w_gyro=-3"], ["w_gyro=-3.0 is out of range"]),
    (["--param", "average_rate=perhaps"], ["not a boolean"]),
])
def test_bad_options(tmp_path, capsys, extra, needles):
    src = _static_csv(tmp_path)
    _one_line_error(*_cli(["--algorithm", "starlino", "--input", src, "--output", str(tmp_path / "att.csv"), *extra],
                          capsys)[::2], *needles)


def test_missing_file_and_unwritable_output(tmp_path, capsys):
    _one_line_error(*_cli(["--input", str(tmp_path / "none.csv"), "--output", str(tmp_path / "a.csv")],
                          capsys)[::2], "none.csv", "cannot open")
    src = _static_csv(tmp_path)
    _one_line_error(*_cli(["--input", src, "--output", str(tmp_path / "no" / "dir.csv")], capsys)[::2],
                    "cannot write")
    _one_line_error(*_cli(["--input", src], capsys)[::2], "--input needs --output")
    _one_line_error(*_cli(["--output", str(tmp_path / "a.csv")], capsys)[::2], "--output needs --input")


def test_list_algorithms_from_the_installed_entry_point():
    p = subprocess.run([sys.executable, "-m", "imubus_fuse", "--list-algorithms"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0 and "starlino" in p.stdout.strip().split(",")


def test_help_lists_the_parameters(capsys):
    code, out, _ = _cli(["--help"], capsys)
    assert code == 0
    for needle in ("--algorithm", "--param NAME=VALUE", "--input", "--output", "--list-algorithms",
                   "w_gyro=10.0", "rz_threshold=0.1", "average_rate=False", "max_dt=1.0"):
        assert needle in out


def test_an_offline_only_algorithm_is_refused_live_and_run_on_a_file(tmp_path, capsys):
    from imubus_fuse import cli

    code, _, err = _cli(["--algorithm", "smoother", "--duration", "1"], capsys)
    _one_line_error(code, err, "smoother: offline only", "imubus-fuse --input", "imubus eval")
    # Live, 'all' means every algorithm that can run live; on a file the smoother is one of them.
    live = cli.configure(cli.build_parser().parse_args(["--algorithm", "all"]))
    assert "smoother" not in [f.name for f in live] and "inertial" in [f.name for f in live]
    src, dst = _static_csv(tmp_path), str(tmp_path / "att.csv")
    code, _, err = _cli(["--algorithm", "smoother", "--input", src, "--output", dst], capsys)
    assert code == 0, err
    att = csvio.read_columns(dst, ["rx", "ry", "rz"])
    np.testing.assert_allclose(np.column_stack([att["rx"], att["ry"], att["rz"]]), np.tile(UP, (50, 1)), atol=1e-9)


def test_imubus_up_refuses_an_offline_only_algorithm_before_starting_anything():
    p = subprocess.run([sys.executable, "-m", "imubus", "up", "--algorithm", "inertial,smoother", "--duration", "1",
                        "--viz", "none"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "smoother: offline only" in p.stderr and "started" not in p.stdout + p.stderr
