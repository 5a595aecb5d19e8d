"""`imubus eval`: tables, JSON and plots from simulator and BROAD recordings, checked against independent sums."""

import json

import numpy as np
import pytest

from conftest import SHARED_DATA
from imubus.cli import main
from imubus.evaluate import loaders, metrics
from imubus_acquire.board import BoardParams
from imubus_acquire.record import record_csv
from imubus_acquire.sim import Simulator
from imubus_calibrate import offline
from imubus_calibrate.profiles import profiles
from imubus_calibrate.stillness import StillLimits
from imubus_contract import csvio, frames
from imubus_contract.messages import GYRO_Z_ABSENT
from imubus_fuse import attitude, filters

BROAD_02 = SHARED_DATA / "broad" / "02_undisturbed_slow_rotation_B.csv"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sim_files(tmp_path_factory):
    """Two short raw simulator recordings (rest, then rolling to 120°), different seeds."""
    d = tmp_path_factory.mktemp("sim")
    files = []
    for seed in (1, 2):
        path = d / f"sim{seed}.csv"
        record_csv(Simulator(200.0, seed=seed), path, 9.0)
        files.append(path)
    return files


def _eval(argv, capsys):
    code = main(["eval", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_sim_recording_tables_json_plots_and_tuning(sim_files, tmp_path, capsys):
    test_file, train_file = sim_files
    out = tmp_path / "out"
    code, stdout, stderr = _eval([test_file, "--algorithm", "starlino", "--out", out,
                                  "--tune", "starlino.w_gyro=2,100000", "--tune-on", train_file], capsys)
    assert code == 0, stderr
    data = json.loads((out / "results.json").read_text())
    labels = [a["label"] for a in data["algorithms"]]
    assert labels == ["starlino", "starlino tuned [w_gyro=2]"]  # gyro-only (w huge) drifts: 2 is obviously better
    assert data["tuning"][0]["best"] == ["w_gyro=2"] and data["tuning"][0]["train"] == ["sim2"]
    cands = {c["assignments"][0]: c["mean_rmse_deg"] for c in data["tuning"][0]["candidates"]}
    assert cands["w_gyro=2"] < 1.0 < 5.0 < cands["w_gyro=100000"]

    scores = data["results"]["sim1"]["starlino"]
    # The overall RMSE, recomputed the documented way: calibrate to a file, fuse it, compare with the truth.
    cal = tmp_path / "cal.csv"
    offline.calibrate_file(str(test_file), str(cal), profiles["acc_gyro"], StillLimits(window_s=2.0))
    c = csvio.read_columns(cal, ["t", "ax", "ay", "az", "gx", "gy", "gz"])
    truth = csvio.read_columns(test_file, ["qw", "qx", "qy", "qz"])
    res = attitude.run(filters.create("starlino"), c["t"], np.column_stack([c["gx"], c["gy"], c["gz"]]),
                       np.column_stack([c["ax"], c["ay"], c["az"]]))
    true_up = frames.up_from_quat(np.column_stack([truth[k] for k in ("qw", "qx", "qy", "qz")]))
    err = np.degrees(frames.angle_between(res.up, true_up))
    assert scores["overall"]["rmse_deg"] == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=1e-6)
    assert scores["overall"]["max_deg"] == pytest.approx(err.max(), rel=1e-6)
    assert scores["overall"]["n"] == len(err) == 1800
    assert 0 < scores["motion"]["n"] < 1800  # 4..9 s rolls; 0..4 s rest
    assert scores["motion"]["rmse_deg"] > scores["overall"]["rmse_deg"] * 0.9

    # Started 90° off, the seed's filter at w = 10 and 200 Hz closes the gap by 1/11 per step: ~0.2 s to 2°.
    assert scores["start_offset_deg"] == pytest.approx(90.0, abs=1e-6)
    assert 0.05 < scores["convergence_s"] < 1.0
    assert scores["bias_error_dps"] is None  # the seed's filter estimates no bias
    assert scores["samples_per_s"] > 10_000

    md = (out / "results.md").read_text()
    assert "| starlino tuned [w_gyro=2] |" in md and "Tuned on (train): sim2. Reported on (test): sim1" in md
    assert f"| starlino | {scores['motion']['rmse_deg']:.2f} |" in md
    assert "derived: true angular rate > 5 deg/s" in md
    assert abs(data["recordings"][0]["time_offset"]["samples"]) < 0.05 and "Time offset (the IMU later" in md
    assert scores["motion_offset"]["rmse_deg"] == pytest.approx(scores["motion"]["rmse_deg"], rel=0.02)
    best = min(scores["motion"]["rmse_deg"], data["results"]["sim1"]["starlino tuned [w_gyro=2]"]["motion"]["rmse_deg"])
    assert f"**{best:.2f}**" in stdout and "| algorithm | sim1 |" in stdout
    for name in ("error_sim1.png", "bars_sim1.png"):
        blob = (out / name).read_bytes()
        assert blob.startswith(PNG) and len(blob) > 10_000, name
    assert stderr.count("[1/2] sim1 starlino") == 1 and "[2/2] sim1 starlino tuned" in stderr


def test_raw_recording_with_the_datasheet_zero_rate_has_the_boards_offset_as_true_bias(sim_files):
    rec = loaders.load(sim_files[0], raw_zero_rate_s=0)
    p = BoardParams()
    # The seed's mapping: RateAxz = -wy (XZ channel), RateAyz = +wx (YZ channel); one ADC count is 1.6 deg/s.
    expected = [(p.gyro_zero_rate_v[1] - 1.23) / p.gyro_sensitivity_v_per_dps,
                -(p.gyro_zero_rate_v[0] - 1.23) / p.gyro_sensitivity_v_per_dps, 0.0]
    np.testing.assert_allclose(np.degrees(np.median(rec.bias_true, axis=0)), expected, atol=1.0)
    measured = loaders.load(sim_files[0], raw_zero_rate_s=2.0)
    assert np.all(np.abs(np.degrees(np.median(measured.bias_true, axis=0))) < 0.5)


def test_convergence_is_when_the_deviation_stays_below_the_threshold():
    t = np.arange(6) * 0.5
    assert metrics.convergence_s(t, np.array([90, 10, 1, 3, 1, 1.0])) == 2.0
    assert metrics.convergence_s(t, np.array([1.0] * 6)) == 0.0
    assert metrics.convergence_s(t, np.array([90, 1, 1, 1, 1, 5.0])) is None


@pytest.mark.skipif(not BROAD_02.exists(), reason="../shared/data is not available")
def test_truncated_broad_recording(tmp_path, capsys):
    # 20 s around the start of motion (40.07 s): the first 20 s of the file are all at rest.
    lines = BROAD_02.read_text().splitlines()
    t = np.array([float(line.split(",")[0]) for line in lines[1:]])
    keep = [lines[0]] + [line for line, ti in zip(lines[1:], t) if 30.0 <= ti < 50.0]
    short = tmp_path / "broad02_short.csv"
    short.write_text("\n".join(keep) + "\n")
    out = tmp_path / "out"
    code, stdout, stderr = _eval([short, "--algorithm", "starlino", "--param", "starlino.w_gyro=10", "--out", out],
                                 capsys)
    assert code == 0, stderr
    data = json.loads((out / "results.json").read_text())
    scores = data["results"]["broad02_short"]["starlino [w_gyro=10]"]
    d = csvio.read_columns(short, ["t", "ax", "ay", "az", "gx", "gy", "gz", "qw", "qx", "qy", "qz", "moving"])
    res = attitude.run(filters.create("starlino", ["w_gyro=10"]), d["t"],
                       np.column_stack([d["gx"], d["gy"], d["gz"]]), np.column_stack([d["ax"], d["ay"], d["az"]]))
    q = np.column_stack([d["qw"], d["qx"], d["qy"], d["qz"]])
    scored = (d["moving"] == 1) & np.all(np.isfinite(q), axis=1)
    err = np.degrees(frames.angle_between(res.up[scored], frames.up_from_quat(q[scored])))
    assert scored.sum() > 2000 and scores["motion"]["n"] == scored.sum()
    assert scores["motion"]["rmse_deg"] == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=1e-9)
    assert scores["convergence_s"] is not None and scores["convergence_s"] < 2.0
    assert data["recordings"][0]["moving_source"] == "the file's moving column"
    assert scores["bias_error_dps"] is None and "n/a" in (out / "results.md").read_text()
    assert (out / "error_broad02_short.png").read_bytes().startswith(PNG)
    assert f"**{scores['motion']['rmse_deg']:.2f}**" in stdout


