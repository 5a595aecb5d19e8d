"""Saturated readings are not trusted: every registered filter, through the runner's flags."""

import math

import numpy as np
import pytest

from imubus_contract import frames
from imubus_contract.messages import (ACC_IGNORED, ACC_SATURATED, GYRO_SATURATED, GYRO_SKIPPED,
                                      INPUT_REJECTED)
from imubus_fuse import attitude, filters

ALGORITHMS = filters.names()
LIVE = [n for n in ALGORITHMS if not filters.get(n).offline_only]  # causal, one sample at a time
G = 9.81
RATE_HZ = 100.0
SPIKE_RAD_S = math.radians(500.0)  # a gyro at the end stop of a ±500 deg/s range
# A tilt of 1 g small enough that no filter's own disturbance gate (|acc|, or Fusion's 10 deg
# acceleration rejection) is what refuses it.
TILT_DEG = 8.0


def tilted(deg, about):
    """The accelerometer reading (m/s²) of a sensor tilted by deg about its x or y axis, at rest."""
    s, c = G * math.sin(math.radians(deg)), G * math.cos(math.radians(deg))
    return (0.0, s, c) if about == "x" else (s, 0.0, c)


def stream(n_still=100, n_event=20, gyro_event=(0.0, 0.0, 0.0), acc_event=(0.0, 0.0, G), flag=0):
    """Level rest, then n_event samples with the given gyro and acc (and input flag), then rest."""
    n = 2 * n_still + n_event
    t = np.arange(n) / RATE_HZ
    gyro, acc = np.zeros((n, 3)), np.tile([0.0, 0.0, G], (n, 1))
    flags = np.zeros(n, dtype=np.uint32)
    event = slice(n_still, n_still + n_event)
    gyro[event], acc[event], flags[event] = gyro_event, acc_event, flag
    return t, gyro, acc, flags, event


def tilt_deg(up) -> np.ndarray:
    """Angle of each up vector from the sensor's z axis, deg."""
    return np.degrees(frames.angle_between(up, [0.0, 0.0, 1.0]))


@pytest.mark.parametrize("name", ALGORITHMS)
def test_a_saturated_gyro_spike_does_not_move_the_estimate(name):
    t, gyro, acc, flags, event = stream(gyro_event=(SPIKE_RAD_S, 0.0, 0.0), flag=GYRO_SATURATED)
    res = attitude.run(filters.create(name), t, gyro, acc, flags)
    assert tilt_deg(res.up).max() < 1e-6
    assert np.all(res.flags[event] & GYRO_SKIPPED)
    assert not np.any(res.flags & INPUT_REJECTED)
    # The same spike, trusted, tilts the estimate: the test can tell the difference.
    trusted = attitude.run(filters.create(name), t, gyro, acc, np.zeros_like(flags))
    assert tilt_deg(trusted.up[event]).max() > 1.0


@pytest.mark.parametrize("name", ALGORITHMS)
def test_a_saturated_accelerometer_does_not_move_the_estimate(name):
    t, gyro, acc, flags, event = stream(n_event=50, acc_event=tilted(TILT_DEG, about="y"), flag=ACC_SATURATED)
    res = attitude.run(filters.create(name), t, gyro, acc, flags)
    assert tilt_deg(res.up).max() < 1e-6
    assert np.all(res.flags[event] & ACC_IGNORED)
    trusted = attitude.run(filters.create(name), t, gyro, acc, np.zeros_like(flags))
    assert tilt_deg(trusted.up[event]).max() > 0.1


@pytest.mark.parametrize("name", LIVE)
def test_with_the_gyro_untrusted_the_accelerometer_alone_pulls_the_estimate(name):
    # Level estimate, then the accelerometer reads a tilt about x while the gyro is saturated about
    # y: the estimate moves towards the accelerometer in the plane of the two, never about y.
    reading = tilted(TILT_DEG, about="x")
    t, gyro, acc, flags, event = stream(n_event=300, gyro_event=(0.0, SPIKE_RAD_S, 0.0), acc_event=reading,
                                        flag=GYRO_SATURATED)
    res = attitude.run(filters.create(name), t, gyro, acc, flags)
    up = res.up[event]
    assert np.abs(up[:, 0]).max() < 1e-6  # no rotation about y
    to_acc = np.degrees(frames.angle_between(up, np.array(reading) / G))
    # Steadily closer (a fixed-step gradient filter may dither by a few hundredths once there).
    assert np.all(np.diff(to_acc) <= 0.05) and to_acc[0] < TILT_DEG and to_acc[-1] < 0.75 * TILT_DEG


@pytest.mark.parametrize("name", LIVE)
def test_both_untrusted_keep_the_state(name):
    f = filters.create(name)
    f.update((0.0, 0.0, 0.0), (0.0, 3.0, 4.0), 0.0)
    before = f.up
    flags = f.update((SPIKE_RAD_S, 0.0, 0.0), (3 * G, 0.0, 0.0), 0.01, acc_trusted=False, gyro_trusted=False)
    assert flags & ACC_IGNORED and flags & GYRO_SKIPPED and not flags & INPUT_REJECTED
    np.testing.assert_allclose(f.up, before, atol=1e-12)


@pytest.mark.parametrize("name", LIVE)
def test_a_saturated_gyro_on_the_first_sample_still_initialises(name):
    f = filters.create(name)
    flags = f.update((SPIKE_RAD_S, 0.0, 0.0), (0.0, G, 0.0), 0.0, gyro_trusted=False)
    assert f.initialised and flags & GYRO_SKIPPED
    np.testing.assert_allclose(f.up, [0, 1, 0], atol=1e-12)


def test_starlino_uses_the_previous_estimate_as_rgyro():
    # Rgyro = Rest(n-1): Rest(n) = normalize((Racc + w·Rest(n-1)) / (1 + w)), whatever the gyro reads.
    f = filters.create("starlino", ["w_gyro=5"])
    f.update((0.0, 0.0, 0.0), (0.0, 0.0, G), 0.0)
    racc = np.array([0.0, 0.6, 0.8])
    f.update((0.0, -SPIKE_RAD_S, SPIKE_RAD_S), racc * G, 0.01, gyro_trusted=False)
    expected = (racc + 5 * np.array([0.0, 0.0, 1.0])) / 6
    np.testing.assert_allclose(f.up, expected / np.linalg.norm(expected), atol=1e-15)


def test_flags_reach_the_attitude_records():
    t, gyro, acc, flags, event = stream(gyro_event=(SPIKE_RAD_S, 0.0, 0.0), flag=GYRO_SATURATED)
    res = attitude.run(filters.create("starlino"), t, gyro, acc, flags)
    src = np.zeros(len(t), dtype=[("seq", "<u8"), ("t_sensor_ns", "<i8"), ("t_host_ns", "<i8"), ("flags", "<u4")])
    src["flags"] = flags
    out = attitude.records(res, src)
    assert np.all(out["flags"][event] & GYRO_SATURATED) and np.all(out["flags"][event] & GYRO_SKIPPED)
