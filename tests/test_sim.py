"""The simulated board and motion: the seed's formulas inverted, exact rates, the script's content."""

import threading

import numpy as np
import pytest

from imubus_acquire.board import Board, BoardParams, readings, rotate_to_sensor
from imubus_acquire.motion import G0, PERIOD_S, Motion
from imubus_acquire.pacing import Schedule
from imubus_acquire.sim import Simulator
from imubus_contract import codec, frames, messages

VREF, FULL = 3.3, 1023


def seed_formula_2(adc):
    """The seed's accelerometer formula, g."""
    return (np.asarray(adc) * VREF / FULL - 1.65) / 0.4785


def seed_formula_3(adc, vzero, invert=1):
    """The seed's gyro formula, deg/s."""
    return invert * (np.asarray(adc) * VREF / FULL - np.asarray(vzero)) / 0.002


def quat_mul(a, b):
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    return np.concatenate([aw * bw - np.sum(av * bv, axis=-1, keepdims=True),
                           aw * bv + bw * av + np.cross(av, bv)], axis=-1)


def conj(q):
    return q * np.array([1, -1, -1, -1])


def test_board_inverts_the_seeds_formulas_within_quantisation():
    rng = np.random.default_rng(1)
    acc = rng.uniform(-1.9, 1.9, (2000, 3))
    rates = rng.uniform(-480, 480, (2000, 2))
    params = BoardParams()
    counts, flags = Board(params).counts(acc, rates)
    assert counts.dtype == np.int32 and counts.shape == (2000, 6)
    assert np.all(counts[:, 5] == 0)
    assert np.all(flags == messages.GYRO_Z_ABSENT)
    half_count_v = 0.5 * VREF / FULL
    np.testing.assert_allclose(seed_formula_2(counts[:, :3]), acc, atol=half_count_v / 0.4785 + 1e-12)
    np.testing.assert_allclose(seed_formula_3(counts[:, 3:5], params.gyro_zero_rate_v), rates,
                               atol=half_count_v / 0.002 + 1e-9)


def test_seed_worked_examples_round_trip():
    board = Board(BoardParams(gyro_zero_rate_v=(1.23, 1.23)))
    acc_adc, gyro_adc = np.array([586, 630, 561]), np.array([571, 323])
    acc = seed_formula_2(acc_adc)
    rates = seed_formula_3(gyro_adc, 1.23)
    np.testing.assert_allclose(acc, [0.50, 0.79, 0.33], atol=0.012)
    np.testing.assert_allclose(rates, [306, -94], atol=0.5)
    counts, _ = board.counts(acc[None], rates[None])
    assert counts[0, :5].tolist() == [586, 630, 561, 571, 323]


def test_true_zero_rate_is_several_counts_off_the_datasheet():
    counts, _ = Board().counts([[0, 0, 1]], [[0, 0]])
    assert counts[0, :3].tolist() == [512, 512, 660]
    datasheet = seed_formula_3(counts[0, 3:5], 1.23)
    assert abs(counts[0, 3] - 1.23 * FULL / VREF) > 3 and abs(counts[0, 4] - 1.23 * FULL / VREF) > 3
    assert datasheet[0] > 5 and datasheet[1] < -5  # a datasheet calibration reads a false rate at rest


