"""Binary codec: a 12-byte header then packed little-endian records (docs/contract.md)."""

import struct

import numpy as np

from .messages import DTYPES, Kind

MAGIC = b"IMUB"
VERSION = 1
_HEAD = struct.Struct("<4sBBHI")  # magic, version, kind, record size, record count
HEADER_SIZE = _HEAD.size


class CodecError(ValueError):
    """A payload that is not a valid imubus message of the expected kind."""


def encode(kind: Kind, records: np.ndarray) -> bytes:
    """Encode a batch of records (a 1-D array of the kind's dtype) into one payload."""
    kind = Kind(kind)
    dtype = DTYPES[kind]
    records = np.asarray(records)
    if records.dtype != dtype or records.ndim != 1:
        raise TypeError(f"expected a 1-D array of the {kind.name} dtype, got {records.dtype} ndim={records.ndim}")
    return _HEAD.pack(MAGIC, VERSION, kind, dtype.itemsize, len(records)) + records.tobytes()


def decode(payload: bytes | bytearray | memoryview, expected: Kind | None = None) -> tuple[Kind, np.ndarray]:
    """Decode a payload into (kind, records); raise CodecError for anything malformed."""
    buf = memoryview(payload).cast("B")
    if len(buf) < HEADER_SIZE:
        raise CodecError(f"payload of {len(buf)} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, version, kind, size, count = _HEAD.unpack_from(buf)
    if magic != MAGIC:
        raise CodecError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise CodecError(f"unsupported version {version}, this decoder reads version {VERSION}")
    try:
        kind = Kind(kind)
    except ValueError:
        raise CodecError(f"unknown message kind {kind}") from None
    if expected is not None and kind != expected:
        raise CodecError(f"got a {kind.name} message where {Kind(expected).name} was expected")
    dtype = DTYPES[kind]
    if size != dtype.itemsize:
        raise CodecError(f"{kind.name} record size {size} bytes, expected {dtype.itemsize}")
    if len(buf) != HEADER_SIZE + count * size:
        raise CodecError(f"{kind.name} payload of {len(buf)} bytes does not hold {count} records of {size} bytes")
    # A copy, so the records outlive the Zenoh buffer and are writable.
    return kind, np.frombuffer(buf, dtype=dtype, count=count, offset=HEADER_SIZE).copy()
