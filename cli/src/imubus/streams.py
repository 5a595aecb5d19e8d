"""What `imubus echo`, `hz` and `latency` make of payloads (pure, no I/O): sample lines, rates, latencies."""

import json
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from imubus_contract import codec, frames, messages
from imubus_contract.messages import HAS_BIAS, Kind


@dataclass
class Decoded:
    """One payload: a batch of samples, a JSON object (status), or why it is neither."""

    kind: Kind | None = None
    batch: np.ndarray | None = None
    document: object = None
    error: str | None = None


def decode(payload: bytes) -> Decoded:
    """Decode a binary imubus payload, else JSON (status reports), else say why not."""
    if payload[:4] == codec.MAGIC:
        try:
            kind, batch = codec.decode(payload)
        except codec.CodecError as e:
            return Decoded(error=str(e))
        return Decoded(kind=kind, batch=batch)
    try:
        return Decoded(document=json.loads(payload))
    except (UnicodeDecodeError, ValueError):
        return Decoded(error=f"{len(payload)} bytes, neither an imubus payload nor JSON")


def flag_names(flags: int) -> list[str]:
    """The names of the set bits, unknown ones as bitN."""
    names = [name for bit, name in messages.FLAG_NAMES.items() if flags & bit]
    names += [f"bit{i}" for i in range(32) if flags & (1 << i) and (1 << i) not in messages.FLAG_NAMES]
    return names


def _vec(values, digits: int = 4) -> str:
    return "[" + " ".join(f"{v:.{digits}f}" for v in values) + "]"


def _degrees(up) -> str:
    with np.errstate(invalid="ignore"):
        roll, pitch = frames.roll_pitch_from_up(np.asarray(up, dtype=float))
    return f"roll {math.degrees(roll):7.2f}°  pitch {math.degrees(pitch):7.2f}°"


def sample_line(key: str, kind: Kind, record, now_ns: int) -> str:
    """One human line for one sample: key, seq, sensor time (s), age (ms), the values, the flags."""
    head = f"{key}  seq {int(record['seq'])}  t {record['t_sensor_ns'] / 1e9:.6f} s  " \
           f"age {(now_ns - int(record['t_host_ns'])) / 1e6:.1f} ms  "
    if kind == Kind.RAW:
        body = "counts [" + " ".join(str(int(c)) for c in record["counts"]) + "]"
    elif kind == Kind.CALIBRATED:
        body = f"acc {_vec(record['acc'])} m/s²  gyro {_vec(record['gyro'])} rad/s  cal {int(record['calibration_id'])}"
    elif kind == Kind.ATTITUDE:
        body = f"{_degrees(record['rest'])}  q {_vec(record['q'])}  rest {_vec(record['rest'])}"
        if record["flags"] & HAS_BIAS:
            body += f"  bias {_vec(record['bias'], 5)} rad/s"
    else:
        body = f"{_degrees(record['up'])}  q {_vec(record['q'])}  up {_vec(record['up'])}"
    names = flag_names(int(record["flags"]))
    return head + body + (f"  flags {','.join(names)}" if names else "")


