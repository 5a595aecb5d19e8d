"""`imubus info FILE...`: what is in a recording, as `ros2 bag info` says it, plus what imubus knows.

Duration, start and end (log times), and per topic the messages, the samples they hold, the sample
rate, the encoding and schema, and for imubus binary channels the holes in seq and the restarts.
For an imubus recording also the devices, their algorithms and services, and the calibrations.
The parts of a split recording given together are summed up as one recording, in time order.
"""

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field

from imubus_contract import codec, keys, recording, stopping
from imubus_contract.sequence import SeqWatch
from mcap.exceptions import McapError


class InfoError(Exception):
    """A file that cannot be summed up: one line for the user."""


@dataclass
class Topic:
    """One channel (topic and message encoding) over the whole recording."""

    name: str
    encoding: str
    schema: str
    messages: int = 0
    samples: int = 0  # records in imubus payloads; one per message otherwise
    first_ns: int | None = None  # the span of the samples' own times: t_host_ns, else publish time
    last_ns: int | None = None
    missing: int = 0  # imubus: samples missing in seq
    restarts: int = 0  # imubus: streams begun again
    seq: SeqWatch | None = None

    def span(self, first: int, last: int) -> None:
        self.first_ns = first if self.first_ns is None else min(self.first_ns, first)
        self.last_ns = last if self.last_ns is None else max(self.last_ns, last)

    @property
    def rate_hz(self) -> float | None:
        """Samples per second over their time span, None without two samples apart in time."""
        if self.samples < 2 or self.first_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.samples - 1) / ((self.last_ns - self.first_ns) / 1e9)


@dataclass
class FileInfo:
    """One file of the recording."""

    path: str
    size: int
    messages: int = 0
    complete: bool = False
    problem: str = ""
    library: str = ""


@dataclass
class Calibration:
    """One calibration id of a device: what its recorded reply says, and the samples that carry it."""

    reply: dict | None = None
    samples: int = 0
    first_ns: int | None = None  # log time of the first sample that carries it


@dataclass
class Summary:
    """A recording (one file or the parts of a split one)."""

    files: list[FileInfo] = field(default_factory=list)
    topics: dict[tuple[str, str], Topic] = field(default_factory=dict)
    messages: int = 0
    start_ns: int | None = None  # log times
    end_ns: int | None = None
    undecodable: int = 0  # imubus-encoded messages that did not decode
    devices: dict[str, dict[str, set[str]]] = field(default_factory=dict)  # device -> {"algorithms", "services"}
    calibrations: dict[str, dict[int, Calibration]] = field(default_factory=dict)  # device -> id -> Calibration

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None else (self.end_ns - self.start_ns) / 1e9

    def add(self, e: recording.Entry) -> None:
        """Take in one message."""
        self.messages += 1
        self.start_ns = e.log_time_ns if self.start_ns is None else min(self.start_ns, e.log_time_ns)
        self.end_ns = e.log_time_ns if self.end_ns is None else max(self.end_ns, e.log_time_ns)
        topic = self.topics.get((e.topic, e.encoding))
        if topic is None:
            topic = self.topics[e.topic, e.encoding] = Topic(e.topic, e.encoding, e.schema)
            self._note_key(e.topic)
        topic.messages += 1
        if e.encoding == recording.IMUBUS_ENCODING:
            self._imubus(topic, e)
        else:
            topic.samples += 1
            topic.span(e.publish_time_ns, e.publish_time_ns)
            if e.encoding == recording.JSON and _kind(e.topic) == "calibration":
                self._calibration_reply(e)

    def _imubus(self, topic: Topic, e: recording.Entry) -> None:
        try:
            kind, records = codec.decode(e.data)
        except codec.CodecError:
            self.undecodable += 1
            return
        if not len(records):
            return
        topic.samples += len(records)
        topic.span(int(records["t_host_ns"].min()), int(records["t_host_ns"].max()))
        topic.seq = topic.seq or SeqWatch()
        seen = topic.seq.observe(records["seq"], records["flags"])
        topic.missing += seen.missing
        topic.restarts += seen.restarts
        if kind == codec.Kind.CALIBRATED and _kind(e.topic) == "calibrated":
            cals = self.calibrations.setdefault(keys.parse(e.topic)[0], {})
            for bus_id in set(records["calibration_id"].tolist()):
                cal = cals.setdefault(int(bus_id), Calibration())
                cal.samples += int((records["calibration_id"] == bus_id).sum())
                cal.first_ns = e.log_time_ns if cal.first_ns is None else cal.first_ns

    def _calibration_reply(self, e: recording.Entry) -> None:
        try:
            reply = json.loads(e.data)
            bus_id = int(reply["bus_id"])
        except (ValueError, KeyError, TypeError):
            return
        cals = self.calibrations.setdefault(keys.parse(e.topic)[0], {})
        cals.setdefault(bus_id, Calibration()).reply = reply

    def _note_key(self, topic: str) -> None:
        try:
            device, kind, name = keys.parse(topic)
        except ValueError:
            return  # not an imubus key (a ROS 2 mirror, or a foreign key recorded with --keys)
        found = self.devices.setdefault(device, {"algorithms": set(), "services": set()})
        if kind == "attitude" and name:
            found["algorithms"].add(name)
        elif kind == "status" and name:
            found["services"].add(name)


