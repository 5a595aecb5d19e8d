"""imubus recordings: the bus's payloads in an MCAP file, byte for byte, and reading them back.

docs/recording.md is the format. In short, one channel per Zenoh key (topic = the key):
imubus binary payloads with message encoding "imubus" and a schema "imubus/v<version>/<KIND>"
(encoding "imubus-contract", data: the record layout as JSON); status reports and calibration
replies with message encoding "json"; and, for ROS 2 tools, sensor_msgs/msg/Imu mirrors in CDR
on /<device>/calibrated and /<device>/attitude/<algorithm>. Log time is the recorder's arrival
time, publish time the payload's first t_host_ns (ns since the Unix epoch).

The reader streams the file from its start, so a file whose writer was killed (no summary, a
torn last chunk) reads up to its last complete chunk, and says so.
"""

import json
import struct
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Schema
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
_MATCH_SAMPLES = 20_000  # calibrated samples kept to fill the rates of the attitude mirrors


def schema_name(kind: Kind) -> str:
    """The schema of a kind's channel, naming the contract version: imubus/v1/RAW."""
    return f"imubus/v{VERSION}/{Kind(kind).name}"


def _layout(kind: Kind) -> bytes:
    """The record layout of a kind as JSON: numpy's dtype description, little-endian, packed."""
    return json.dumps({"contract_version": VERSION, "kind": Kind(kind).name, "header_bytes": HEADER_SIZE,
                       "record": DTYPES[kind].descr}).encode()


class RecordingWriter:
    """Writes payloads as they arrive; closes a chunk at least every flush_s, so a crash loses little.

    Not thread-safe: one thread adds (the recorder's writer thread).
    """

    def __init__(self, path, compression: str = "zstd", ros2_mirrors: bool = True, flush_s: float = FLUSH_S,
                 library: str = "imubus"):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression {compression!r}: choose from {', '.join(COMPRESSIONS)}")
        self.path = str(path)
        self._file = open(self.path, "wb")
        self._mcap = McapWriter(self._file, chunk_size=CHUNK_BYTES, compression=COMPRESSIONS[compression])
        self._mcap.start(profile="", library=library)
        self.ros2_mirrors = ros2_mirrors
        self.flush_s = flush_s
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._calibrated: OrderedDict[int, tuple] = OrderedDict()  # seq -> (gyro, acc) for the mirrors
        self._last_flush = time.monotonic()
        self.messages = 0
        self.first_log_ns: int | None = None
        self.last_log_ns: int | None = None

    # -- channels -----------------------------------------------------------------------------------
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._mcap.register_schema(name, encoding, data)
        return self._schemas[name]

    def _channel(self, topic: str, encoding: str, schema_id: int = 0, metadata: dict | None = None) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._mcap.register_channel(topic, encoding, schema_id, metadata or {})
        return self._channels[topic]

    # -- writing ------------------------------------------------------------------------------------
    def add(self, key: str, payload: bytes, log_time_ns: int, is_json: bool = False) -> None:
        """One Zenoh payload on `key`, stored as it is; binary ones also get their ROS 2 mirrors."""
        if is_json:
            channel = self._channel(key, JSON)
            publish = log_time_ns
        else:
            kind, records = codec.decode(payload)  # refuses what is not a valid payload (CodecError)
            channel = self._channel(key, IMUBUS_ENCODING, self._schema(schema_name(kind), SCHEMA_ENCODING,
                                                                         _layout(kind)),
                                    {"contract_version": str(VERSION), "kind": kind.name})
            publish = int(records["t_host_ns"][0]) if len(records) else log_time_ns
            if self.ros2_mirrors and len(records):
                self._mirror(key, kind, records, log_time_ns)
        self._put(channel, log_time_ns, payload, publish)

    def _put(self, channel: int, log_time_ns: int, data: bytes, publish_ns: int) -> None:
        self._mcap.add_message(channel, log_time=log_time_ns, data=data, publish_time=publish_ns,
                               sequence=self.messages)
        self.messages += 1
        self.first_log_ns = log_time_ns if self.first_log_ns is None else self.first_log_ns
        self.last_log_ns = log_time_ns
        if time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def _mirror(self, key: str, kind: Kind, records: np.ndarray, log_time_ns: int) -> None:
        """sensor_msgs/msg/Imu messages for calibrated and attitude records (one per sample)."""
        device, _, algorithm = keys.parse(key)
        if kind == Kind.CALIBRATED:
            topic, gyro, acc, q = f"/{device}/calibrated", records["gyro"], records["acc"], None
            for s, g, a in zip(records["seq"].tolist(), gyro, acc):
                self._calibrated[s] = (g, a)
            while len(self._calibrated) > _MATCH_SAMPLES:
                self._calibrated.popitem(last=False)
        elif kind == Kind.ATTITUDE:
            topic, q = f"/{device}/attitude/{algorithm}", records["q"]
            matched = [self._calibrated.get(s) for s in records["seq"].tolist()]
            if all(m is not None for m in matched):
                gyro, acc = np.array([m[0] for m in matched]), np.array([m[1] for m in matched])
            else:
                gyro = acc = None  # the calibrated samples were not recorded: rates unknown
        else:
            return
        channel = self._channel(topic, CDR, self._schema(ros2.IMU, "ros2msg", ros2.IMU_MSGDEF.encode()))
        stamps = records["t_host_ns"]
        for stamp, msg in zip(stamps.tolist(), ros2.encode_imu(device, stamps, gyro, acc, q)):
            self._put(channel, log_time_ns, msg, stamp)

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the operating system."""
        self._mcap.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and close the file."""
        try:
            self._mcap.finish()
        finally:
            self._file.close()

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far."""
        return self._file.tell()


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
