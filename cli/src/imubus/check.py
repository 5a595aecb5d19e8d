"""The contract checker behind `imubus check`: payloads of one or more streams against docs/contract.md (pure, no I/O).

Feed it (key, payload bytes) in arrival order; it keeps, per key, the last seq and times, and
counts each kind of violation with the first offending seq (or payload, where no record can be
read). Violations never cascade: a non-finite q counts as `nonfinite`, not also as not unit.
"""

import struct
from dataclasses import dataclass, field

import numpy as np

from imubus_contract import codec, frames, keys, messages
from imubus_contract.messages import GYRO_Z_ABSENT, RESTART, Kind

UNIT_TOL = 1e-6  # |norm - 1| allowed for q, rest and up: float64 normalisation leaves ~1e-16
ANGLE_TOL_RAD = 1e-6  # rest vs up(q), and the derived angles vs rest
KEY_KINDS = {"raw": Kind.RAW, "calibrated": Kind.CALIBRATED, "attitude": Kind.ATTITUDE, "truth": Kind.TRUTH}
DOCUMENTED_FLAGS = sum(messages.FLAG_NAMES)  # bits 0..10
# The bits docs/contract.md documents for attitude only.
ATTITUDE_ONLY_FLAGS = (messages.ACC_IGNORED | messages.GYRO_SKIPPED | messages.HAS_BIAS | messages.INPUT_REJECTED
                       | messages.ACC_DISTURBED)
_HEAD = struct.Struct("<4sBBHI")

# Each kind of violation: name -> what it means (one line).
VIOLATIONS = {
    "key": "not a data key of the contract (imu/<device>/raw, calibrated, attitude/<algorithm> or truth)",
    "too_large": f"payload over {codec.MAX_PAYLOAD_BYTES} bytes",
    "short": f"payload shorter than the {codec.HEADER_SIZE}-byte header",
    "magic": "magic is not IMUB",
    "version": f"contract version is not {codec.VERSION}",
    "kind": "kind unknown, or not the one the key carries",
    "record_size": "record size is not the kind's (52, 80, 164, 84)",
    "length": "length is not 12 + count x record size (or count over the record limit)",
    "seq_repeated": "the same seq as the sample before",
    "seq_backwards": "seq went back without RESTART",
    "t_sensor_not_increasing": "t_sensor_ns did not increase, without RESTART",
    "t_host_backwards": "t_host_ns went back, without RESTART",
    "nonfinite": "a NaN or infinite value",
    "q_not_unit": f"|q| differs from 1 by more than {UNIT_TOL:g}",
    "up_not_unit": f"|rest| (|up| for truth) differs from 1 by more than {UNIT_TOL:g}",
    "unknown_flags": "flag bits outside the documented set (bits 0..10)",
    "attitude_flags": "attitude-only flag bits (5-8, 10) on a stream that is not attitude",
    "gyro_z_absent": "GYRO_Z_ABSENT set but the Z gyro (gyro[2], counts[5]) is not 0",
    "rest_vs_q": f"rest (up for truth) is not R(q)^T [0, 0, 1] within {ANGLE_TOL_RAD:g} rad",
    "angles_vs_rest": f"axz, ayz, axr, ayr, azr, roll or pitch is not the contract's function of rest "
                      f"within {ANGLE_TOL_RAD:g} rad",
}


@dataclass
class Found:
    """One kind of violation on one key: how many samples (or payloads), and where it first showed."""

    count: int = 0
    first_seq: int | None = None
    first_payload: int | None = None  # 1-based, for violations of the payload itself


@dataclass
class Stream:
    """What has been seen on one key."""

    payloads: int = 0
    samples: int = 0
    missing: int = 0  # samples skipped in seq (holes), not a violation: the checker's own losses look alike
    restarts: int = 0
    last: tuple[int, int, int] | None = None  # seq, t_sensor_ns, t_host_ns of the last sample
    found: dict[str, Found] = field(default_factory=dict)


