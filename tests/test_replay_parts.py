"""The pure parts of replay: its clock over recorded time, t_host_ns that always move on, the clip of
--start/--end, the flow-control window, and what an input file is taken for."""

import math

import numpy as np
import pytest

from bag_helpers import STAMP_T0, write_imu_bag
from imubus_acquire.flow import FlowGate
from imubus_acquire.pacing import HostTimes, ReplayClock
from imubus_acquire.replay_input import Clip, ReplayError, open_input
from imubus_contract import codec, messages, recording
from imubus_contract.messages import Kind

T0 = 1_765_526_400_000_000_000


def test_the_replay_clock_divides_recorded_time_by_the_speed():
    clock = ReplayClock(2.0, T0, start_s=100.0, start_wall_ns=5_000_000_000)
    assert clock.due(T0 + 1_000_000_000) == pytest.approx(100.5)
    assert clock.restamp(np.array([T0, T0 + 10, T0 + 1_000_000_000]), 0).tolist() == [
        5_000_000_000, 5_000_000_005, 5_500_000_000]
    # The next lap starts one mean interval after the last sample: 3 samples over 2 s, 1 s apart.
    assert clock.next_lap(T0 + 2_000_000_000, 3) == (pytest.approx(101.5), 6_500_000_000)
    fastest = ReplayClock(math.inf, T0, 7.0, 0)
    assert not fastest.paced and fastest.due(T0 + 10**12) == 7.0  # everything is due at once
    assert fastest.restamp(np.array([T0, T0 + 5]), 42).tolist() == [42, 42]  # stamped when published


def test_host_times_never_repeat_from_one_batch_to_the_next():
    h = HostTimes()
    assert h.stamp(np.array([10, 10, 12])).tolist() == [10, 10, 12]  # within a batch as recorded
    assert h.stamp(np.array([12, 13])).tolist() == [13, 13]  # after the previous batch, never back
    assert h.stamp(np.array([5])).tolist() == [14]


def _records(t_ns):
    r = messages.empty(Kind.RAW, len(t_ns))
    r["t_host_ns"] = t_ns
    return r


def test_the_clip_selects_by_recorded_time_from_the_first_sample():
    clip = Clip(1.0, 2.0)
    assert len(clip.select(_records(T0 + np.arange(0, 10) * 100_000_000))) == 0  # 0.0..0.9 s, t0 from here
    kept = clip.select(_records(T0 + np.arange(10, 25) * 100_000_000))
    assert len(kept) == 10 and clip.ended  # 1.0..1.9 s; 2.0 s is past the end
    with pytest.raises(ReplayError, match="must come after"):
        Clip(2.0, 1.0)


def test_the_window_holds_the_replay_until_the_slowest_consumer_follows():
    gate = FlowGate(window=3, timeout_s=5.0)
    gate.expect("imu/d/attitude/vqf", now=0.0)  # announced: awaited before its first output
    for k in range(3):
        assert gate.open()
        gate.send(100 + k, now=0.0)
    assert not gate.open() and gate.laggards() == ["imu/d/attitude/vqf"]
    gate.done("imu/d/attitude/vqf", 100, now=1.0)  # the first batch is through
    assert gate.open() and gate.in_flight() == 2
    gate.done("imu/d/attitude/starlino", 101, now=1.0)  # a consumer not announced joins when it publishes
    gate.send(103, now=1.0)
    assert gate.in_flight() == 3 and gate.laggards() == ["imu/d/attitude/vqf"]
    assert gate.expire(now=5.5) == []  # it moved at 1.0: not stuck yet
    gate.done("imu/d/attitude/starlino", 102, now=6.0)
    assert gate.expire(now=6.5) == ["imu/d/attitude/vqf"]  # behind, no progress for 5 s: given up
    assert gate.in_flight() == 1 and gate.laggards() == ["imu/d/attitude/starlino"]
    gate.done("imu/d/attitude/vqf", 103, now=7.0)  # it publishes again: awaited again
    gate.forget("imu/d/attitude/starlino")
    assert gate.in_flight() == 0
    with pytest.raises(ValueError, match="does not come after"):
        gate.send(103, now=7.0)


def test_a_consumer_caught_up_starts_its_wait_when_the_next_batch_goes():
    gate = FlowGate(window=1, timeout_s=1.0)
    gate.send(1, now=0.0)
    gate.done("k", 1, now=0.0)
    gate.send(2, now=10.0)  # idle for 10 s (paced replay): the wait starts now
    assert gate.expire(now=10.5) == [] and gate.expire(now=11.5) == ["k"]


def test_old_batch_ends_are_forgotten_once_every_consumer_is_through():
    gate = FlowGate(window=2, timeout_s=1.0)
    for k in range(1000):
        gate.send(k, now=0.0)
        gate.done("k", k, now=0.0)
    assert len(gate._ends) <= 5 * gate.window + 1 and gate.in_flight() == 0


def _recording(path, devices=("d",), kinds=("raw", "truth")):
    w = recording.RecordingWriter(path, ros2_mirrors=False)
    for device in devices:
        for kind in kinds:
            k = {"raw": Kind.RAW, "calibrated": Kind.CALIBRATED, "truth": Kind.TRUTH}[kind]
            r = messages.empty(k, 2)
            r["seq"], r["t_host_ns"] = [0, 1], [T0, T0 + 1]
            w.add(f"imu/{device}/{kind}", codec.encode(k, r), T0)
    w.close()
    return str(path)


def test_what_an_input_is_taken_for(tmp_path):
    rin = open_input(_recording(tmp_path / "a.mcap"), device="imu0")
    assert (rin.format, rin.device, rin.streams, rin.truth) == ("imubus", "d", "raw", True)  # its only device
    with pytest.raises(ReplayError, match=r"no calibrated samples of device d \(recorded: raw, truth\)"):
        open_input(str(tmp_path / "a.mcap"), streams="calibrated")
    two = _recording(tmp_path / "two.mcap", devices=("a", "b"))
    with pytest.raises(ReplayError, match=r"several devices \(a, b\): choose one with --device"):
        open_input(two, device="imu0")
    assert open_input(two, device="b").device == "b"
    cal = open_input(_recording(tmp_path / "c.mcap", kinds=("calibrated",)))
    assert cal.streams == "calibrated" and not cal.truth
    t = STAMP_T0 + np.arange(4) * 1_000_000
    bag = write_imu_bag(tmp_path / "bag.mcap", t, np.zeros((4, 3)), np.ones((4, 3)))
    rin = open_input(str(bag), batch=3)
    assert (rin.format, rin.streams, rin.topic.name) == ("ros2", "calibrated", "/imu/data")
    batches = [p.records for p in rin.payloads()]
    assert [len(b) for b in batches] == [3, 1]
    b = np.concatenate(batches)
    assert b["seq"].tolist() == [0, 1, 2, 3] and np.array_equal(b["t_sensor_ns"], t)
    assert np.array_equal(b["t_host_ns"], t) and not b["flags"].any() and not b["calibration_id"].any()
    with pytest.raises(ReplayError, match="use --streams calibrated"):
        open_input(str(bag), streams="raw")
