"""ROS 2 bags in MCAP: their sensor_msgs/msg/Imu and ground-truth orientation topics as arrays.

A bag is an MCAP file, or the directory `ros2 bag record` writes (metadata.yaml and one or more
<name>_<n>.mcap files, read in order). Messages are read in file order with the stream reader of
imubus_contract.recording, so a bag whose recorder was killed (no summary, a torn last chunk)
gives what was written before the damage, and says so in the report.

Imu messages become samples: header.stamp as sensor time (ns), angular_velocity (rad/s) and
linear_acceleration (m/s²) as they are (ROS's units are SI already). A message whose angular
velocity or linear acceleration covariance starts with -1 (REP-145: not provided), whose values
are not finite, or whose stamp is zero or does not advance, is skipped and counted by reason.
Its index on the topic is kept, so a consumer numbering samples by it sees the hole.
"""

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from . import recording

IMU = "sensor_msgs/msg/Imu"
POSE = "geometry_msgs/msg/PoseStamped"
QUATERNION = "geometry_msgs/msg/QuaternionStamped"
ORIENTATION_TYPES = (POSE, QUATERNION)  # what motion capture systems publish a rigid body's attitude as
CDR = "cdr"
UNKNOWN_COVARIANCE = -1.0  # REP-145: a covariance whose first element is -1 marks the field not provided
MATCH_GAP = 1.5  # truth is interpolated across at most this many median truth intervals
_SQLITE = b"SQLite format 3\0"


class BagError(ValueError):
    """A bag that cannot be read as asked; the message is one line that says why."""


@dataclass(frozen=True)
class Topic:
    """One topic of a bag: its name, message type (schema name), encoding and message count (None: unknown)."""

    name: str
    type: str
    encoding: str
    messages: int | None = None


@dataclass
class Survey:
    """What a bag holds: its files and topics, and whether the survey found the end of every file."""

    path: str
    files: list[Path]
    topics: dict[str, Topic] = field(default_factory=dict)
    complete: bool = True
    problem: str = ""

    def describe(self) -> str:
        """The topics as one line: '/imu/data (sensor_msgs/msg/Imu, 1200 messages), ...'."""
        if not self.topics:
            return "no topics"
        return ", ".join(f"{t.name} ({t.type or t.encoding}" + (f", {t.messages} messages)" if t.messages is not None
                                                               else ")") for t in self.topics.values())


@dataclass
class Report:
    """How a read of one topic went: messages seen, samples kept, those skipped by reason, and a torn end."""

    topic: str
    messages: int = 0
    kept: int = 0
    skipped: Counter = field(default_factory=Counter)
    problem: str = ""  # the file ended early or was damaged: what came before was read

    def describe(self) -> str:
        """One line: '1200 messages on /imu/data, 1198 kept; skipped: 2 no_angular_velocity'."""
        text = f"{self.messages} messages on {self.topic}, {self.kept} kept"
        if self.skipped:
            text += "; skipped: " + ", ".join(f"{n} {reason}" for reason, n in sorted(self.skipped.items()))
        if self.problem:
            text += f"; {self.problem}"
        return text


@dataclass
class ImuBatch:
    """Imu samples in topic order: index (n,) on the topic, stamp_ns (n,), gyro (n, 3) rad/s, acc (n, 3) m/s²."""

    index: np.ndarray
    stamp_ns: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray

    def __len__(self) -> int:
        return len(self.index)