class Checker:
    """Checks payloads against the contract; see VIOLATIONS for what it counts."""

    def __init__(self):
        self.streams: dict[str, Stream] = {}

    @property
    def ok(self) -> bool:
        """No violation on any key (and at least one payload seen)."""
        return bool(self.streams) and not any(s.found for s in self.streams.values())

    def feed(self, key: str, payload: bytes) -> None:
        """Check one payload received on key."""
        stream = self.streams.setdefault(key, Stream())
        stream.payloads += 1
        batch = self._records(key, stream, payload)
        if batch is not None and len(batch):
            self._check_records(stream, batch)

    def oversized(self, key: str) -> None:
        """A payload on key too large to be read (over codec.MAX_PAYLOAD_BYTES): only its size was seen."""
        stream = self.streams.setdefault(key, Stream())
        stream.payloads += 1
        self._payload_violation(stream, "too_large")

    def _payload_violation(self, stream: Stream, name: str) -> None:
        found = stream.found.setdefault(name, Found())
        found.count += 1
        if found.first_payload is None:
            found.first_payload = stream.payloads

    def _records(self, key: str, stream: Stream, payload: bytes) -> np.ndarray | None:
        """The payload's records, or None after counting why they cannot be read."""
        try:
            _, kind_name, name = keys.parse(key)
        except ValueError:
            kind_name = name = None
        expected = KEY_KINDS.get(kind_name)
        if expected is None or (expected == Kind.ATTITUDE) != (name is not None):
            self._payload_violation(stream, "key")
        size = len(payload)
        if size > codec.MAX_PAYLOAD_BYTES:
            self._payload_violation(stream, "too_large")
            return None
        if size < codec.HEADER_SIZE:
            self._payload_violation(stream, "short")
            return None
        magic, version, kind, record_size, count = _HEAD.unpack_from(payload)
        bad = [n for n, failed in (("magic", magic != codec.MAGIC), ("version", version != codec.VERSION),
                                   ("kind", kind not in KEY_KINDS.values() or (expected and kind != expected)))
               if failed]
        if kind in messages.DTYPES and record_size != messages.DTYPES[kind].itemsize:
            bad.append("record_size")
        elif not bad and (count > codec.max_records(kind) or size != codec.HEADER_SIZE + count * record_size):
            bad.append("length")
        for n in bad:
            self._payload_violation(stream, n)
        if bad:
            return None
        return np.frombuffer(payload, dtype=messages.DTYPES[Kind(kind)], count=count, offset=codec.HEADER_SIZE)

    def _check_records(self, stream: Stream, batch: np.ndarray) -> None:
        """The per-sample checks of one decoded batch."""
        seq = batch["seq"].astype(np.uint64)
        kind = _kind_of(batch)
        masks = dict(_order(stream, batch))
        masks.update(_values(kind, batch))
        for name, mask in masks.items():
            hits = np.flatnonzero(mask)
            if len(hits):
                found = stream.found.setdefault(name, Found())
                found.count += len(hits)
                if found.first_seq is None:
                    found.first_seq = int(seq[hits[0]])
        stream.samples += len(batch)
        stream.last = (int(seq[-1]), int(batch["t_sensor_ns"][-1]), int(batch["t_host_ns"][-1]))

    def lines(self) -> list[str]:
        """One line per kind of violation per key, then one summary line per key."""
        out = []
        for key in sorted(self.streams):
            s = self.streams[key]
            for name in VIOLATIONS:
                f = s.found.get(name)
                if f is None:
                    continue
                where = f"first at seq {f.first_seq}" if f.first_seq is not None else f"first in payload {f.first_payload}"
                unit = "payload" if f.first_seq is None else "sample"
                out.append(f"{key}: {name}: {_plural(f.count, unit)}, {where}: {VIOLATIONS[name]}")
        for key in sorted(self.streams):
            s = self.streams[key]
            notes = [f"{s.missing} missing in seq"] if s.missing else []
            notes += [_plural(s.restarts, "restart")] if s.restarts else []
            verdict = f"{len(s.found)} kind{'' if len(s.found) == 1 else 's'} of violation" if s.found else "OK"
            out.append(f"{key}: {_plural(s.samples, 'sample')} in {_plural(s.payloads, 'payload')}"
                       f"{' (' + ', '.join(notes) + ')' if notes else ''}: {verdict}")
        return out


def _kind_of(batch: np.ndarray) -> Kind:
    return next(k for k, dtype in messages.DTYPES.items() if dtype == batch.dtype)


