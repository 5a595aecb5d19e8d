"""What a new user reads: help texts, messages, and the README's promises about files."""

import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO
from imubus.cli import build_parser, main
from imubus_acquire import record
from imubus_acquire import service as acquire_cli
from imubus_acquire import vdev
from imubus_calibrate import cli as calibrate_cli
from imubus_contract import csvio
from imubus_fuse import cli as fuse_cli
from imubus_record import service as record_cli
from imubus_viz import service as viz_cli

PARSERS = {"imubus-acquire": acquire_cli.build_parser, "imubus-calibrate": calibrate_cli.build_parser,
           "imubus-fuse": fuse_cli.build_parser, "imubus-viz": viz_cli.build_parser,
           "imubus-vdev": vdev.build_parser, "imubus-record": record_cli.build_parser,
           "imubus up": lambda: build_parser()._subparsers._group_actions[0].choices["up"],
           "imubus record": lambda: build_parser()._subparsers._group_actions[0].choices["record"],
           "imubus info": lambda: build_parser()._subparsers._group_actions[0].choices["info"],
           "imubus eval": lambda: build_parser()._subparsers._group_actions[0].choices["eval"],
           **{f"imubus {c}": (lambda c=c: build_parser()._subparsers._group_actions[0].choices[c])
              for c in ("ls", "echo", "hz", "latency", "check")}}


@pytest.mark.parametrize("name", list(PARSERS))
def test_help_names_each_default_once(name):
    text = PARSERS[name]().format_help()
    assert "(default: None)" not in text
    for option in re.split(r"\n  (?=-)", text):
        said, _, appended = option.partition("(default:")
        assert not appended or "default " not in said and "default:" not in said, option


def test_imubus_help_names_every_command():
    text = build_parser().format_help()
    for command in ("imubus-acquire", "imubus-calibrate", "imubus-fuse", "imubus-viz", "imubus-record", "imubus-vdev",
                    "up", "record", "info", "eval", "ls", "echo", "hz", "latency", "check"):
        assert command in text


def test_the_readme_names_the_columns_the_recorder_writes():
    readme = (REPO / "README.md").read_text()
    columns = re.search(r"`raw.csv` has columns `([^`]+)`", readme).group(1)
    assert columns.split(",") == record.COLUMNS


def test_eval_of_an_empty_file_says_it_is_empty(tmp_path, capsys):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    assert main(["eval", str(empty), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "the file is empty" in err and "ground truth" not in err


def test_messages_print_numbers_as_numbers(tmp_path):
    with pytest.raises(csvio.CsvError) as e:
        csvio.check_time(tmp_path / "x.csv", np.array([4.99, 4.995, 4.995]))
    assert "(4.995 then 4.995)" in str(e.value) and "np." not in str(e.value)


def test_vdev_and_acquire_agree_on_the_csv_columns():
    from imubus_acquire.formats.csv_counts import DEFAULT_COLUMNS

    assert vdev.build_parser().get_default("columns") == DEFAULT_COLUMNS


def test_calibrate_says_where_it_saves_calibrations(rendezvous, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "imubus_calibrate", *rendezvous.service_args(),
                           "--calibration-dir", str(tmp_path / "cals"), "--duration", "0.5"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f"new calibrations are saved in {tmp_path / 'cals'}" in proc.stderr


@pytest.mark.parametrize("module", ["imubus_acquire", "imubus_calibrate", "imubus_fuse", "imubus_viz", "imubus_record"])
def test_a_bad_device_name_is_one_line_not_a_traceback(module):
    extra = ["out.mcap"] if module == "imubus_record" else []
    proc = subprocess.run([sys.executable, "-m", module, "--device", "a/b", *extra], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "invalid device 'a/b'" in proc.stderr
