"""What a replay reads: an imubus recording's payloads, or a ROS 2 bag's Imu topic as calibrated batches.

No Zenoh here: the replay service (replay.py) paces and publishes what this yields. Payloads
come in file order with their records as recorded; a bag's samples come as CALIBRATED records
with seq = the message's number on the topic, t_sensor_ns = t_host_ns = its header stamp,
flags 0 and calibration_id 0 (ROS's units are SI already).
"""

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from imubus_contract import bags, codec, keys, messages, recording
from imubus_contract.messages import Kind

STREAMS = ("auto", "raw", "calibrated")
_STREAM_KINDS = {"raw": Kind.RAW, "calibrated": Kind.CALIBRATED}


class ReplayError(ValueError):
    """An input that cannot be replayed as asked; the message is one line that says why."""


@dataclass(frozen=True)
class Payload:
    """One batch to publish: its kind (the replayed stream's, or TRUTH) and its records as recorded."""

    kind: Kind
    records: np.ndarray


@dataclass
class ReplayInput:
    """An input file opened for replay: what it is, which stream it gives, and what reading it found."""

    path: str
    format: str  # "imubus" (a recording of the bus) or "ros2" (a ROS 2 bag's Imu topic)
    streams: str  # "raw" or "calibrated": the stream published
    device: str | None = None  # the recorded device (imubus)
    topic: bags.Topic | None = None  # the Imu topic (ros2)
    truth: bool = False  # whether truth is replayed too
    batch: int = 1  # samples per published batch (ros2; a recording keeps its own batches)
    problems: list[str] = field(default_factory=list)  # torn or damaged ends found while reading
    skipped: Counter = field(default_factory=Counter)  # what could not be replayed, by reason
    report: bags.Report | None = None  # the last read of a bag's topic

    @property
    def kind(self) -> Kind:
        """The kind of the replayed stream."""
        return _STREAM_KINDS[self.streams]

    def describe(self) -> str:
        """One line for the log: what is replayed from where."""
        if self.format == "ros2":
            return f"ROS 2 bag {self.path}, {self.topic.name} as calibrated samples"
        truth = " and truth" if self.truth else ""
        return f"imubus recording {self.path}, device {self.device}: {self.streams}{truth}"

    def payloads(self) -> Iterator[Payload]:
        """One pass over the file, in file order."""
        return self._ros2() if self.format == "ros2" else self._imubus()

    def _imubus(self) -> Iterator[Payload]:
        wanted = {keys.raw(self.device) if self.streams == "raw" else keys.calibrated(self.device): self.kind}
        if self.truth:
            wanted[keys.truth(self.device)] = Kind.TRUTH
        reading = recording.Reading(self.path)
        for e in recording.read(self.path, reading):
            kind = wanted.get(e.topic)
            if kind is None or e.encoding != recording.IMUBUS_ENCODING:
                continue
            try:
                _, records = codec.decode(e.data, expected=kind)
            except codec.CodecError:
                self.skipped["undecodable_payloads"] += 1  # stored byte for byte: damaged in the file
                continue
            if len(records):
                yield Payload(kind, records)
        self._note(f"{Path(self.path).name}: {reading.problem}" if reading.problem else "")

    def _ros2(self) -> Iterator[Payload]:
        self.report = bags.Report(self.topic.name)
        try:
            for batch in bags.iter_imu(self.path, self.topic, self.report, self.batch):
                yield Payload(Kind.CALIBRATED, calibrated_records(batch))
        except bags.BagError as e:
            raise ReplayError(str(e)) from None
        self.skipped = Counter(self.report.skipped)
        self._note(self.report.problem)

    def _note(self, problem: str) -> None:
        if problem and problem not in self.problems:
            self.problems.append(problem)


def calibrated_records(batch: bags.ImuBatch) -> np.ndarray:
    """CALIBRATED records of bag samples: seq = index on the topic, both times = the header stamp."""
    out = messages.empty(Kind.CALIBRATED, len(batch))
    out["seq"] = batch.index
    out["t_sensor_ns"] = out["t_host_ns"] = batch.stamp_ns
    out["acc"] = batch.acc
    out["gyro"] = batch.gyro
    return out


