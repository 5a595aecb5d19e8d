"""imubus recordings: the bus's payloads in an MCAP file, byte for byte, and reading them back.

docs/recording.md is the format. In short, one channel per Zenoh key (topic = the key):
imubus binary payloads with message encoding "imubus" and a schema "imubus/v<version>/<KIND>"
(encoding "imubus-contract", data: the record layout as JSON); status reports and calibration
replies with message encoding "json"; and, for ROS 2 tools, sensor_msgs/msg/Imu mirrors in CDR
on /<device>/calibrated and /<device>/attitude/<algorithm>; any other payload as it is, its message
encoding the Zenoh encoding it came with. Log time is the recorder's arrival time, publish time the
payload's first t_host_ns (ns since the Unix epoch).

The reader streams the file from its start, so a file whose writer was killed (no summary, a
torn last chunk) reads up to its last complete chunk, and says so.
"""

import functools
import json
import re
import struct
import time
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Header, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer as McapWriter

from . import codec, keys, ros2
from .codec import HEADER_SIZE, VERSION
from .messages import DTYPES, Kind

IMUBUS_ENCODING = "imubus"  # message encoding of the binary payloads
SCHEMA_ENCODING = "imubus-contract"
JSON = "json"
CDR = "cdr"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
FLUSH_S = 0.5  # a chunk is closed and written at least this often: what a crash can lose
CHUNK_BYTES = 1 << 20  # ... or when it holds this much
_MATCH_SAMPLES = 1 << 15  # calibrated samples kept per device to fill the rates of the attitude mirrors (4 s at 8 kHz)
_NO_SEQ = np.iinfo(np.uint64).max  # an empty slot of that store
_IMU_SCHEMA = ros2.IMU_MSGDEF.encode()


def schema_name(kind: Kind) -> str:
    """The schema of a kind's channel, naming the contract version: imubus/v1/RAW."""
    return f"imubus/v{VERSION}/{Kind(kind).name}"


def ros2_name(name: str) -> str:
    """A key chunk as a ROS 2 topic token: characters ROS 2 refuses ('-', '.') become '_'."""
    token = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", name))
    return "_" + token if token[:1].isdigit() else token  # a ROS 2 token must not begin with a digit


def mirror_topic(device: str, algorithm: str | None = None) -> str:
    """The ROS 2 topic of a device's calibrated samples, or of one algorithm's attitude."""
    base = f"/{ros2_name(device)}"
    return f"{base}/calibrated" if algorithm is None else f"{base}/attitude/{ros2_name(algorithm)}"


def _layout(kind: Kind) -> bytes:
    """The record layout of a kind as JSON: numpy's dtype description, little-endian, packed."""
    return json.dumps({"contract_version": VERSION, "kind": Kind(kind).name, "header_bytes": HEADER_SIZE,
                       "record": DTYPES[kind].descr}).encode()