def test_docs_are_regenerated_keeping_the_notes(sim_files, tmp_path, capsys):
    doc = tmp_path / "docs" / "fusion.md"
    code, _, err = _eval([sim_files[0], "--algorithm", "starlino", "--out", tmp_path / "docs" / "eval",
                          "--doc", doc], capsys)
    assert code == 0, err
    text = doc.read_text()
    for name in filters.names():  # every registered algorithm gets a section with its parameters
        assert f"### {name}" in text and f"--param {name}.NAME=VALUE" in text
    assert "| `w_gyro` | 10.0 |" in text and "](eval/results.md)" in text
    text = text.replace("<!-- notes:starlino -->\n", "<!-- notes:starlino -->\nChoose it to follow the seed.\n")
    doc.write_text(text)
    assert _eval([sim_files[0], "--algorithm", "starlino", "--out", tmp_path / "docs" / "eval", "--doc", doc],
                 capsys)[0] == 0
    assert doc.read_text().count("Choose it to follow the seed.") == 1


@pytest.mark.parametrize("argv, needle", [
    (["--algorithm", "nope"], "unknown algorithm nope"),
    (["--param", "w_gyro=3"], "is not ALG.NAME=VALUE"),
    (["--param", "starlino.w_gyro=-1"], "out of range"),
    (["--tune", "starlino.w_gyro=1,2"], "--tune needs --tune-on"),
    (["--tune", "starlino.bogus=1", "--tune-on", "X"], "unknown parameter 'bogus'"),
])
def test_bad_options_are_refused(sim_files, tmp_path, capsys, argv, needle):
    argv = [a.replace("X", str(sim_files[1])) for a in argv]
    code, _, err = _eval([sim_files[0], "--out", tmp_path, *argv], capsys)
    assert code == 2 and needle in err, err


