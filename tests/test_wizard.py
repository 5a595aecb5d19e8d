"""The guided calibrations end to end: accel-6pos (and axis-map) from the simulator, over Zenoh and from files."""

import io
import subprocess
import sys
import threading

import numpy as np
import pytest

from conftest import start_service, stop_service, wait_until
from imubus_acquire.board import Board, BoardParams, misalignment_matrix
from imubus_acquire.record import record_csv
from imubus_acquire.sim import Simulator
from imubus_calibrate import wizard
from imubus_calibrate.calibration import Calibration
from imubus_calibrate.profiles import load_profile
from imubus_contract import codec, csvio, keys

OFFSET = (0.03, -0.02, 0.05)
SCALE = (1.02, 0.97, 1.01)
MISALIGN_DEG = 2.0
SEED = 3
ACC_GYRO = load_profile("acc_gyro")
ERROR_ARGS = ["--acc-offset", ",".join(map(str, OFFSET)), "--acc-scale", ",".join(map(str, SCALE)),
              "--acc-misalignment", str(MISALIGN_DEG), "--seed", str(SEED)]
SPEED = ["--speed", "8", "--batch", "20"]  # 1600 samples per wall-clock second: a 50 s script in ~6 s


def _params():
    return BoardParams(acc_offset_g=OFFSET, acc_scale=SCALE, acc_matrix=misalignment_matrix(MISALIGN_DEG, SEED))


def _errors(cal: Calibration):
    """(offset error g (3,), scale error (3,), misalignment error deg) of a calibration against the simulator's."""
    matrix = np.array(cal.accel.matrix)
    response = np.linalg.inv(matrix)
    scale = np.linalg.norm(response, axis=1)
    u, _, vt = np.linalg.svd(response / scale[:, None])
    rotation = u @ vt
    turn = rotation @ np.array(misalignment_matrix(MISALIGN_DEG, SEED)).T
    angle = np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1)))
    return np.array(cal.accel.offset_g) - OFFSET, scale - SCALE, angle


def _check_recovered(cal: Calibration):
    offset_err, scale_err, angle_err = _errors(cal)
    assert np.abs(offset_err).max() < 0.001, offset_err  # asked for: 0.005 g
    assert np.abs(scale_err).max() < 0.002, scale_err  # asked for: 0.005
    assert angle_err < 0.1, angle_err  # asked for: 0.3°
    assert cal.methods == ("accel-6pos",) and cal.board == "acc_gyro"
    assert len(cal.accel.residual_g) == 6 and max(cal.accel.residual_g) < 0.005
    return offset_err, scale_err, angle_err


def _run(argv, capsys):
    code = wizard.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _write_counts(path, t, counts):
    columns = {"t": t}
    columns.update({name: counts[:, k] for k, name in enumerate(ACC_GYRO.channels[:5])})
    csvio.write_columns(path, columns)


# -- from a recording ---------------------------------------------------------------------------------
def test_accel_6pos_from_a_recording_recovers_the_errors(tmp_path, capsys, monkeypatch):
    record_csv(Simulator(seed=SEED, params=_params(), motion="six-faces"), tmp_path / "raw.csv", 50.0)
    monkeypatch.setenv("IMUBUS_CALIBRATION_DIR", str(tmp_path / "cals"))
    code, out, err = _run(["accel-6pos", "--input", str(tmp_path / "raw.csv"), "--device", "bench"], capsys)
    assert code == 0, out + err
    saved = list((tmp_path / "cals").glob("bench-*.toml"))
    assert len(saved) == 1 and "saved calibration" in out and str(saved[0]) in out
    cal = Calibration.load(saved[0])
    assert saved[0].name == f"bench-{cal.id}.toml"
    _check_recovered(cal)
    # Every position and its residual is printed, and the faces came in the script's order.
    lines = [line for line in out.splitlines() if line.strip()[:1].isdigit() and " up " in line]
    assert [line.split()[1] for line in lines] == ["+Z", "-Y", "+Y", "-Z", "+X", "-X"]
    assert all(float(line.split()[-1]) < 0.005 for line in lines)
    # The calibration service's offline converter applies it: every |acc| is 1 g (no linear
    # acceleration in the script), which the datasheet values alone miss by up to 6 %.
    for cal_arg, tolerance in ((["--calibration", str(saved[0])], 0.025), ([], None)):
        out_csv = tmp_path / f"cal{len(cal_arg)}.csv"
        done = subprocess.run([sys.executable, "-m", "imubus_calibrate", "--input", str(tmp_path / "raw.csv"),
                               "--output", str(out_csv), *cal_arg], capture_output=True, text=True, timeout=30)
        assert done.returncode == 0, done.stderr
        data = csvio.read_columns(out_csv, ["ax", "ay", "az"])
        norm_g = np.linalg.norm(np.column_stack([data["ax"], data["ay"], data["az"]]), axis=1) / 9.80665
        if tolerance:
            assert np.abs(np.median(norm_g) - 1) < 0.002 and np.percentile(np.abs(norm_g - 1), 99) < tolerance
        else:
            assert np.percentile(np.abs(norm_g - 1), 99) > 0.04