def _plain(value):
    """A numpy value as JSON-ready Python: lists for arrays, None for what is not finite."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    return int(value)


def sample_json(key: str, kind: Kind, record) -> dict:
    """One sample as a JSON object: key, kind, every field of the record (NaN and infinities as null), flag names."""
    out = {"key": key, "kind": kind.name.lower()}
    out.update({name: _plain(record[name]) for name in record.dtype.names})
    out["flag_names"] = flag_names(int(record["flags"]))
    return out


class Rate:
    """Rate and jitter of one key over its last `window` payloads, as `ros2 topic hz` measures them.

    Arrivals: payloads per second and the spread of the intervals between them; samples per second
    over the same span (a payload may hold a batch); and the rate of the sensor's own clock.
    """

    def __init__(self, window: int = 10_000):
        self.arrivals: deque[tuple[int, int]] = deque(maxlen=window)  # (arrival ns, samples in the payload)
        self.sensor: deque[tuple[int, int]] = deque(maxlen=window)  # (t_sensor_ns of its last sample, samples)
        self.samples = 0
        self.payloads = 0

    def add(self, arrival_ns: int, samples: int = 1, t_sensor_ns: int | None = None) -> None:
        """One payload of `samples` samples arrived at arrival_ns; its last sample's sensor time, if it has one."""
        self.arrivals.append((arrival_ns, samples))
        if t_sensor_ns is not None:
            if self.sensor and t_sensor_ns <= self.sensor[-1][0]:
                self.sensor.clear()  # the source restarted: its clock began again
            self.sensor.append((t_sensor_ns, samples))
        self.samples += samples
        self.payloads += 1

    def summary(self) -> dict | None:
        """rate_hz (samples/s), payload_hz, interval/jitter/min/max between payloads (ms), sensor_hz, window;
        None before two payloads."""
        if len(self.arrivals) < 2:
            return None
        t = np.array([a for a, _ in self.arrivals], dtype=np.int64)
        span_s = (t[-1] - t[0]) / 1e9
        if span_s <= 0:
            return None
        gaps = np.diff(t) / 1e6
        later = sum(n for _, n in list(self.arrivals)[1:])  # the samples that arrived within the span
        sensor_hz = None
        if len(self.sensor) >= 2:
            in_span = sum(n for _, n in list(self.sensor)[1:])
            sensor_hz = in_span / ((self.sensor[-1][0] - self.sensor[0][0]) / 1e9)
        return {"rate_hz": later / span_s, "payload_hz": (len(t) - 1) / span_s, "interval_ms": float(gaps.mean()),
                "jitter_ms": float(gaps.std()), "min_ms": float(gaps.min()), "max_ms": float(gaps.max()),
                "sensor_hz": sensor_hz, "window": len(t)}


def rate_line(key: str, s: dict) -> str:
    """One `imubus hz` line from a Rate summary."""
    sensor = f"  sensor clock {s['sensor_hz']:.2f} Hz" if s.get("sensor_hz") else ""
    return (f"{key}: {s['rate_hz']:.2f} Hz ({s['payload_hz']:.2f} payloads/s){sensor}  interval "
            f"{s['interval_ms']:.3f} ms  jitter {s['jitter_ms']:.3f} ms  min {s['min_ms']:.3f}  "
            f"max {s['max_ms']:.3f} ms  window {s['window']}")


PERCENTILES = (50, 90, 99, 99.9)


class Latency:
    """End-to-end latency of one key's samples, now - t_host_ns at arrival (ms): this period's and the run's."""

    def __init__(self, keep: int = 1_000_000):
        self.period: list[np.ndarray] = []
        self.run: deque[np.ndarray] = deque()
        self._kept = 0
        self._keep = keep  # at least the newest this many samples are kept for the run's figures (an hour at 250 Hz)

    def add(self, arrival_ns: int, t_host_ns: np.ndarray) -> None:
        """The samples of one payload, received at arrival_ns."""
        ms = (arrival_ns - np.asarray(t_host_ns, dtype=np.int64)) / 1e6
        self.period.append(ms)
        self.run.append(ms)
        self._kept += len(ms)
        while self._kept - len(self.run[0]) >= self._keep:
            self._kept -= len(self.run.popleft())

    def take_period(self) -> dict | None:
        """The figures of the samples since the last call (None if there were none)."""
        values, self.period = self.period, []
        return distribution(np.concatenate(values)) if values else None

    def whole_run(self) -> dict | None:
        """The figures of every sample kept."""
        return distribution(np.concatenate(list(self.run))) if self.run else None


def distribution(ms: np.ndarray) -> dict | None:
    """n, min, mean, max and PERCENTILES of latencies in ms."""
    if not len(ms):
        return None
    out = {"n": int(len(ms)), "min": float(ms.min()), "mean": float(ms.mean()), "max": float(ms.max())}
    out.update({f"p{p:g}": float(np.percentile(ms, p)) for p in PERCENTILES})
    return out


def latency_line(key: str, d: dict) -> str:
    """One `imubus latency` line from a distribution."""
    cuts = "  ".join(f"p{p:g} {d[f'p{p:g}']:.3f}" for p in PERCENTILES)
    return f"{key}: n {d['n']}  min {d['min']:.3f}  {cuts}  max {d['max']:.3f}  mean {d['mean']:.3f} ms"
