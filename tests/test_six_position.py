"""Six-position fit, face collection and stillness segmentation on synthetic data."""

import re

import numpy as np
import pytest

from imubus_calibrate import six_position as sp
from imubus_calibrate.stillness import StillLimits, WindowSplitter, assess, segment, still_runs, turn_deg


def _rotation(axis, deg):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _positions(response, offset, tilt=None):
    """Noise-free positions of a sensor reading response @ true + offset; tilt (face index, deg) spoils one."""
    out = []
    for i, face in enumerate(sp.FACES):
        true = face.up
        if tilt is not None and tilt[0] == i:
            true = _rotation([1, 1, 0] if face.axis == 2 else [0, 0, 1], tilt[1]) @ true
        reading = response @ true + offset
        out.append(sp.Position(face, reading, np.zeros(3), 600, 5.0 * i, 5.0 * i + 3))
    return out


OFFSET = np.array([0.03, -0.02, 0.05])
SCALE = np.array([1.02, 0.97, 1.01])
MISALIGN = _rotation([0.3, -0.5, 0.8], 2.0)


def test_fit_recovers_offset_scale_and_misalignment_exactly():
    response = np.diag(SCALE) @ MISALIGN
    fit = sp.fit(_positions(response, OFFSET))
    assert np.allclose(fit.offset_g, OFFSET, atol=1e-12)
    assert np.allclose(fit.response, response, atol=1e-12)
    assert np.allclose(fit.scale, SCALE, atol=1e-12)
    assert np.allclose(fit.rotation, MISALIGN, atol=1e-9)
    assert fit.rotation_deg == pytest.approx(2.0, abs=1e-9)
    assert np.all(fit.misalignment_deg < 2.0 + 1e-9) and fit.misalignment_deg.max() > 1.0
    assert fit.residual_g.max() < 1e-12
    assert fit.condition < 2.0
    assert fit.problems() == []
    # The correction undoes the sensor: matrix @ (reading - offset) is the truth.
    for p in fit.positions:
        assert np.allclose(fit.matrix @ (p.mean_g - fit.offset_g), p.face.up, atol=1e-12)


def test_fit_does_not_depend_on_the_order_of_positions():
    positions = _positions(np.diag(SCALE) @ MISALIGN, OFFSET)
    a, b = sp.fit(positions), sp.fit(positions[::-1])
    assert np.allclose(a.a, b.a) and np.allclose(a.residual_g, b.residual_g[::-1])


def test_a_face_held_tilted_leaves_a_residual_and_is_refused():
    fit = sp.fit(_positions(np.eye(3), np.zeros(3), tilt=(3, 8.0)))
    assert fit.residual_g.max() > 0.03
    problems = fit.problems()
    assert any("residual" in p and "not consistent" in p for p in problems), problems


def test_a_scale_far_from_one_is_refused():
    fit = sp.fit(_positions(np.diag([1.3, 1.0, 1.0]), np.zeros(3)))
    assert fit.residual_g.max() < 1e-12
    assert any("scale of x 1.300" in p for p in fit.problems())


def test_a_large_misalignment_is_refused():
    fit = sp.fit(_positions(_rotation([0, 0, 1], 12.0), np.zeros(3)))
    assert fit.residual_g.max() < 1e-12
    assert fit.rotation_deg == pytest.approx(12.0)
    assert any("misalignment of x 12.00°" in p for p in fit.problems())


def test_positions_that_do_not_span_the_axes_are_ill_conditioned():
    # Every reading almost the same: the design matrix is nearly singular.
    positions = [sp.Position(f, np.array([0.0, 0.0, 1.0]) + 1e-4 * f.up, np.zeros(3), 600, 0, 1)
                 for f in sp.FACES]
    problems = sp.fit(positions).problems()
    assert any("ill-conditioned" in p for p in problems), problems


def test_repeated_or_missing_faces_cannot_be_fitted():
    positions = _positions(np.eye(3), np.zeros(3))
    with pytest.raises(sp.FitError, match=r"face \+Z up \(face Z- down\) is repeated \(positions 1 and 6\)"):
        sp.fit(positions[:5] + [positions[0]])
    with pytest.raises(sp.FitError, match=r"missing: -X up"):
        sp.fit(positions[:5])