class RecordingWriter:
    """Writes payloads as they arrive; closes a chunk at least every flush_s, so a crash loses little.

    Not thread-safe: one thread adds (the recorder's writer thread).
    """

    def __init__(self, path, compression: str = "zstd", ros2_mirrors: bool = True, flush_s: float = FLUSH_S,
                 library: str = "imubus", follows: "RecordingWriter | None" = None):
        """follows: the writer of the previous file of a split recording, whose state carries over."""
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression {compression!r}: choose from {', '.join(COMPRESSIONS)}")
        self.path = str(path)
        self._file = open(self.path, "wb")
        self._mcap = McapWriter(self._file, chunk_size=CHUNK_BYTES, compression=COMPRESSIONS[compression])
        self._mcap.start(profile="", library=library)
        self._bulk = _Bulk.of(self._mcap)
        self.ros2_mirrors = ros2_mirrors
        self.flush_s = flush_s
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}  # (topic, message encoding) -> channel id
        self._binary: dict[tuple[str, Kind], int] = {}  # (key, kind) -> channel id: the per-payload fast path
        # Recent calibrated samples of each device, for the attitude mirrors; a split file goes on with its
        # predecessor's, so the attitude just after the split still finds its rates.
        self._calibrated: dict[str, _Recent] = follows._calibrated if follows else {}
        self._last_flush = time.monotonic()
        self._pending = False  # messages added since the last flush
        self._size = 0
        self.messages = 0
        self.first_log_ns: int | None = None
        self.last_log_ns: int | None = None

    # -- channels -----------------------------------------------------------------------------------
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._mcap.register_schema(name, encoding, data)
        return self._schemas[name]

    def _channel(self, topic: str, encoding: str, schema_id: int = 0, metadata: dict | None = None) -> int:
        if (topic, encoding) not in self._channels:
            self._channels[topic, encoding] = self._mcap.register_channel(topic, encoding, schema_id, metadata or {})
        return self._channels[topic, encoding]

    def _binary_channel(self, key: str, kind: Kind) -> int:
        channel = self._binary.get((key, kind))
        if channel is None:
            schema = self._schema(schema_name(kind), SCHEMA_ENCODING, _layout(kind))
            channel = self._binary[key, kind] = self._channel(
                key, IMUBUS_ENCODING, schema, {"contract_version": str(VERSION), "kind": kind.name})
        return channel

    @property
    def channels(self) -> int:
        """Channels in the file so far (the ROS 2 mirrors included)."""
        return len(self._channels)

    # -- writing ------------------------------------------------------------------------------------
    def add(self, key: str, payload: bytes, log_time_ns: int, is_json: bool = False) -> np.ndarray | None:
        """One Zenoh payload on `key`, stored as it is; binary ones also get their ROS 2 mirrors.

        Returns the records of a binary payload (None for JSON); CodecError if it is not a valid one.
        """
        if is_json:
            self._put(self._channel(key, JSON), log_time_ns, payload, log_time_ns)
            return None
        kind, records = codec.decode(payload)  # refuses what is not a valid payload (CodecError)
        publish = int(records["t_host_ns"][0]) if len(records) else log_time_ns
        self._put(self._binary_channel(key, kind), log_time_ns, payload, publish)
        if self.ros2_mirrors and len(records):
            self._mirror(key, kind, records, log_time_ns)
        return records

    def add_other(self, key: str, payload: bytes, log_time_ns: int, encoding: str) -> None:
        """A payload that is neither JSON nor imubus binary, stored as it is under its Zenoh encoding."""
        self._put(self._channel(key, encoding or "zenoh/bytes"), log_time_ns, payload, log_time_ns)

    def _put(self, channel: int, log_time_ns: int, data: bytes, publish_ns: int) -> None:
        self._mcap.add_message(channel, log_time=log_time_ns, data=data, publish_time=publish_ns,
                               sequence=self.messages & 0xFFFF_FFFF)  # a u32 in MCAP: it wraps
        self._added(1, log_time_ns)

    def _put_rows(self, channel: int, log_time_ns: int, rows: np.ndarray, publish_ns: np.ndarray) -> None:
        """One message per row of a structured array (its bytes the message's data), all at once."""
        if self._bulk is None:
            raw, size = rows.tobytes(), rows.dtype.itemsize
            for i, publish in enumerate(publish_ns.tolist()):
                self._put(channel, log_time_ns, raw[i * size:(i + 1) * size], publish)
            return
        self._bulk.add(channel, log_time_ns, rows, publish_ns, self.messages)
        self._added(len(rows), log_time_ns)

    def _added(self, n: int, log_time_ns: int) -> None:
        self.messages += n
        self.first_log_ns = log_time_ns if self.first_log_ns is None else self.first_log_ns
        self.last_log_ns = log_time_ns
        self._pending = True
        self.flush_if_due()

    def _mirror(self, key: str, kind: Kind, records: np.ndarray, log_time_ns: int) -> None:
        """sensor_msgs/msg/Imu messages for calibrated and attitude records (one per sample)."""
        try:
            device, _, algorithm = keys.parse(key)
        except ValueError:
            return  # an imubus payload on a key outside the imubus tree: no device to name it by
        if kind == Kind.CALIBRATED:
            topic, gyro, acc, q = mirror_topic(device), records["gyro"], records["acc"], None
            if device not in self._calibrated:
                self._calibrated[device] = _Recent()
            self._calibrated[device].keep(records)
        elif kind == Kind.ATTITUDE and algorithm is not None:
            topic, q = mirror_topic(device, algorithm), records["q"]
            recent = self._calibrated.get(device)
            # Without the calibrated samples of these seqs (not recorded, or long gone): rates unknown.
            gyro, acc = recent.find(records["seq"]) if recent else (None, None)
        else:
            return
        channel = self._channel(topic, CDR, self._schema(ros2.IMU, "ros2msg", _IMU_SCHEMA))
        stamps = records["t_host_ns"]
        self._put_rows(channel, log_time_ns, ros2.imu_rows(device, stamps, gyro, acc, q), stamps)

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the operating system."""
        self._mcap.flush()
        self._last_flush = time.monotonic()
        self._pending = False

    def flush_if_due(self) -> None:
        """flush() if messages have waited flush_s; call it while idle too, so a pause loses nothing."""
        if self._pending and time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def close(self) -> None:
        """Write the summary and close the file (closed also when writing fails: OSError)."""
        try:
            self._mcap.finish()
        finally:
            try:
                self._size = self._file.tell()
            except (OSError, ValueError):
                pass  # what a failed write left: the file is closed all the same
            self._file.close()

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far."""
        return self._size if self._file.closed else self._file.tell()