def open_input(path: str, streams: str = "auto", device: str | None = None, topic: str | None = None,
               batch: int = 1) -> ReplayInput:
    """Look at a file and decide what to replay from it; ReplayError (one line) if it cannot be."""
    if streams not in STREAMS:
        raise ReplayError(f"--streams {streams!r}: choose from {', '.join(STREAMS)}")
    try:
        found = bags.survey(path)
    except bags.BagError as e:
        raise ReplayError(str(e)) from None
    ours = _recorded_devices(found)
    if topic is not None or not ours:
        return _open_bag(found, streams, topic, batch)
    return _open_recording(found, ours, streams, device)


def _recorded_devices(found: bags.Survey) -> dict[str, set[str]]:
    """device -> the stream kinds (raw, calibrated, truth) an imubus recording holds for it."""
    devices: dict[str, set[str]] = {}
    for t in found.topics.values():
        if t.encoding != recording.IMUBUS_ENCODING:
            continue
        try:
            device, kind, name = keys.parse(t.name)
        except ValueError:
            continue
        if kind in ("raw", "calibrated", "truth") and name is None and t.messages != 0:
            devices.setdefault(device, set()).add(kind)
    return devices


def _open_recording(found: bags.Survey, devices: dict[str, set[str]], streams: str, device: str | None) -> ReplayInput:
    if device in devices:
        chosen = device
    elif len(devices) == 1:
        chosen = next(iter(devices))
    else:
        raise ReplayError(f"{found.path} holds several devices ({', '.join(sorted(devices))}): choose one with "
                          "--device")
    held = devices[chosen]
    if streams == "auto":
        streams = "raw" if "raw" in held else "calibrated" if "calibrated" in held else ""
        if not streams:
            raise ReplayError(f"{found.path}: device {chosen} has neither raw nor calibrated samples recorded")
    elif streams not in held:
        raise ReplayError(f"{found.path}: no {streams} samples of device {chosen} (recorded: "
                          f"{', '.join(sorted(held))})")
    rin = ReplayInput(found.path, "imubus", streams, device=chosen, truth="truth" in held)
    if found.problem:
        rin.problems.append(found.problem)
    return rin


def _open_bag(found: bags.Survey, streams: str, topic: str | None, batch: int) -> ReplayInput:
    if streams == "raw":
        raise ReplayError(f"{found.path}: a ROS 2 bag's Imu messages are calibrated samples (SI units): use "
                          "--streams calibrated (or auto)")
    try:
        chosen = bags.choose(found, (bags.IMU,), topic)
    except bags.BagError as e:
        raise ReplayError(str(e)) from None
    if chosen.messages == 0:
        raise ReplayError(f"{found.path}: topic {chosen.name} has no messages")
    first = bags.Report(chosen.name)
    try:
        usable = next(bags.iter_imu(found.path, chosen, first, batch=1), None)  # reads on only past unusable ones
    except bags.BagError as e:
        raise ReplayError(str(e)) from None
    if usable is None:
        raise ReplayError(f"{found.path}: no usable sample: {first.describe()}")
    rin = ReplayInput(found.path, "ros2", "calibrated", topic=chosen, batch=batch)
    if found.problem:
        rin.problems.append(found.problem)
    return rin


class Clip:
    """Selects the samples of --start S / --end S: recorded time, s, after the first sample of the pass.

    Recorded time is t_host_ns for a recording (it goes on across a source's restarts, where
    t_sensor_ns starts again) and the header stamp for a bag.
    """

    def __init__(self, start_s: float = 0.0, end_s: float | None = None):
        if start_s < 0:
            raise ReplayError(f"--start {start_s:g} must not be negative")
        if end_s is not None and end_s <= start_s:
            raise ReplayError(f"--end {end_s:g} must come after --start {start_s:g}")
        self.start_s, self.end_s = start_s, end_s
        self.t0_ns: int | None = None  # recorded time of the pass's first sample
        self.ended = False  # a sample beyond --end was seen: the rest of the pass can be skipped

    def select(self, records: np.ndarray) -> np.ndarray:
        """The records inside the clip (a view; empty when none are)."""
        t = records["t_host_ns"]
        if self.t0_ns is None:
            self.t0_ns = int(t[0])
        rel = (t - self.t0_ns) / 1e9
        keep = rel >= self.start_s
        if self.end_s is not None:
            before = rel < self.end_s
            self.ended = self.ended or not before[-1]
            keep &= before
        return records if keep.all() else records[keep]