# -- files ------------------------------------------------------------------------------------------
def files_of(path) -> list[Path]:
    """The MCAP files of a bag: the file itself, or a rosbag2 directory's .mcap files in split order."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.mcap"), key=_split_index)
        if not files:
            what = " (SQLite .db3 files: convert them with `ros2 bag convert` to MCAP)" if any(path.glob("*.db3")) else ""
            raise BagError(f"{path}: a directory without .mcap files{what}")
        return files
    if not path.exists():
        raise BagError(f"{path}: no such file")
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except OSError as e:
        raise BagError(f"{path}: cannot open: {e.strerror}") from None
    if head.startswith(_SQLITE):
        raise BagError(f"{path}: a ROS 2 bag in SQLite; convert it to MCAP with `ros2 bag convert`")
    if not head.startswith(b"\x89MCAP"):
        raise BagError(f"{path}: not an MCAP file")
    return [path]


def _split_index(path: Path) -> tuple:
    """rosbag2 names splits <name>_0.mcap, <name>_1.mcap, ...: order them by that number, not as text."""
    stem, _, n = path.stem.rpartition("_")
    return (stem, int(n)) if n.isdigit() else (path.stem, -1)


# -- what a bag holds -------------------------------------------------------------------------------
def survey(path) -> Survey:
    """The topics of a bag, from each file's summary (fast) or, without one, by reading the file through."""
    files = files_of(path)
    result = Survey(str(path), files)
    counts: Counter = Counter()
    for file in files:
        topics = _summary_topics(file)
        if topics is None:  # no summary (a killed recorder): every message must be read to know
            problems: list[str] = []
            reading = recording.Reading(str(file))
            try:
                for e in recording.read(file, reading):
                    counts[e.topic] += 1
            except recording.McapError as e:
                raise BagError(str(e)) from None
            topics = {}
            for channel in reading.channels.values():
                schema = reading.schemas.get(channel.schema_id)
                topics[channel.topic] = Topic(channel.topic, schema.name if schema else "", channel.message_encoding)
            if reading.problem:
                problems.append(f"{file.name}: {reading.problem}")
                result.complete = False
                result.problem = "; ".join(problems)
            topics = {n: Topic(t.name, t.type, t.encoding, counts[n]) for n, t in topics.items()}
        for name, t in topics.items():
            old = result.topics.get(name)
            total = t.messages if old is None or old.messages is None or t.messages is None else old.messages + t.messages
            result.topics[name] = Topic(name, t.type, t.encoding, total)
    return result