def _previous(values: np.ndarray, last) -> np.ndarray:
    """Each sample's predecessor value (for the first, the last batch's, else itself)."""
    prev = np.empty_like(values)
    prev[1:] = values[:-1]
    prev[0] = values[0] if last is None else last
    return prev


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _order(stream: Stream, batch: np.ndarray):
    """seq and time order against the previous sample; a RESTART sample may begin them again."""
    restart = (batch["flags"] & RESTART) != 0
    first = np.zeros(len(batch), bool)
    if stream.last is None:
        first[0] = True  # the first sample seen has nothing to follow
    judged = ~restart & ~first
    last = stream.last or (None, None, None)
    seq = batch["seq"].astype(np.uint64)
    prev_seq = _previous(seq, last[0])
    forward = seq > prev_seq
    step = np.where(forward, seq - prev_seq, 0).astype(np.uint64)
    stream.missing += int((step[judged & (step > 1)] - 1).sum())
    stream.restarts += int(np.count_nonzero(restart & ~first))
    t_sensor, t_host = batch["t_sensor_ns"].astype(np.int64), batch["t_host_ns"].astype(np.int64)
    yield "seq_repeated", judged & (seq == prev_seq)
    yield "seq_backwards", judged & (seq < prev_seq)
    yield "t_sensor_not_increasing", judged & (t_sensor <= _previous(t_sensor, last[1]))
    yield "t_host_backwards", judged & (t_host < _previous(t_host, last[2]))


def _unit(v: np.ndarray) -> np.ndarray:
    """Rows of v whose norm is off 1 by more than UNIT_TOL (False for non-finite rows: counted elsewhere)."""
    with np.errstate(invalid="ignore"):
        norm = np.linalg.norm(v, axis=1)
        return np.isfinite(norm) & (np.abs(norm - 1) > UNIT_TOL)


def _off(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a and b differ by more than ANGLE_TOL_RAD (False where either is not finite)."""
    with np.errstate(invalid="ignore"):
        return np.abs(a - b) > ANGLE_TOL_RAD


def _values(kind: Kind, batch: np.ndarray):
    """The value checks of one kind of record: finite, unit, flags, consistency."""
    flags = batch["flags"].astype(np.uint64)
    yield "unknown_flags", (flags & ~np.uint64(DOCUMENTED_FLAGS)) != 0
    if kind != Kind.ATTITUDE:
        yield "attitude_flags", (flags & np.uint64(ATTITUDE_ONLY_FLAGS)) != 0
    z_absent = (flags & np.uint64(GYRO_Z_ABSENT)) != 0
    if kind == Kind.RAW:
        yield "gyro_z_absent", z_absent & (batch["counts"][:, 5] != 0)
        return
    floats = [n for n in batch.dtype.names if batch.dtype[n].base.kind == "f"]
    finite = np.ones(len(batch), bool)
    for n in floats:
        finite &= np.isfinite(batch[n]).reshape(len(batch), -1).all(axis=1)
    yield "nonfinite", ~finite
    if kind == Kind.CALIBRATED:
        yield "gyro_z_absent", z_absent & (batch["gyro"][:, 2] != 0)
        return
    up = batch["rest"] if kind == Kind.ATTITUDE else batch["up"]
    q = batch["q"]
    up_off = _unit(up)
    yield "q_not_unit", _unit(q)
    yield "up_not_unit", up_off
    with np.errstate(invalid="ignore", divide="ignore"):
        expected = frames.up_from_quat(q)
        yield "rest_vs_q", _off(frames.angle_between(up, expected), 0.0)
        if kind == Kind.ATTITUDE:
            rx, ry, rz = (np.clip(up[:, i], -1.0, 1.0) for i in range(3))
            roll, pitch = frames.roll_pitch_from_up(up)
            derived = {"axz": np.arctan2(up[:, 0], up[:, 2]), "ayz": np.arctan2(up[:, 1], up[:, 2]),
                       "axr": np.arccos(rx), "ayr": np.arccos(ry), "azr": np.arccos(rz), "roll": roll, "pitch": pitch}
            off = np.zeros(len(batch), bool)
            for n, value in derived.items():
                off |= _off(_wrap(batch[n] - value), 0.0)
            yield "angles_vs_rest", off & ~up_off  # angles of a rest not unit: counted as that alone


def _wrap(angle: np.ndarray) -> np.ndarray:
    """An angle difference into (-pi, pi], so atan2's ±pi are the same angle."""
    return (angle + np.pi) % (2 * np.pi) - np.pi
