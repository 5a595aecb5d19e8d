"""Binary codec: a 12-byte header then packed little-endian records (docs/contract.md)."""

import struct

import numpy as np

from .messages import DTYPES, Kind

MAGIC = b"IMUB"
VERSION = 1
_HEAD = struct.Struct("<4sBBHI")  # magic, version, kind, record size, record count
HEADER_SIZE = _HEAD.size
# The fields every kind's records begin with: seq, t_sensor_ns, t_host_ns, flags (messages._HEADER).
_T_HOST, _T_HOST_AT = struct.Struct("<q"), HEADER_SIZE + 16  # the first record's t_host_ns, and where it is
_SEQ_FLAGS = struct.Struct("<Q16xI")
_COUNT = struct.Struct("<8xI")
# A payload no receiver accepts: larger ones are refused unread (a batch of a few seconds at kHz
# rates is far below; one huge payload must not stall a stage for seconds).
MAX_RECORDS = 65_536
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024  # binary payloads; JSON status reports and replies likewise


class CodecError(ValueError):
    """A payload that is not a valid imubus message of the expected kind."""


# Kind number -> (kind, dtype, most records per payload: MAX_RECORDS, or fewer if MAX_PAYLOAD_BYTES
# binds), looked up once per payload: at a sample per message, working them out again for each one
# costs more than packing the record.
_LAYOUT = {int(k): (k, DTYPES[k], min(MAX_RECORDS, (MAX_PAYLOAD_BYTES - HEADER_SIZE) // DTYPES[k].itemsize))
           for k in Kind}
# A payload of one zeroed record of each kind: the usual live message, made as a copy of it and told by its header.
_ONE = {int(k): _HEAD.pack(MAGIC, VERSION, k, DTYPES[k].itemsize, 1) + bytes(DTYPES[k].itemsize) for k in Kind}
_ONE_HEADER = {k: (one[:HEADER_SIZE], len(one)) for k, one in _ONE.items()}


def max_records(kind: Kind) -> int:
    """The most records of a kind one payload may carry (MAX_RECORDS, or fewer if MAX_PAYLOAD_BYTES binds)."""
    return _LAYOUT[Kind(kind)][2]


def encode(kind: Kind, records: np.ndarray) -> bytes:
    """Encode a batch of records (a 1-D array of the kind's dtype) into one payload (at most MAX_RECORDS)."""
    if kind not in _LAYOUT:
        raise ValueError(f"{kind!r} is not a message kind ({', '.join(k.name for k in Kind)})")
    kind, dtype, most = _LAYOUT[kind]
    records = np.asarray(records)
    if records.ndim != 1 or (records.dtype is not dtype and records.dtype != dtype):
        raise TypeError(f"expected a 1-D array of the {kind.name} dtype, got {records.dtype} ndim={records.ndim}")
    if len(records) > most:
        raise ValueError(f"{len(records)} {kind.name} records do not fit one payload (at most "
                         f"{most}): split the batch with encode_split")
    return _HEAD.pack(MAGIC, VERSION, kind, dtype.itemsize, len(records)) + records.tobytes()


def stamped(kind: Kind, records: bytes | memoryview, t_host_ns: int) -> bytearray:
    """A payload of a kind's records given as their bytes, every record's t_host_ns set to t_host_ns (ns): a
    source of samples computed ahead makes each message from bytes, without slicing and encoding arrays."""
    kind, dtype, most = _LAYOUT[kind] if kind in _LAYOUT else _LAYOUT[Kind(kind)]
    n, rest = divmod(len(records), dtype.itemsize)
    if rest or n > most:
        raise ValueError(f"{len(records)} bytes are not whole {kind.name} records that fit one payload")
    payload = bytearray(_HEAD.pack(MAGIC, VERSION, kind, dtype.itemsize, n))
    payload += records
    if n == 1:
        _T_HOST.pack_into(payload, _T_HOST_AT, t_host_ns)
    else:
        np.frombuffer(payload, dtype=dtype, offset=HEADER_SIZE)["t_host_ns"] = t_host_ns
    return payload


def new_payload(kind: Kind, n: int) -> bytearray:
    """A payload of n zeroed records of a kind, filled in place (its records() are writable) and sent as it is:
    a stage at a sample per message pays for every copy and every call."""
    if n == 1 and kind in _ONE:
        return bytearray(_ONE[kind])
    kind, dtype, most = _LAYOUT[kind] if kind in _LAYOUT else _LAYOUT[Kind(kind)]
    if n > most:
        raise ValueError(f"{n} {kind.name} records do not fit one payload (at most {most})")
    payload = bytearray(HEADER_SIZE + n * dtype.itemsize)
    _HEAD.pack_into(payload, 0, MAGIC, VERSION, kind, dtype.itemsize, n)
    return payload


def encode_split(kind: Kind, records: np.ndarray) -> list[bytes]:
    """Encode a batch of any size as as few payloads as the limits allow."""
    # Looked up directly: max_records' Kind(kind) costs as much as encoding one record.
    step = _LAYOUT[kind][2] if kind in _LAYOUT else max_records(kind)
    if len(records) <= step:
        return [encode(kind, records)]
    return [encode(kind, records[i:i + step]) for i in range(0, len(records), step)]


def _check(buf: memoryview, expected: Kind | None) -> tuple[Kind, np.dtype, int]:
    """(kind, dtype, record count) of a payload's header; CodecError for anything malformed."""
    if len(buf) < HEADER_SIZE:
        raise CodecError(f"payload of {len(buf)} bytes is shorter than the {HEADER_SIZE}-byte header")
    if len(buf) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"payload of {len(buf)} bytes is over the {MAX_PAYLOAD_BYTES}-byte limit")
    magic, version, kind, size, count = _HEAD.unpack_from(buf)
    if magic != MAGIC:
        raise CodecError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise CodecError(f"unsupported version {version}, this decoder reads version {VERSION}")
    if kind not in _LAYOUT:
        raise CodecError(f"unknown message kind {kind}")
    kind, dtype, most = _LAYOUT[kind]
    if expected is not None and kind != expected:
        raise CodecError(f"got a {kind.name} message where {Kind(expected).name} was expected")
    if size != dtype.itemsize:
        raise CodecError(f"{kind.name} record size {size} bytes, expected {dtype.itemsize}")
    if count > most:
        raise CodecError(f"{kind.name} payload of {count} records is over the {most}-record limit")
    if len(buf) != HEADER_SIZE + count * size:
        raise CodecError(f"{kind.name} payload of {len(buf)} bytes does not hold {count} records of {size} bytes")
    return kind, dtype, count


def decode(payload: bytes | bytearray | memoryview, expected: Kind | None = None) -> tuple[Kind, np.ndarray]:
    """Decode a payload into (kind, records); raise CodecError for anything malformed."""
    buf = memoryview(payload).cast("B")
    kind, dtype, count = _check(buf, expected)
    # A copy of the bytes (not of the records: see messages.copy), so the records outlive the Zenoh buffer
    # and are writable.
    return kind, np.frombuffer(bytearray(buf[HEADER_SIZE:]), dtype=dtype)


def check(payload: bytes | bytearray, expected: Kind) -> int:
    """The record count of a payload of the expected kind; CodecError for anything malformed. No array is made:
    a stage whose compiled code reads the payload itself pays for each array made per message."""
    one = _ONE_HEADER.get(expected)
    if one is not None and len(payload) == one[1] and payload[:HEADER_SIZE] == one[0]:
        return 1  # the usual live message: its whole header is that of a valid payload of one record
    return _check(payload, expected)[2]


def view(payload: bytes, expected: Kind | None = None) -> tuple[Kind, np.ndarray]:
    """decode() without the copy: the records are a view of payload (read-only for bytes)."""
    buf = memoryview(payload).cast("B")
    kind, dtype, count = _check(buf, expected)
    return kind, np.frombuffer(payload, dtype=dtype, offset=HEADER_SIZE)


def records(payload: bytes | bytearray) -> np.ndarray:
    """The records of a checked payload, or of one new_payload() made: view() without the check again."""
    return np.frombuffer(payload, dtype=_LAYOUT[payload[5]][1], offset=HEADER_SIZE)


def count(batch: np.ndarray | bytes | bytearray) -> int:
    """How many records: an array's length, or a checked payload's count (read from its header)."""
    return len(batch) if isinstance(batch, np.ndarray) else _COUNT.unpack_from(batch)[0]


def t_host_ns(batch: np.ndarray | bytes | bytearray) -> int | np.ndarray:
    """The host receive times (ns) of records, an array or a checked payload: an int for a payload of one,
    read without numpy (what a stage needs of a message of one sample, for less than a record view costs)."""
    if isinstance(batch, np.ndarray):
        return batch["t_host_ns"]
    return _T_HOST.unpack_from(batch, _T_HOST_AT)[0] if count(batch) == 1 else records(batch)["t_host_ns"]


def first_seq_and_flags(payload: bytes | bytearray) -> tuple[int, int]:
    """(seq, flags) of a checked payload's first record, read without numpy (see t_host_ns)."""
    return _SEQ_FLAGS.unpack_from(payload, HEADER_SIZE)


def decode_many(payloads: list, expected: Kind) -> tuple[np.ndarray, list[str]]:
    """The records of many payloads of one kind as one array, in order, and why each malformed one was skipped.

    One array for all: at kHz rates with a record per payload, an array per payload costs more than the
    header checks.
    """
    bodies, errors = [], []
    for payload in payloads:
        buf = memoryview(payload).cast("B")
        try:
            _check(buf, expected)
        except CodecError as e:
            errors.append(str(e))
            continue
        bodies.append(buf[HEADER_SIZE:])
    return np.frombuffer(bytearray().join(bodies), dtype=DTYPES[Kind(expected)]), errors  # writable, one copy


def payload_of(sample) -> bytes:
    """A Zenoh sample's payload as bytes, refused (CodecError) unread when over MAX_PAYLOAD_BYTES."""
    payload = sample.payload  # read once: each read makes a new ZBytes
    size = len(payload)
    if size > MAX_PAYLOAD_BYTES:
        raise CodecError(f"payload of {size} bytes on {sample.key_expr} is over the {MAX_PAYLOAD_BYTES}-byte limit")
    return payload.to_bytes()