def _faces_counts(ups, hold_s=5.0, move_s=2.0, bump_at=None, params=BoardParams(), seed=0):
    """Counts of a board held on each `up` in turn, turning between them; bump_at (hold index, s) wobbles once."""
    rate = 200.0
    acc, rates = [], []
    for i, up in enumerate(ups):
        up = np.asarray(up, dtype=float) / np.linalg.norm(up)
        n = int(hold_s * rate)
        a = np.tile(up, (n, 1))
        r = np.zeros((n, 2))
        if bump_at is not None and bump_at[0] == i:
            k0, k1 = int(bump_at[1] * rate), int((bump_at[1] + 0.5) * rate)
            tilt = np.radians(6) * np.sin(np.linspace(0, np.pi, k1 - k0))
            a[k0:k1] = np.column_stack([np.sin(tilt), np.zeros_like(tilt), np.cos(tilt)]) * up[2] \
                + np.column_stack([np.zeros_like(tilt), up[1] * np.ones_like(tilt), np.zeros_like(tilt)])
            r[k0:k1, 0] = np.degrees(np.gradient(tilt) * rate)
        acc.append(a)
        rates.append(r)
        if i + 1 < len(ups):
            nxt = np.asarray(ups[i + 1], dtype=float) / np.linalg.norm(ups[i + 1])
            m = int(move_s * rate)
            s = np.linspace(0, 1, m)[:, None]
            mid = up + nxt
            mid = mid if np.linalg.norm(mid) > 1e-6 else np.roll(up, 1)
            path = np.where(s < 0.5, up * (1 - 2 * s) + mid * 2 * s, mid * (2 - 2 * s) + nxt * (2 * s - 1))
            acc.append(path / np.linalg.norm(path, axis=1, keepdims=True))
            rates.append(np.full((m, 2), 90.0))
    acc, rates = np.concatenate(acc), np.concatenate(rates)
    t = np.arange(len(acc)) / rate
    counts, _ = Board(params, np.random.default_rng(seed)).counts(acc, rates, t)
    return t, counts


FACE_UPS = [(0, 0, 1), (0, -1, 0), (0, 1, 0), (0, 0, -1), (1, 0, 0), (-1, 0, 0)]


def test_moving_during_a_hold_is_detected_and_the_hold_restarts(tmp_path, capsys):
    t, counts = _faces_counts(FACE_UPS, hold_s=7.0, bump_at=(0, 2.0))
    _write_counts(tmp_path / "raw.csv", t, counts)
    code, out, err = _run(["accel-6pos", "--input", str(tmp_path / "raw.csv"), "--output",
                           str(tmp_path / "c.toml")], capsys)
    assert code == 0, out + err
    assert "moved after 2.0 s" in out and "this position starts again" in out
    cal = Calibration.load(tmp_path / "c.toml")
    assert np.abs(np.array(cal.accel.offset_g)).max() < 0.003  # the bump is not in the average