def _kind(topic: str) -> str | None:
    try:
        return keys.parse(topic)[1]
    except ValueError:
        return None


def _first_log_time(path: str) -> int:
    """The log time of a file's first message (for putting the parts of a recording in order)."""
    for entry in recording.read(path):
        return entry.log_time_ns
    return 0


def summarize(paths) -> Summary:
    """Read the files (in the order of their first message) into one Summary; InfoError if one cannot be read."""
    paths = [str(p) for p in paths]
    try:
        order = sorted(paths, key=_first_log_time) if len(paths) > 1 else paths
        summary = Summary()
        for path in order:
            reading = recording.Reading(path)
            for entry in recording.read(path, reading):
                summary.add(entry)
            summary.files.append(FileInfo(path, os.path.getsize(path), reading.messages, reading.complete,
                                          reading.problem, reading.library))
    except McapError as e:
        raise InfoError(str(e)) from None
    except OSError as e:
        raise InfoError(f"{e.filename or paths[0]}: cannot read: {e.strerror}") from None
    return summary


# -- printing ---------------------------------------------------------------------------------------
def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


def _when(ns: int | None) -> str:
    if ns is None:
        return "-"
    sec, frac = divmod(ns, 1_000_000_000)
    local = time.localtime(sec)
    return f"{time.strftime('%Y-%m-%d %H:%M:%S', local)}.{frac:09d} {time.strftime('%z', local)} ({ns} ns)"


def _topic_line(t: Topic) -> str:
    parts = [f"Topic: {t.name}", f"Type: {t.schema or '-'}", f"Count: {t.messages}", f"Samples: {t.samples}",
             f"Rate: {t.rate_hz:.1f} Hz" if t.rate_hz else "Rate: -", f"Serialization Format: {t.encoding}"]
    if t.seq is not None:
        gaps = [f"{t.missing} missing"] if t.missing else []
        gaps += [f"{t.restarts} restart{'s' * (t.restarts != 1)}"] if t.restarts else []
        parts.append(f"Gaps: {', '.join(gaps) or 'none'}")
    return " | ".join(parts)


def _calibration_text(bus_id: int, cal: Calibration, start_ns: int | None) -> str:
    name = "datasheet profile" if bus_id == 0 else f"{bus_id:08x}"
    about = []
    if cal.reply is not None:
        methods = ", ".join(cal.reply.get("methods") or []) or "no methods"
        about.append(f"board {cal.reply.get('board', '?')}, {methods}")
    else:
        about.append("no reply recorded")
    if cal.samples:
        about.append(f"{cal.samples} samples from +{(cal.first_ns - start_ns) / 1e9:.2f} s")
    return f"{name} ({'; '.join(about)})"


def format_summary(s: Summary) -> str:
    """The summary as `ros2 bag info` lays it out, one 'Label: value' per line."""
    w = 19
    lines = []

    def row(label: str, value: str) -> None:
        lines.append(f"{label + ':':<{w}}{value}")

    row("Files", s.files[0].path if s.files else "-")
    lines.extend(" " * w + f.path for f in s.files[1:])
    row("Bag size", _size(sum(f.size for f in s.files)))
    libraries = sorted({f.library for f in s.files if f.library})
    row("Storage id", "mcap" + (f" (written by {', '.join(libraries)})" if libraries else ""))
    row("Duration", f"{s.duration_s:.3f} s")
    row("Start", _when(s.start_ns))
    row("End", _when(s.end_ns))
    row("Messages", str(s.messages))
    topics = [_topic_line(t) for t in sorted(s.topics.values(), key=lambda t: (t.name, t.encoding))] or ["-"]
    row("Topic information", topics[0])
    lines.extend(" " * w + text for text in topics[1:])
    for device, found in sorted(s.devices.items()):
        about = [f"algorithms {', '.join(sorted(found['algorithms'])) or '-'}",
                 f"services {', '.join(sorted(found['services'])) or '-'}"]
        row("Device", f"{device} ({'; '.join(about)})")
        cals = s.calibrations.get(device, {})
        if cals:
            row("  Calibrations", ", ".join(_calibration_text(i, c, s.start_ns) for i, c in sorted(cals.items())))
    if s.undecodable:
        row("Undecodable", f"{s.undecodable} messages on imubus channels did not decode")
    for f in s.files:
        if not f.complete:
            row("Recovered", f"{f.path}: {f.problem}")
    return "\n".join(lines)


# -- command ----------------------------------------------------------------------------------------
def add_parser(commands) -> None:
    """Register the `info` subcommand."""
    p = commands.add_parser(
        "info", help="what a recording holds, as ros2 bag info says it",
        description="Print a recording's duration, start and end, and per topic the messages, samples, rate, "
                    "encoding and schema, and the gaps in seq; for an imubus recording also the devices, "
                    "algorithms, services and calibrations. Several files (the parts of a split recording) "
                    "are summed up together. A file whose recorder did not finish it is read up to its last "
                    "complete chunk and said so.")
    p.add_argument("files", nargs="+", metavar="FILE", help="MCAP files")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the summary; 0, or 2 with one line when a file is not a readable MCAP file."""
    stopping.release()  # offline work: Ctrl-C interrupts it
    try:
        summary = summarize(args.files)
    except InfoError as e:
        print(f"imubus info: error: {e}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    return 0
