"""The simulator's optional sensor errors and calibration motion scripts."""

import numpy as np
import pytest

from imubus_acquire import service
from imubus_acquire.board import Board, BoardParams, misalignment_matrix, readings
from imubus_acquire.motion import SCRIPTS, Motion
from imubus_acquire.sim import Simulator
from imubus_contract import frames

LSB_G = 3.3 / 1023 / 0.4785  # one accelerometer count, g
LSB_DPS = 3.3 / 1023 / 0.002  # one gyro count, deg/s


def _acc_from_counts(counts, p=BoardParams()):
    return (counts[:, :3] * p.vref_v / p.adc_max - p.acc_zero_g_v) / p.acc_sensitivity_v_per_g


def _gyro_from_counts(counts, p=BoardParams()):
    return (counts[:, 3:5] * p.vref_v / p.adc_max - np.array(p.gyro_zero_rate_v)) / p.gyro_sensitivity_v_per_dps


def test_defaults_add_no_error():
    p = BoardParams()
    assert p.acc_offset_g == (0, 0, 0) and p.acc_scale == (1, 1, 1) and p.gyro_drift_dps_per_min == 0
    assert np.array_equal(p.acc_matrix, np.eye(3)) and not p.gyro_swap and p.gyro_channel_invert == (1, 1)
    a, _ = Simulator(seed=3).next_batch(500, 0)
    b, _ = Simulator(seed=3, motion="default").next_batch(500, 0)
    assert np.array_equal(a["counts"], b["counts"])


def test_accelerometer_reads_scale_times_misaligned_truth_plus_offset():
    m = np.array(misalignment_matrix(2.0, seed=1))
    assert np.allclose(m @ m.T, np.eye(3)) and np.linalg.det(m) == pytest.approx(1)
    assert np.degrees(np.arccos((np.trace(m) - 1) / 2)) == pytest.approx(2.0)
    offset, scale = (0.03, -0.02, 0.05), (1.02, 0.97, 1.01)
    board = Board(BoardParams(acc_offset_g=offset, acc_scale=scale, acc_matrix=tuple(map(tuple, m))))
    true = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0], [0.3, -0.5, 0.8]], dtype=float)
    counts, _ = board.counts(true, np.zeros((4, 2)))
    expected = true @ m.T * scale + offset
    assert np.abs(_acc_from_counts(counts) - expected).max() <= LSB_G / 2 + 1e-9
    # Without the errors the same truth reads differently, by far more than a count.
    plain, _ = Board().counts(true, np.zeros((4, 2)))
    assert np.abs(_acc_from_counts(plain) - expected).max() > 5 * LSB_G


def test_gyro_zero_drifts_linearly_with_sensor_time():
    p = BoardParams(gyro_drift_dps_per_min=6.0)
    t = np.array([0.0, 60.0, 300.0])
    counts, _ = Board(p).counts(np.tile([0, 0, 1.0], (3, 1)), np.zeros((3, 2)), t)
    drift = _gyro_from_counts(counts)
    assert np.allclose(drift, np.array([[0, 0], [6, 6], [30, 30]]), atol=LSB_DPS)
    # Through the simulator: a level rest reads the drift after 10 minutes.
    sim = Simulator(seed=0, params=p, noise=False)
    sim.seq = int(600 * sim.rate_hz)
    raw, _ = sim.next_batch(100, 0)
    assert np.allclose(_gyro_from_counts(raw["counts"]).mean(axis=0), 60.0, atol=LSB_DPS)


def test_gyro_channels_can_be_swapped_and_inverted():
    rates = np.array([[100.0, -40.0]])
    acc = [[0, 0, 1.0]]
    plain = _gyro_from_counts(Board().counts(acc, rates)[0])
    swapped = _gyro_from_counts(Board(BoardParams(gyro_swap=True)).counts(acc, rates)[0])
    inverted = _gyro_from_counts(Board(BoardParams(gyro_channel_invert=(1, -1))).counts(acc, rates)[0])
    zero = np.array(BoardParams().gyro_zero_rate_v) / 0.002
    assert np.allclose(plain, [[100, -40]], atol=LSB_DPS)
    # Swapped: input 3 carries the YZ channel (with its own zero), input 4 the XZ one.
    assert np.allclose(swapped + zero, [[-40 + zero[1], 100 + zero[0]]], atol=LSB_DPS)
    assert np.allclose(inverted, [[100, 40]], atol=LSB_DPS)


def _up_at(motion, t):
    return frames.up_from_quat(motion.at(np.array([t])).q)[0]