def _summary_topics(file: Path) -> dict[str, Topic] | None:
    """The topics named in a file's summary, with their message counts; None if it has no usable summary."""
    from mcap.reader import make_reader

    try:
        with file.open("rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # a torn file has no footer: the mcap reader fails in many ways there
        return None
    if summary is None or not summary.channels:
        return None
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    topics = {}
    for cid, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        n = counts.get(cid) if summary.statistics else None
        old = topics.get(channel.topic)
        if old is not None and old.messages is not None and n is not None:
            n += old.messages
        topics[channel.topic] = Topic(channel.topic, schema.name if schema else "", channel.message_encoding, n)
    return topics


def choose(found: Survey, types: tuple[str, ...], topic: str | None = None, what: str = "IMU",
           option: str = "--topic") -> Topic:
    """The topic to read: the one named, checked for its type, or the only one of those types (BagError otherwise)."""
    try:
        return _choose(found, types, topic, what, option)
    except BagError as e:
        if found.problem:  # the topic may be in the part that could not be read
            raise BagError(f"{e} ({found.problem})") from None
        raise


def _choose(found: Survey, types: tuple[str, ...], topic: str | None, what: str, option: str) -> Topic:
    names = " or ".join(types)
    if topic is not None:
        t = found.topics.get(topic)
        if t is None:
            raise BagError(f"{found.path}: no topic {topic}; it has {found.describe()}")
        if t.type not in types:
            raise BagError(f"{found.path}: topic {topic} holds {t.type or t.encoding + ' messages'}, not {names}")
        if t.encoding != CDR:
            raise BagError(f"{found.path}: topic {topic} is encoded as {t.encoding!r}, not CDR as ROS 2 writes it")
        return t
    candidates = [t for t in found.topics.values() if t.type in types and t.encoding == CDR]
    if not candidates:
        raise BagError(f"{found.path}: no {what} topic ({names}); it has {found.describe()}")
    if len(candidates) > 1:
        raise BagError(f"{found.path}: several {what} topics ({', '.join(t.name for t in candidates)}); "
                       f"choose one with {option}")
    return candidates[0]


# -- decoding ---------------------------------------------------------------------------------------
class _Decoders:
    """CDR decoders built from the bag's own message definitions, one per schema."""

    def __init__(self):
        self._by_schema: dict[tuple[str, bytes], object] = {}

    def get(self, reading: recording.Reading, schema_name: str):
        for schema in reading.schemas.values():
            if schema.name == schema_name:
                key = (schema.name, schema.data)
                if key not in self._by_schema:
                    from mcap_ros2._dynamic import generate_dynamic

                    try:
                        types = generate_dynamic(schema.name, schema.data.decode())
                    except Exception as e:  # a definition the decoder cannot parse: nothing of it is readable
                        raise BagError(f"cannot read the message definition of {schema_name}: {e}") from None
                    if schema.name not in types:
                        raise BagError(f"the bag's message definition of {schema_name} does not define it")
                    self._by_schema[key] = types[schema.name]
                return self._by_schema[key]
        raise BagError(f"the bag holds no message definition of {schema_name}")


def _messages(path, topic: Topic, report: Report) -> Iterator:
    """The decoded messages of one topic in file order (undecodable ones counted and skipped)."""
    decoders = _Decoders()
    problems: list[str] = []
    for file in files_of(path):
        reading = recording.Reading(str(file))
        decode = None
        try:
            for e in recording.read(file, reading):
                if e.topic != topic.name:
                    continue
                report.messages += 1
                if decode is None:
                    decode = decoders.get(reading, e.schema)
                try:
                    yield decode(e.data)
                except Exception:  # a corrupt message: its CDR does not fit the definition
                    report.skipped["undecodable"] += 1
                    yield None
        except recording.McapError as e:
            raise BagError(str(e)) from None
        if reading.problem:
            problems.append(f"{file.name}: {reading.problem}")
    report.problem = "; ".join(problems)


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def imu_sample(msg) -> tuple[int, tuple, tuple] | str:
    """(stamp ns, gyro rad/s, acc m/s²) of one decoded Imu message, or the reason it cannot be used."""
    if msg is None:
        return "undecodable"
    if msg.angular_velocity_covariance[0] == UNKNOWN_COVARIANCE:
        return "no_angular_velocity"
    if msg.linear_acceleration_covariance[0] == UNKNOWN_COVARIANCE:
        return "no_linear_acceleration"
    g, a = msg.angular_velocity, msg.linear_acceleration
    gyro, acc = (g.x, g.y, g.z), (a.x, a.y, a.z)
    if not all(math.isfinite(v) for v in gyro + acc):
        return "non_finite"
    stamp = _stamp_ns(msg.header)
    if stamp <= 0:
        return "no_stamp"
    return stamp, gyro, acc


def iter_imu(path, topic: Topic, report: Report, batch: int = 4096) -> Iterator[ImuBatch]:
    """The usable samples of an Imu topic in batches of up to `batch`, counting the rest in report."""
    index, stamps, gyros, accs = [], [], [], []
    last = None
    for i, msg in enumerate(_messages(path, topic, report)):
        sample = imu_sample(msg)
        if isinstance(sample, str):
            if sample != "undecodable":  # already counted where the decoding failed
                report.skipped[sample] += 1
            continue
        stamp, gyro, acc = sample
        if last is not None and stamp <= last:
            report.skipped["stamp_not_increasing"] += 1  # a filter integrates over dt: time must move on
            continue
        last = stamp
        index.append(i)
        stamps.append(stamp)
        gyros.append(gyro)
        accs.append(acc)
        report.kept += 1
        if len(index) >= batch:
            yield _imu_batch(index, stamps, gyros, accs)
            index, stamps, gyros, accs = [], [], [], []
    if index:
        yield _imu_batch(index, stamps, gyros, accs)


def _imu_batch(index, stamps, gyros, accs) -> ImuBatch:
    return ImuBatch(np.array(index, dtype=np.int64), np.array(stamps, dtype=np.int64),
                    np.array(gyros, dtype=float).reshape(-1, 3), np.array(accs, dtype=float).reshape(-1, 3))


def read_imu(path, topic: Topic) -> tuple[ImuBatch, Report]:
    """Every usable sample of an Imu topic at once, and the report of the read."""
    report = Report(topic.name)
    parts = list(iter_imu(path, topic, report))
    if not parts:
        return _imu_batch([], [], [], []), report
    return ImuBatch(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("index", "stamp_ns", "gyro", "acc"))), report