def test_a_face_held_again_is_refused(tmp_path, capsys):
    t, counts = _faces_counts(FACE_UPS[:3] + [FACE_UPS[0]])
    _write_counts(tmp_path / "raw.csv", t, counts)
    code, out, err = _run(["accel-6pos", "--input", str(tmp_path / "raw.csv"), "--output",
                           str(tmp_path / "c.toml")], capsys)
    assert code == 1
    assert "face +Z up (face Z- down) was held again after other faces (it is position 1)" in err
    assert not (tmp_path / "c.toml").exists()


def test_an_inconsistent_face_set_is_refused_with_the_residuals(tmp_path, capsys):
    tilted = (np.sin(np.radians(8)), 0, -np.cos(np.radians(8)))  # -Z up, held 8° off flat
    t, counts = _faces_counts(FACE_UPS[:3] + [tilted] + FACE_UPS[4:])
    _write_counts(tmp_path / "raw.csv", t, counts)
    code, out, err = _run(["accel-6pos", "--input", str(tmp_path / "raw.csv"), "--output",
                           str(tmp_path / "c.toml")], capsys)
    assert code == 1
    assert "the fit is refused: residual" in err and "not consistent" in err
    assert "residual (g)" in out  # the table is shown before the refusal
    assert not (tmp_path / "c.toml").exists()


def test_a_moving_device_never_gives_the_six_faces(tmp_path, capsys):
    record_csv(Simulator(seed=1), tmp_path / "raw.csv", 60.0)  # the default tour: rotations and shaking
    code, out, err = _run(["accel-6pos", "--input", str(tmp_path / "raw.csv"), "--output",
                           str(tmp_path / "c.toml")], capsys)
    assert code == 1
    assert "ended with face(s) still missing: -Y up (face Y+ down)" in err
    assert not (tmp_path / "c.toml").exists()


def test_bad_input_and_profile_are_usage_errors(tmp_path, capsys):
    (tmp_path / "bad.csv").write_text("t,AdcRx\n0,1\n")
    code, _, err = _run(["accel-6pos", "--input", str(tmp_path / "bad.csv")], capsys)
    assert code == 2 and "missing column(s) AdcRy" in err
    with pytest.raises(SystemExit) as e:
        wizard.main(["axis-map", "--profile", "no_such_board"])
    assert e.value.code == 2 and "unknown profile" in capsys.readouterr().err
    assert wizard.main(["calibrate-everything"]) == 2


def test_progress_is_updated_in_place_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    for out in (tty, pipe):
        term = wizard.Terminal(out)
        term.progress("+Z up: 1.0/3 s")
        term.progress("+Z up: 1.0/3 s")
        term.progress("+Z up: 2/3 s")
        term.say("collected")
    assert tty.getvalue() == "\r+Z up: 1.0/3 s\r+Z up: 1.0/3 s\r+Z up: 2/3 s  \ncollected\n"
    assert pipe.getvalue() == "+Z up: 1.0/3 s\n+Z up: 2/3 s\ncollected\n"


def test_help_explains_every_option(capsys):
    for name in wizard.WIZARDS:
        with pytest.raises(SystemExit):
            wizard.main([name, "--help"])
        out = capsys.readouterr().out
        assert f"imubus-calibrate {name}" in out
        for flag in ("--profile", "--output", "--input", "--non-interactive", "--hold", "--timeout",
                     "--zenoh-connect", "--device"):
            assert flag in out


# -- over Zenoh ---------------------------------------------------------------------------------------
def _wizard_proc(args, stdin=None):
    return subprocess.Popen([sys.executable, "-m", "imubus_calibrate", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=stdin, text=True)


def _finish(proc, timeout=40):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"wizard did not finish:\n{out[-3000:]}\n{err[-3000:]}")
    return proc.returncode, out, err