class _Bulk:
    """Adds many messages of one channel to the mcap Writer's chunk at once: what Writer.add_message
    does, vectorised.

    Why: the ROS 2 mirrors are one message per sample, and mcap's per-message Python (about 10 µs)
    would make them most of the recorder's work at kHz rates. This reaches into the Writer's private
    chunk builder and statistics; of() returns None when they are not there (another mcap version),
    and the writer falls back to add_message. The files are byte-identical either way (tested).
    """

    def __init__(self, writer: McapWriter):
        self.chunk = writer._Writer__chunk_builder
        self.stats = writer._Writer__statistics
        self.maybe_finalize = writer._Writer__maybe_finalize_chunk
        self.chunk_size = writer._Writer__chunk_size

    @classmethod
    def of(cls, writer: McapWriter) -> "_Bulk | None":
        """The bulk path into this writer, or None where its internals are not the expected ones."""
        try:
            bulk = cls(writer)
            if not (hasattr(bulk.chunk, "record_writer") and hasattr(bulk.chunk, "message_indices")
                    and hasattr(bulk.stats, "channel_message_counts")):
                return None
            return bulk
        except AttributeError:
            return None

    @staticmethod
    @functools.lru_cache(maxsize=64)
    def _dtype(size: int) -> np.dtype:
        """A Message record (opcode, length, channel_id, sequence, log_time, publish_time, data)."""
        return np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
                         ("log_time", "<u8"), ("publish_time", "<u8"), ("data", f"V{size}")])

    def add(self, channel: int, log_time_ns: int, rows: np.ndarray, publish_ns: np.ndarray, sequence: int) -> None:
        """Messages of `channel` whose data are the rows, sequence numbers from `sequence` on."""
        n, size = len(rows), rows.dtype.itemsize
        if n == 0:
            return
        records = np.empty(n, dtype=self._dtype(size))
        records["opcode"] = Opcode.MESSAGE
        records["length"] = records.dtype.itemsize - 9  # the record after its opcode and length
        records["channel_id"] = channel
        records["sequence"] = (np.arange(sequence, sequence + n, dtype=np.uint64) & 0xFFFF_FFFF).astype(np.uint32)
        records["log_time"] = log_time_ns
        records["publish_time"] = publish_ns
        records["data"] = np.ascontiguousarray(rows).view(f"V{size}")
        step = records.dtype.itemsize
        done = 0
        while done < n:
            # As add_message does, the message that takes the chunk past its size closes it.
            room = self.chunk_size - self.chunk.record_writer.count
            take = min(n - done, room // step + 1 if room >= 0 else 1)
            self._append(channel, log_time_ns, records[done:done + take], step)
            done += take
            self.maybe_finalize()

    def _append(self, channel: int, log_time_ns: int, records: np.ndarray, step: int) -> None:
        """What Writer.add_message and ChunkBuilder.add_message do to their state, for all records at once."""
        n, chunk, stats = len(records), self.chunk, self.stats
        start = chunk.record_writer.count
        if stats.message_count == 0:
            stats.message_start_time = log_time_ns
        stats.message_start_time = min(log_time_ns, stats.message_start_time)
        stats.message_end_time = max(log_time_ns, stats.message_end_time)
        stats.channel_message_counts[channel] += n
        stats.message_count += n
        chunk.message_start_time = log_time_ns if chunk.num_messages == 0 else min(chunk.message_start_time,
                                                                                   log_time_ns)
        chunk.message_end_time = max(chunk.message_end_time, log_time_ns)
        if not chunk.message_indices.get(channel):
            chunk.message_indices[channel] = _BlockIndex(channel_id=channel, records=[])
        chunk.message_indices[channel].records.extend(zip([log_time_ns] * n, range(start, start + n * step, step)))
        chunk.num_messages += n
        chunk.record_writer.write(records.tobytes())


class _BlockIndex(MessageIndex):
    """A chunk's message index of one channel, written in one piece rather than per message."""

    def write(self, stream) -> None:
        pairs = np.asarray(self.records, dtype="<u8").reshape(-1)  # (log_time, offset) per message
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(pairs.nbytes)
        stream.write(pairs.tobytes())
        stream.finish_record()


class _Recent:
    """The rates and accelerations of a device's last _MATCH_SAMPLES calibrated samples, by seq."""

    def __init__(self):
        self.seq = np.full(_MATCH_SAMPLES, _NO_SEQ, dtype=np.uint64)
        self.gyro = np.zeros((_MATCH_SAMPLES, 3))
        self.acc = np.zeros((_MATCH_SAMPLES, 3))

    def keep(self, records: np.ndarray) -> None:
        """Store a calibrated batch (a later sample of the same slot replaces an older one)."""
        slot = records["seq"] % _MATCH_SAMPLES
        self.seq[slot], self.gyro[slot], self.acc[slot] = records["seq"], records["gyro"], records["acc"]

    def find(self, seq: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(gyro, acc) of these seqs, or (None, None) unless every one of them is stored."""
        slot = seq % _MATCH_SAMPLES
        if not np.array_equal(self.seq[slot], seq):
            return None, None
        return self.gyro[slot], self.acc[slot]


# -- reading ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Entry:
    """One message of a recording."""

    topic: str
    encoding: str  # the channel's message encoding: imubus, json, cdr, ...
    schema: str  # the schema's name ('' without one)
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class Reading:
    """What a read found: the channels and schemas seen, and whether the file ended early."""

    path: str
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    complete: bool = False  # the file ended with its footer
    problem: str = ""  # why it ended early ('' when complete)
    messages: int = 0
    library: str = ""  # the writer that made the file, from its header


def read(path, reading: Reading | None = None) -> Iterator[Entry]:
    """Every message of an MCAP file in file order; pass a Reading to learn how the read ended.

    A truncated or damaged tail ends the iteration (reading.problem says where and why) instead
    of raising, so what was written before it is kept.
    """
    reading = reading if reading is not None else Reading(str(path))
    try:
        stream = open(path, "rb")
    except OSError as e:
        raise McapError(f"{path}: cannot open: {e.strerror}") from None
    with stream:
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Message):
                    channel = reading.channels.get(record.channel_id)
                    if channel is None:
                        continue  # a message before its channel: not a file this reader wrote
                    schema = reading.schemas.get(channel.schema_id)
                    reading.messages += 1
                    yield Entry(channel.topic, channel.message_encoding, schema.name if schema else "",
                                record.log_time, record.publish_time, record.data)
                elif isinstance(record, Channel):
                    reading.channels[record.id] = record
                elif isinstance(record, Schema):
                    reading.schemas[record.id] = record
                elif isinstance(record, Header):
                    reading.library = record.library
            reading.complete = True
        except Exception as e:  # a torn or damaged file can fail anywhere inside the mcap reader
            if reading.messages == 0 and not reading.channels and not _is_mcap(path):
                raise McapError(f"{path}: not an MCAP file") from None
            if isinstance(e, (EndOfFile, struct.error)):  # a record cut short by the end of the file
                reading.problem = (f"the file ends early, after {reading.messages} messages: its recorder did "
                                   "not finish it (killed, or the disk was full); everything before was read")
            else:
                reading.problem = f"damaged after {reading.messages} messages ({type(e).__name__}: {e})"


def _is_mcap(path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == b"\x89MCAP0\r\n"


def decode(entry: Entry) -> tuple[Kind, np.ndarray]:
    """The records of an imubus binary entry (CodecError if it is not one)."""
    return codec.decode(entry.data)