def test_faces_are_named_for_the_user():
    assert str(sp.Face(2, 1)) == "+Z up (face Z- down)"
    assert sp.Face(0, -1).instruction == "Place the device with its -X axis pointing up (face X+ down)"
    assert len(set(sp.FACES)) == 6
    face, off = sp.face_of([0.1, 0.0, -0.995], 20.0)
    assert face == sp.Face(2, -1) and off == pytest.approx(np.degrees(np.arctan2(0.1, 0.995)))
    assert sp.face_of([0.5, 0.0, 0.866], 20.0)[0] is None  # 30° off


# -- stillness ----------------------------------------------------------------------------------------
RATE = 200.0


def _stream(up_segments, rng, acc_noise=0.005, gyro_noise=0.2):
    """Samples through consecutive segments (seconds, up (3,), gyro rate deg/s (2,)), with noise."""
    t, acc, gyro = [], [], []
    t0 = 0.0
    for seconds, up, rate in up_segments:
        n = int(round(seconds * RATE))
        t.append(t0 + np.arange(n) / RATE)
        up = np.broadcast_to(np.asarray(up, dtype=float), (n, 3)) if np.ndim(up) == 1 else np.asarray(up)
        acc.append(up + rng.normal(0, acc_noise, (n, 3)))
        gyro.append(np.broadcast_to(rate, (n, 2)) + rng.normal(0, gyro_noise, (n, 2)))
        t0 += n / RATE
    return np.concatenate(t), np.concatenate(acc), np.concatenate(gyro)


def _swing(seconds, amplitude_deg=30.0, hz=1.0):
    """A roll swing: up vectors and the RateAyz it gives."""
    n = int(round(seconds * RATE))
    tt = np.arange(n) / RATE
    roll = np.radians(amplitude_deg) * np.sin(2 * np.pi * hz * tt)
    up = np.column_stack([np.zeros(n), np.sin(roll), np.cos(roll)])
    rate = np.degrees(np.radians(amplitude_deg) * 2 * np.pi * hz * np.cos(2 * np.pi * hz * tt))
    return seconds, up, np.column_stack([np.zeros(n), rate])


def test_windows_cover_the_stream_in_order():
    rng = np.random.default_rng(0)
    t, acc, gyro = _stream([(5.0, [0, 0, 1], [0, 0])], rng)
    splitter = WindowSplitter(StillLimits(window_s=1.0))
    windows = []
    for i in range(0, len(t), 37):  # odd batch sizes: windows do not depend on batching
        windows += splitter.feed(t[i:i + 37], acc[i:i + 37], gyro[i:i + 37])
    assert [w.n for w in windows] == [200] * 5
    assert all(w.still for w in windows)
    assert windows[0].duration_s == pytest.approx(1.0)
    assert np.allclose(windows[2].mean_g, [0, 0, 1], atol=0.002)


def test_motion_noise_and_tilt_make_windows_not_still():
    rng = np.random.default_rng(1)
    limits = StillLimits()
    still = assess(*_stream([(1.0, [0, 0, 1], [0, 0])], rng), limits)
    assert still.still and still.reason == ""
    turning = assess(*_stream([_swing(1.0)], rng), limits)
    assert not turning.still and "gyro 1 std" in turning.reason and "acc y std" in turning.reason
    assert turning.reason.endswith(": the device is rotating")
    shaking = assess(*_stream([(1.0, [0, 0, 1], [0, 0])], rng, acc_noise=0.05), limits)
    assert not shaking.still and "acc x std" in shaking.reason and shaking.motion == "shaking"
    # |acc| is judged on every sample, the worst one named.
    falling = assess(*_stream([(1.0, [0, 0, 0.5], [0, 0])], rng), limits)
    assert not falling.still and re.fullmatch(r"\|acc\| 0\.4[89]\d g outside 1 ± 0\.1 g: the device is accelerating",
                                              falling.reason)


def test_segment_finds_the_still_runs_between_moves():
    rng = np.random.default_rng(2)
    t, acc, gyro = _stream([(3.0, [0, 0, 1], [0, 0]), _swing(2.0), (4.0, [0, 1, 0], [0, 0]),
                            _swing(2.0), (2.0, [0, 0, -1], [0, 0])], rng)
    runs = segment(t, acc, gyro)
    assert [round(r.duration_s) for r in runs] == [3, 4, 2]
    assert [tuple(np.round(r.direction).astype(int)) for r in runs] == [(0, 0, 1), (0, 1, 0), (0, 0, -1)]
    assert np.allclose(runs[1].mean_g, [0, 1, 0], atol=0.001)