def test_six_faces_script_holds_each_face_for_five_seconds():
    motion = Motion(seed=7, script="six-faces")
    faces = {2.5: (0, 0, 1), 10: (0, -1, 0), 17.5: (0, 1, 0), 25: (0, 0, -1), 35: (1, 0, 0), 42.5: (-1, 0, 0)}
    for middle, up in faces.items():
        t = np.linspace(middle - 2.5, middle + 2.5, 101)
        state = motion.at(t)
        assert np.allclose(frames.up_from_quat(state.q), up, atol=1e-9), middle
        assert np.abs(state.omega).max() < 1e-9 and np.abs(state.acc).max() == 0
    assert motion.period_s == 50
    # The seed does not move the faces.
    assert np.allclose(_up_at(Motion(seed=1, script="six-faces"), 35), _up_at(Motion(seed=2, script="six-faces"), 35))


def test_axis_map_script_turns_about_y_then_x():
    motion = Motion(script="axis-map")
    t = np.arange(0, 25, 0.005)
    s = motion.at(t)
    pitch_phase, roll_phase = (t > 4) & (t < 10.5), (t > 14.5) & (t < 21)
    rest = ~(pitch_phase | roll_phase)
    assert np.abs(s.omega[rest]).max() < 1e-9
    assert np.abs(s.omega[pitch_phase][:, 1]).max() > np.radians(90)
    assert np.abs(s.omega[pitch_phase][:, [0, 2]]).max() < 1e-9
    assert np.abs(s.omega[roll_phase][:, 0]).max() > np.radians(90)
    assert np.abs(s.omega[roll_phase][:, 1:]).max() < 1e-9
    roll, pitch = frames.roll_pitch_from_up(frames.up_from_quat(s.q))
    assert np.degrees(np.abs(pitch).max()) == pytest.approx(40, abs=0.01)
    assert np.degrees(np.abs(roll).max()) == pytest.approx(40, abs=0.01)


@pytest.mark.parametrize("script", SCRIPTS)
def test_rates_match_the_quaternion_derivative(script):
    motion = Motion(seed=5, script=script)
    t = np.arange(0, motion.period_s, 0.01)
    dt = 1e-6
    q0, q1 = motion.at(t).q, motion.at(t + dt).q
    # Body rate from q⁻¹·dq/dt = ½·(0, ω).
    w, v = q0[:, :1], -q0[:, 1:]
    dq = (q1 - q0) / dt
    body = 2 * (w * dq[:, 1:] + dq[:, :1] * v + np.cross(v, dq[:, 1:]))
    assert np.abs(body - motion.at(t).omega).max() < 1e-4


def test_unknown_script_is_refused():
    with pytest.raises(ValueError, match="unknown motion script"):
        Motion(script="cartwheels")


def test_cli_options_reach_the_board():
    args = service.build_parser().parse_args(
        ["--motion", "six-faces", "--acc-offset=-0.02,0.01,0.05", "--acc-scale", "1.02,0.97,1.01",
         "--acc-misalignment", "2", "--gyro-drift", "1.5", "--gyro-swap", "--gyro-invert=-1,1", "--seed", "4"])
    sim = service.make_simulator(args)
    p = sim.board.params
    assert sim.motion.script == "six-faces"
    assert p.acc_offset_g == (-0.02, 0.01, 0.05) and p.acc_scale == (1.02, 0.97, 1.01)
    assert p.acc_matrix == misalignment_matrix(2.0, 4)
    assert p.gyro_drift_dps_per_min == 1.5 and p.gyro_swap and p.gyro_channel_invert == (-1, 1)
    default = service.make_simulator(service.build_parser().parse_args([])).board.params
    assert default == BoardParams()


@pytest.mark.parametrize("argv", [["--acc-offset", "1,2"], ["--acc-scale", "1,1,3"], ["--acc-misalignment", "90"],
                                  ["--gyro-invert", "1,2"], ["--gyro-drift", "nan"], ["--motion", "spin"],
                                  ["--speed", "0"]])
def test_bad_error_options_are_refused(argv, capsys):
    with pytest.raises(SystemExit) as e:
        service.build_parser().parse_args(argv)
    assert e.value.code == 2
    assert "error" in capsys.readouterr().err


def test_readings_with_errors_flow_through_the_simulator():
    params = BoardParams(acc_offset_g=(0.1, 0, 0), acc_noise_g=0.0)
    raw, truth = Simulator(seed=0, params=params, motion="six-faces", noise=False).next_batch(400, 0)
    acc_true, _ = readings(truth["q"], np.zeros((400, 3)), np.zeros((400, 3)))
    assert np.abs(_acc_from_counts(raw["counts"]) - (acc_true + [0.1, 0, 0])).max() <= LSB_G / 2 + 1e-9