def orientation(msg) -> tuple[int, tuple] | str:
    """(stamp ns, q w, x, y, z) of a decoded PoseStamped or QuaternionStamped, or why it cannot be used."""
    if msg is None:
        return "undecodable"
    q = msg.pose.orientation if hasattr(msg, "pose") else msg.quaternion
    wxyz = (q.w, q.x, q.y, q.z)
    norm = math.sqrt(sum(v * v for v in wxyz)) if all(math.isfinite(v) for v in wxyz) else 0.0
    if not norm > 0.5:  # a zero or NaN quaternion: the tracker lost the body
        return "no_orientation"
    stamp = _stamp_ns(msg.header)
    if stamp <= 0:
        return "no_stamp"
    return stamp, tuple(v / norm for v in wxyz)


def read_orientation(path, topic: Topic) -> tuple[np.ndarray, np.ndarray, Report]:
    """stamp ns (n,) and unit q w, x, y, z (n, 4) of an orientation topic, sorted by stamp, and the report."""
    report = Report(topic.name)
    stamps, qs = [], []
    for msg in _messages(path, topic, report):
        sample = orientation(msg)
        if isinstance(sample, str):
            if sample != "undecodable":
                report.skipped[sample] += 1
            continue
        stamps.append(sample[0])
        qs.append(sample[1])
    t = np.array(stamps, dtype=np.int64)
    q = np.array(qs, dtype=float).reshape(-1, 4)
    order = np.argsort(t, kind="stable")
    t, q = t[order], q[order]
    keep = np.r_[True, np.diff(t) > 0] if len(t) else np.zeros(0, bool)
    report.skipped["duplicate_stamp"] += int(np.count_nonzero(~keep))
    if not report.skipped["duplicate_stamp"]:
        del report.skipped["duplicate_stamp"]
    report.kept = int(np.count_nonzero(keep))
    return t[keep], q[keep], report


# -- matching by time (pure) ------------------------------------------------------------------------
def match_orientation(t_ns: np.ndarray, truth_t_ns: np.ndarray, truth_q: np.ndarray,
                      max_gap_ns: float | None = None) -> np.ndarray:
    """The truth at each time t_ns (n,): q w, x, y, z (n, 4), NaN where there is none close enough.

    truth_t_ns must increase. At a truth sample's own time, that sample; between two truth samples
    at most max_gap_ns apart (default MATCH_GAP median truth intervals), their slerp; elsewhere
    (before, after, or across a gap where the tracker lost the body) NaN.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    out = np.full((len(t), 4), np.nan)
    tt = np.asarray(truth_t_ns, dtype=np.int64)
    if len(tt) == 0 or len(t) == 0:
        return out
    if max_gap_ns is None:
        max_gap_ns = MATCH_GAP * float(np.median(np.diff(tt))) if len(tt) > 1 else 0.0
    hi = np.searchsorted(tt, t, side="left")  # first truth at or after t
    exact = (hi < len(tt)) & (tt[np.minimum(hi, len(tt) - 1)] == t)
    out[exact] = truth_q[hi[exact]]
    between = ~exact & (hi > 0) & (hi < len(tt))
    i1 = hi[between]
    i0 = i1 - 1
    span = (tt[i1] - tt[i0]).astype(float)
    close = span <= max_gap_ns
    rows = np.flatnonzero(between)[close]
    i0, i1 = i0[close], i1[close]
    alpha = (t[rows] - tt[i0]) / span[close]
    out[rows] = slerp(truth_q[i0], truth_q[i1], alpha)
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation (n, 4) between unit quaternions q0 and q1 (n, 4) at alpha (n,) in 0..1, the short way."""
    q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # q and -q are the same rotation: go the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    a = np.asarray(alpha, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        w0 = np.where(s > 1e-9, np.sin((1 - a) * theta) / s, 1 - a)
        w1 = np.where(s > 1e-9, np.sin(a * theta) / s, a)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)