def test_accel_6pos_over_zenoh_and_the_service_applies_the_result(rendezvous, tmp_path):
    device = "wiz6"
    out_file = tmp_path / "six.toml"
    wiz = _wizard_proc(["accel-6pos", "--non-interactive", "--output", str(out_file), "--timeout", "40",
                        *rendezvous.service_args(device)])
    acq = start_service("imubus_acquire", ["--source", "sim", "--motion", "six-faces", *ERROR_ARGS, *SPEED,
                                           *rendezvous.service_args(device)])
    try:
        code, out, err = _finish(wiz)
        assert code == 0, out + err
        assert out.count("collected position") == 6 and str(out_file) in out
        cal = Calibration.load(out_file)
        offset_err, scale_err, angle_err = _check_recovered(cal)
        print(f"bus: offset error {offset_err} g, scale error {scale_err}, misalignment error {angle_err:.4f}°")

        # The calibration service loads it: its samples carry the file's id and read 1 g.
        got = []
        lock = threading.Lock()

        def on_sample(sample):
            _, batch = codec.decode(sample.payload.to_bytes())
            with lock:
                got.append(batch)

        sub = rendezvous.session.declare_subscriber(keys.calibrated(device), on_sample)
        svc = start_service("imubus_calibrate", ["--calibration", str(out_file), "--skip-zero-rate",
                                                 "--bias-tracking", "off", "--save-dir", str(tmp_path / "saved"),
                                                 *rendezvous.service_args(device)])
        try:
            wait_until(lambda: sum(len(b) for b in got) >= 2000, timeout=20, what="calibrated samples")
        finally:
            code_svc, _, svc_err = stop_service(svc)
            sub.undeclare()
        assert code_svc == 0, svc_err
        with lock:
            batch = np.concatenate(got)
        assert set(batch["calibration_id"].tolist()) == {cal.bus_id}
        norm_g = np.linalg.norm(batch["acc"], axis=1) / 9.80665
        assert np.abs(np.median(norm_g) - 1) < 0.003
    finally:
        stop_service(acq)


def test_accel_6pos_interactive_waits_for_enter_then_stillness(rendezvous, tmp_path):
    device = "wizi"
    out_file = tmp_path / "six.toml"
    wiz = _wizard_proc(["accel-6pos", "--output", str(out_file), "--timeout", "40",
                        *rendezvous.service_args(device)], stdin=subprocess.PIPE)
    acq = start_service("imubus_acquire", ["--source", "sim", "--motion", "six-faces", *ERROR_ARGS, *SPEED,
                                           *rendezvous.service_args(device)])
    try:
        wiz.stdin.write("\n" * 6)  # Enter at every prompt; each one then waits for the next still face
        wiz.stdin.flush()
        code, out, err = _finish(wiz)
        assert code == 0, out + err
        for k, face in enumerate(["+Z axis pointing up (face Z- down)", "-Y axis pointing up (face Y+ down)",
                                  "+Y", "-Z", "+X", "-X"], start=1):
            assert f"[{k}/6] Place the device with its {face}" in out
        assert "then press Enter" in out
        _check_recovered(Calibration.load(out_file))
    finally:
        stop_service(acq)


def test_axis_map_over_zenoh_finds_a_swapped_board(rendezvous, tmp_path):
    device = "wizam"
    out_file = tmp_path / "map.toml"
    wiz = _wizard_proc(["axis-map", "--non-interactive", "--output", str(out_file), "--timeout", "30",
                        *rendezvous.service_args(device)])
    acq = start_service("imubus_acquire", ["--source", "sim", "--motion", "axis-map", "--gyro-swap", *SPEED,
                                           *rendezvous.service_args(device)])
    try:
        code, out, err = _finish(wiz)
        assert code == 0, out + err
        cal = Calibration.load(out_file)
        assert cal.axis_map.slots == (4, 3) and cal.axis_map.invert == (1, 1)
    finally:
        stop_service(acq)


def test_timeout_names_what_is_missing(rendezvous):
    wiz = _wizard_proc(["accel-6pos", "--non-interactive", "--timeout", "1", *rendezvous.service_args("nobody")])
    code, out, err = _finish(wiz, timeout=20)
    assert code == 1
    assert "timed out after 1 s with face(s) still missing: +Z up (face Z- down)" in err
    assert "no raw samples arrived on imu/nobody/raw" in err