def test_readings_follow_the_seeds_mapping():
    q = frames.quat_from_roll_pitch(np.radians(30.0), np.radians(-20.0))
    omega = np.array([0.3, -0.5, 0.7])
    acc_g, rates = readings(q, omega, np.zeros(3))
    np.testing.assert_allclose(acc_g, frames.up_from_quat(q), atol=1e-12)
    np.testing.assert_allclose(rates, np.degrees([0.5, 0.3]))  # RateAxz = -wy, RateAyz = +wx
    # Specific force: accelerating up reads more than 1 g on the up axis.
    acc_g, _ = readings(np.array([1.0, 0, 0, 0]), np.zeros(3), np.array([1.0, 0, G0]))
    np.testing.assert_allclose(acc_g, [1 / G0, 0, 2], atol=1e-12)
    # rotate_to_sensor is R(q)ᵀ, i.e. q* ⊗ (0, v) ⊗ q.
    np.testing.assert_allclose(rotate_to_sensor(q, np.array([0, 0, 1.0])), frames.up_from_quat(q), atol=1e-12)
    rng = np.random.default_rng(3)
    qs = rng.normal(size=(50, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    v = rng.normal(size=(50, 3))
    sandwich = quat_mul(quat_mul(conj(qs), np.concatenate([np.zeros((50, 1)), v], axis=1)), qs)
    np.testing.assert_allclose(rotate_to_sensor(qs, v), sandwich[:, 1:], atol=1e-12)


def test_saturation_clips_counts():
    params = BoardParams()
    counts, flags = Board(params).counts([[3.0, -5.0, 0.0]], [[900.0, -900.0]])
    top = round((2 * 0.4785 + 1.65) * FULL / VREF)
    bottom = round((-2 * 0.4785 + 1.65) * FULL / VREF)
    assert counts[0, :2].tolist() == [top, bottom]
    assert counts[0, 3:5].tolist() == [round((500 * 0.002 + 1.245) * FULL / VREF),
                                       round((-500 * 0.002 + 1.218) * FULL / VREF)]
    # A zero rate near the rail drives the ADC to its end stop, which is flagged.
    counts, flags = Board(BoardParams(gyro_zero_rate_v=(3.0, 0.1))).counts([[0, 0, 1]] * 2, [[600, 0], [0, -600]])
    assert counts[0, 3] == 1023 and counts[1, 4] == 0
    assert np.all(flags & messages.GYRO_SATURATED) and not np.any(flags & messages.ACC_SATURATED)


def test_angular_velocity_matches_the_quaternion_derivative():
    motion = Motion(seed=5)
    t = np.arange(0, PERIOD_S, 0.01)
    h = 1e-6
    s = motion.at(t)
    dq = (motion.at(t + h).q - motion.at(t - h).q) / (2 * h)
    omega_fd = 2 * quat_mul(conj(s.q), dq)  # q̇ = ½ q ⊗ (0, ω)
    np.testing.assert_allclose(omega_fd[:, 0], 0, atol=1e-6)
    np.testing.assert_allclose(omega_fd[:, 1:], s.omega, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(s.q, axis=1), 1, atol=1e-12)


def _rotation(q):
    """Rotation angle (deg) and unit axis of quaternions (n, 4)."""
    v = q[:, 1:]
    norm = np.linalg.norm(v, axis=1)
    return np.degrees(2 * np.arctan2(norm, np.abs(q[:, 0]))), v / np.maximum(norm, 1e-300)[:, None]


@pytest.mark.parametrize("seed", [None, 0, 1, 7])
def test_script_content(seed):
    motion = Motion(seed)
    t = np.arange(0, PERIOD_S, 0.005)
    s = motion.at(t)
    still = (np.linalg.norm(s.omega, axis=1) == 0) & (np.linalg.norm(s.acc, axis=1) == 0)
    assert still[t < 3.9].all()  # the zero-rate window at the start
    angle, axis = _rotation(s.q)
    about_x = np.abs(axis[:, 0]) > 1 - 1e-12
    about_y = np.abs(axis[:, 1]) > 1 - 1e-12
    assert angle[about_x].max() > 100 and angle[about_y].max() > 100
    # Both signs of each rotation, and a combined X+Y rotation.
    roll, pitch = frames.roll_pitch_from_up(frames.up_from_quat(s.q))
    assert np.degrees(roll).min() < -100 and np.degrees(roll).max() > 100
    combined = (np.abs(axis[:, 0]) > 0.5) & (np.abs(axis[:, 1]) > 0.5)
    assert angle[combined].max() > 90
    # No rate about z, so the board's 2-axis gyro sees the whole rotation.
    assert np.all(s.omega[:, 2] == 0)
    # Rests other than the level ones: still while tilted past 90°.
    up = frames.up_from_quat(s.q)
    tilted_rest = still & (up[:, 2] < -0.3)
    assert tilted_rest.sum() * 0.005 >= 4.0
    # Linear acceleration episodes: |specific force| away from 1 g by more than 0.3 g.
    acc_g, rates = readings(s.q, s.omega, s.acc)
    assert np.abs(np.linalg.norm(acc_g, axis=1) - 1).max() > 0.3
    assert np.abs(acc_g).max() < 2 and np.abs(rates).max() < 300  # within the sensors' full scale
    # Slow rotations except the one flick.
    slow = (t < 58) | (t > 59)
    assert np.degrees(np.abs(s.omega[slow, :2])).max() < 90


def test_motion_repeats_and_is_seeded():
    t = np.linspace(0, PERIOD_S, 997)
    a, b = Motion(3).at(t), Motion(3).at(t + 2 * PERIOD_S)
    np.testing.assert_allclose(a.q, b.q, atol=1e-9)
    np.testing.assert_allclose(a.omega, b.omega, atol=1e-9)
    np.testing.assert_allclose(a.acc, b.acc, atol=1e-9)
    assert not np.allclose(Motion(3).at(t).q, Motion(4).at(t).q)


def test_simulator_records():
    sim = Simulator(rate_hz=300.0, seed=2)
    raw, truth = sim.next_batch(5, 123)
    raw2, truth2 = sim.next_batch(3, np.arange(3))
    assert raw.dtype == messages.RAW and truth.dtype == messages.TRUTH
    assert raw["seq"].tolist() == truth["seq"].tolist() == [0, 1, 2, 3, 4]
    assert raw2["seq"].tolist() == [5, 6, 7]
    assert raw["t_sensor_ns"].tolist() == [round(n * 1e9 / 300) for n in range(5)]
    assert raw2["t_sensor_ns"].tolist() == [round(n * 1e9 / 300) for n in range(5, 8)]
    assert np.all(raw["t_host_ns"] == 123) and raw2["t_host_ns"].tolist() == [0, 1, 2]
    assert np.all(raw["flags"] == messages.GYRO_Z_ABSENT) and np.all(raw["counts"][:, 5] == 0)
    np.testing.assert_allclose(truth["up"], frames.up_from_quat(truth["q"]))
    np.testing.assert_allclose(truth["q"][0], [1, 0, 0, 0], atol=1e-12)


def test_simulator_is_deterministic_and_independent_of_batching():
    one = Simulator(seed=9)
    whole, whole_truth = one.next_batch(400, 0)
    other = Simulator(seed=9)
    parts = [other.next_batch(n, 0) for n in (1, 99, 300)]
    assert np.array_equal(whole, np.concatenate([p[0] for p in parts]))
    assert np.array_equal(whole_truth, np.concatenate([p[1] for p in parts]))
    assert not np.array_equal(whole["counts"], Simulator(seed=10).next_batch(400, 0)[0]["counts"])


def test_samples_computed_ahead_in_a_thread_are_the_same():
    stop = threading.Event()
    ahead = Simulator(rate_hz=100.0, seed=9)  # blocks of 400 samples computed ahead
    thread = ahead.compute_ahead(stop)
    try:
        got = [ahead.next_batch(n, 0)[0] for n in (1, 700, 1, 1500, 3)]  # within, across and beyond blocks
    finally:
        stop.set()
        thread.join(5)
    assert not thread.is_alive()
    expected, _ = Simulator(rate_hz=100.0, seed=9).next_batch(2205, 0)
    assert np.array_equal(np.concatenate(got), expected)


def test_payloads_are_the_batches_encoded_with_their_host_time():
    # What the service publishes: cut from the samples' bytes, within and across blocks, as encode() makes them.
    arrays, payloads = Simulator(rate_hz=100.0, seed=4), Simulator(rate_hz=100.0, seed=4)
    for i, n in enumerate([1] * 60 + [7, 1, 100, 1, 3]):  # blocks of 50 samples: within, across and beyond them
        raw, truth = arrays.next_batch(n, 1_000 + i)
        got = payloads.next_payloads(n, 1_000 + i)
        assert got == (codec.encode(messages.Kind.RAW, raw), codec.encode(messages.Kind.TRUTH, truth)), i
    with pytest.raises(ValueError, match="whole RAW records"):
        codec.stamped(messages.Kind.RAW, b"\0" * 45, 0)


def test_simulator_noise_matches_the_parameters():
    sim = Simulator(seed=4, params=BoardParams(acc_noise_g=0.02, gyro_noise_dps=1.0))
    raw, _ = sim.next_batch(600, 0)  # 3 s of the starting rest
    acc = seed_formula_2(raw["counts"][:, :3])
    gyro = seed_formula_3(raw["counts"][:, 3:5], sim.board.params.gyro_zero_rate_v)
    np.testing.assert_allclose(acc.mean(axis=0), [0, 0, 1], atol=0.005)
    np.testing.assert_allclose(acc.std(axis=0), 0.02, rtol=0.2)
    np.testing.assert_allclose(gyro.std(axis=0), 1.0, rtol=0.2)
    clean, _ = Simulator(seed=4, noise=False).next_batch(600, 0)
    assert np.all(clean["counts"] == clean["counts"][0])


def test_schedule_is_absolute_and_counts_falling_behind():
    schedule = Schedule(0.005, start=100.0)
    assert schedule.due == pytest.approx(100.005)
    # On time (with small jitter) for 10 ticks: no drift accumulates from the jitter.
    for k in range(10):
        assert not schedule.tick(schedule.due + 0.002)
    assert schedule.due == pytest.approx(100.0 + 11 * 0.005)
    # A 50 ms stall: one episode, however many late ticks it takes to catch up.
    now = schedule.due + 0.050
    started = [schedule.tick(now + 0.0001 * k) for k in range(8)]
    assert started == [True] + [False] * 7
    assert schedule.behind_episodes == 1 and schedule.max_late_s == pytest.approx(0.050)
    while schedule.due < now:
        schedule.tick(now)
    assert schedule.due == pytest.approx(100.0 + (schedule.ticks + 1) * 0.005)
    assert not schedule.tick(schedule.due)
    assert schedule.tick(schedule.due + 0.1) and schedule.behind_episodes == 2
    with pytest.raises(ValueError):
        Schedule(0.0, start=0.0)