def test_a_slow_turn_the_gyro_misses_is_not_still():
    # 1°/s: below the gyro's std threshold and the accelerometer's, but the direction turns by
    # more than max_turn_deg within each window.
    n = int(6 * RATE)
    angle = np.radians(np.arange(n) / RATE)
    up = np.column_stack([np.zeros(n), np.sin(angle), np.cos(angle)])
    rng = np.random.default_rng(3)
    t, acc, gyro = _stream([(6.0, up, [0, 1.0])], rng)
    windows = WindowSplitter().feed(t, acc, gyro)
    assert not any(w.still for w in windows) and still_runs(windows) == []
    assert all(w.reasons == (f"acc direction turned {w.turn_deg:.1f} deg in 1.0 s, limit 0.5",) for w in windows)
    assert all(w.turn_deg == pytest.approx(1.0, abs=0.1) for w in windows)
    # Below max_turn_deg per window, the turn still splits a run once it adds up.
    windows = WindowSplitter(StillLimits(max_turn_deg=1.5)).feed(t, acc, gyro)
    assert all(w.still for w in windows)
    assert len(still_runs(windows, StillLimits(max_turn_deg=1.5))) >= 3
    assert turn_deg([0, 0, 1], [0, 1, 0]) == pytest.approx(90)


# -- collecting faces ---------------------------------------------------------------------------------
def _windows(segments, seed=4):
    return WindowSplitter().feed(*_stream(segments, np.random.default_rng(seed)))


def _events(collector, windows):
    return [e for w in windows for e in collector.feed(w)]


def test_collector_takes_one_position_per_placement():
    collector = sp.FaceCollector(hold_s=3.0)
    events = _events(collector, _windows([(5.0, [0, 0, 1], [0, 0]), _swing(2.0), (4.0, [0, -1, 0], [0, 0])]))
    kinds = [type(e).__name__ for e in events]
    assert kinds == ["Progress", "Progress", "Collected", "Progress", "Progress", "Collected"]
    assert [p.face for p in collector.collected] == [sp.Face(2, 1), sp.Face(1, -1)]
    assert all(p.n == 600 for p in collector.collected)
    assert collector.missing == [f for f in sp.FACES if f not in (sp.Face(2, 1), sp.Face(1, -1))]


def test_moving_during_the_hold_restarts_the_position():
    collector = sp.FaceCollector(hold_s=3.0)
    events = _events(collector, _windows([(2.0, [0, 0, 1], [0, 0]), _swing(1.0), (3.0, [0, 0, 1], [0, 0])]))
    moved = [e for e in events if isinstance(e, sp.Moved)]
    assert len(moved) == 1 and moved[0].held_s == pytest.approx(2.0) and "std" in moved[0].reason
    collected = [e for e in events if isinstance(e, sp.Collected)]
    assert len(collected) == 1 and collected[0].position.t_start_s == pytest.approx(3.0)


def test_a_face_placed_again_is_reported_as_a_repeat():
    collector = sp.FaceCollector(hold_s=2.0)
    events = _events(collector, _windows([(2.0, [0, 0, 1], [0, 0]), _swing(2.0), (2.0, [1, 0, 0], [0, 0]),
                                          _swing(2.0), (2.0, [0, 0, 1], [0, 0])]))
    collected = [e for e in events if isinstance(e, sp.Collected)]
    assert [(e.position.face, e.repeat) for e in collected] == [(sp.Face(2, 1), False), (sp.Face(0, 1), False),
                                                                (sp.Face(2, 1), True)]
    assert len(collector.collected) == 2


def test_a_tilted_rest_is_not_a_face():
    collector = sp.FaceCollector(hold_s=2.0)
    tilted = [0, np.sin(np.radians(35)), np.cos(np.radians(35))]
    events = _events(collector, _windows([(3.0, tilted, [0, 0])]))
    assert len(events) == 1 and isinstance(events[0], sp.NotAFace) and events[0].off_deg == pytest.approx(35, abs=1)
    assert collector.collected == []