def test_a_file_without_truth_is_refused(tmp_path, capsys):
    f = tmp_path / "cal.csv"
    f.write_text("t,ax,ay,az,gx,gy,gz\n0,0,0,9.8,0,0,0\n0.01,0,0,9.8,0,0,0\n")
    code, _, err = _eval([f, "--out", tmp_path / "o"], capsys)
    assert code == 2 and "no ground truth" in err


def test_a_raw_recording_keeps_the_samples_flags(sim_files):
    # The simulated board has no Z gyro: its samples say so, and a filter that can use that is told.
    rec = loaders.load(sim_files[0])
    assert rec.flags is not None and np.all(rec.flags & GYRO_Z_ABSENT)
    res, f = metrics.run(metrics.Spec("kalman", "kalman"), rec)
    assert f.params.gyro_z_absent is True
    explicit, _ = metrics.run(metrics.Spec("kalman", "kalman", ["gyro_z_absent=true"]), rec)
    np.testing.assert_array_equal(res.up, explicit.up)
    t, gyro, acc, flags, _ = metrics.wrong_start(rec)
    assert len(flags) == rec.samples + 1 and flags[0] == GYRO_Z_ABSENT


def test_the_time_offset_is_found_and_scored_without(sim_files):
    from imubus.evaluate import timing

    rec = loaders.load(sim_files[0])
    assert abs(timing.estimate(rec).samples) < 0.05  # the simulator's truth is exact and on time
    # The reference 7 samples (35 ms) late against the IMU: as if the IMU were 7 samples early.
    late = loaders.Recording(**{**rec.__dict__, "q_true": np.vstack([np.full((7, 4), np.nan), rec.q_true[:-7]])})
    off = timing.estimate(late)
    assert off.samples == pytest.approx(-7.0, abs=0.05) and off.seconds == pytest.approx(-0.035, abs=2.5e-4)
    spec = metrics.Spec("inertial", "inertial")
    on_time, _ = metrics.evaluate(spec, rec, timing.shifted_up(rec, 0.0))
    scores, _ = metrics.evaluate(spec, late, timing.shifted_up(late, off.seconds))
    # Scored as recorded, the 35 ms cost degrees during the rolls; with the offset removed the filter's own error is back.
    assert scores["motion"]["rmse_deg"] > 5 * on_time["motion"]["rmse_deg"]
    assert scores["motion_offset"]["rmse_deg"] == pytest.approx(on_time["motion"]["rmse_deg"], rel=0.05)
    assert on_time["motion_offset"]["rmse_deg"] == pytest.approx(on_time["motion"]["rmse_deg"], rel=1e-9)
