"""Run a filter over a batch of samples and fill ATTITUDE records from its outputs (pure, no I/O)."""

import dataclasses
from dataclasses import dataclass

import numpy as np
from imubus_contract import codec, messages
from imubus_contract.messages import GYRO_Z_ABSENT, HAS_BIAS, INPUT_REJECTED, RESTART

from .filters.base import NOT_FUSED, SAMPLE, Filter
from .filters.driver import give, take
from .filters.geometry import kernel


@dataclass
class Result:
    """A filter's outputs for N samples."""

    up: np.ndarray  # (N, 3) unit "up" in the sensor frame
    q: np.ndarray  # (N, 4) sensor-to-earth w, x, y, z
    bias: np.ndarray  # (N, 3) rad/s, zeros where the HAS_BIAS flag is not set
    flags: np.ndarray  # (N,) u4, the filter's own attitude flags


class Runner:
    """Feeds one filter batch after batch, keeping the time of the last accepted sample between batches."""

    def __init__(self, filter: Filter):
        self.filter = filter
        filter.reset()  # the first sample of a run initialises
        self._t_last = None
        self._calibration = None  # calibration_id of the last sample
        self.restarts = 0  # restarts on a new calibration
        self.stream_restarts = 0  # restarts at a RESTART sample after the first

    def _without_z_gyro(self) -> None:
        """The stream has no Z gyro: a filter that can treat that rate as unknown is told so."""
        f = self.filter
        if getattr(f.params, "gyro_z_absent", None) is False:
            f.params = dataclasses.replace(f.params, gyro_z_absent=True)
            f.reset()

    def run(self, t, gyro, acc, in_flags=None, calibration_id=None) -> Result:
        """Fuse N samples: t (N,) in s (float) or ns (integer), gyro (N, 3) rad/s, acc (N, 3) m/s².

        in_flags (N,) are the samples' own flags: an ACC_SATURATED sample does not use its
        accelerometer, a GYRO_SATURATED one does not use its gyro, and at a RESTART one (the source
        started again: its time may go back) the filter starts afresh. calibration_id (N,) names the
        calibration each sample was converted with: where it changes (a new gyro zero, which
        calibrate measures only while the device is still), the filter restarts from that
        sample's accelerometer, dropping what the old zero's error had integrated.
        """
        n = len(t)
        flags = np.zeros(n, dtype=np.uint32) if in_flags is None else np.asarray(in_flags, dtype=np.uint32)
        ids = np.zeros(n, dtype=np.int64) if calibration_id is None else np.asarray(calibration_id, dtype=np.int64)
        starts = self._starts(flags, ids)
        if not len(starts):
            return self._segment(t, gyro, acc, flags)
        parts = [self._segment(t[a:b], gyro[a:b], acc[a:b], flags[a:b]) for a, b in self._split(starts, n)]
        return Result(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Result)))

    def fuse(self, batch, out=None):
        """run() on CALIBRATED records as the live service gets them, an array or a checked payload (bytes): their
        ATTITUDE records (records()'s), filled into out if given (as many, an array or a payload of them:
        codec.new_payload).

        A compiled filter reads and fills the records in one call: at one sample a message, each call
        from Python and each array made for it cost more than the filter's arithmetic.
        """
        n = codec.count(batch)
        if out is None:
            out = messages.empty(messages.Kind.ATTITUDE, n)
        if not n:
            return out
        if self._t_last is not None:
            # The usual message, without a start: the filter's fast path checks that, then fuses it. (Two payloads
            # or two arrays: a compiled filter is loaded for those two forms only.)
            src, into = (batch, out) if isinstance(batch, np.ndarray) == isinstance(out, np.ndarray) else \
                (as_array(batch), as_array(out))
            last, t = self.filter.fuse_message(src, into, self._t_last, self._calibration)
            if last != NOT_FUSED:
                self._t_last = t  # t_last itself if no sample was accepted
                return out
        src, into = as_array(batch), as_array(out)
        starts = self._starts(src["flags"], src["calibration_id"])
        if not len(starts):
            self._fuse(src, into)
        else:
            for a, b in self._split(starts, n):
                self._fuse(src[a:b], into[a:b])
        return out

    def _starts(self, flags, ids) -> np.ndarray:
        """Where in a batch the filter starts afresh (see run()); counts the restarts, keeps the last calibration id."""
        if not len(flags):
            return np.zeros(0, dtype=np.int64)
        before = ids[0] if self._calibration is None else self._calibration  # a run's first id is no change
        starts, flagged, changes, self._calibration = _starts(flags, ids, before, self._t_last is None)
        self.stream_restarts += flagged
        self.restarts += changes
        return starts

    def _split(self, starts: np.ndarray, n: int):
        """The segments (a, b) of a batch of n samples between starts; resets the filter at each start."""
        at = starts.tolist()
        bounds = sorted({0, n, *at})
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a in at:
                self.filter.reset()
                self._t_last = None
            yield a, b

    def _fuse(self, src: np.ndarray, out: np.ndarray) -> None:
        """fuse() over records of one calibration: the filter's fuse_records, or _segment() and records()."""
        if getattr(self.filter, "fuse_records", None) is None:
            r = self._segment(src["t_sensor_ns"], src["gyro"], src["acc"], src["flags"])
            _fill(r.up, r.q, r.bias, r.flags, src, out)
            return
        if self._t_last is None and src["flags"][0] & GYRO_Z_ABSENT:
            self._without_z_gyro()  # as _segment() does
        t_last = src["t_sensor_ns"][0] if self._t_last is None else self._t_last
        last, t = self.filter.fuse_records(src, out, t_last)
        if last >= 0:
            self._t_last = t

    def _segment(self, t, gyro, acc, in_flags) -> Result:
        """run() over samples of one calibration: the filter's run_samples (update() per sample, at compiled
        speed), given dt since the previous sample and which readings to trust."""
        t = np.asarray(t)
        n = len(t)
        if self._t_last is None and n and in_flags[0] & GYRO_Z_ABSENT:
            self._without_z_gyro()
        inp = np.empty(n, dtype=SAMPLE)
        if n:
            t_last = t[0] if self._t_last is None else self._t_last  # a scalar of t's own type
            _inputs(t, t_last, 1e-9 if t.dtype.kind in "iu" else 1.0, in_flags,
                    np.asarray(gyro, dtype=float).reshape(n, 3), np.asarray(acc, dtype=float).reshape(n, 3), inp)
        out = self.filter.run_samples(inp)
        flags = np.asarray(out.flags, dtype=np.uint32)
        bias = np.zeros((n, 3))
        last = _outputs(flags, bias if out.bias is None else np.asarray(out.bias, dtype=np.float64), bias)
        if last >= 0:
            self._t_last = t[last]
        return Result(up=np.ascontiguousarray(out.up), q=np.ascontiguousarray(out.q), bias=bias, flags=flags)


def as_array(batch):
    """Records as an array: those of a payload viewed in place if it is writable (a bytearray), else copied, so
    that a compiled filter always gets writable arrays (numba compiles again for read-only ones)."""
    if isinstance(batch, np.ndarray):
        return batch
    return codec.records(batch) if isinstance(batch, bytearray) else codec.decode(batch)[1]


@kernel
def _starts(flags, ids, before, first):
    """Where the filter starts afresh: samples flagged RESTART, and those whose calibration id differs from
    the one before (before: the id before the first sample); (their indices, the RESTART flags that are
    stream restarts: all but one on the first sample of a run (first), the calibration changes, the last id)."""
    out = np.empty(len(flags), dtype=np.int64)
    k = flagged = changes = 0
    last = np.int64(before)
    for i in range(len(flags)):
        restart = (flags[i] & RESTART) != 0
        change = ids[i] != last
        last = np.int64(ids[i])
        if restart and not (first and i == 0):
            flagged += 1
        if change:
            changes += 1
        if restart or change:
            out[k] = i
            k += 1
    return out[:k], flagged, changes, last


@kernel
def _inputs(t, t_last, scale, flags, gyro, acc, inp):
    """The filter's SAMPLE records: the readings, dt = (t[i] - the time before it) * scale, s (t_last before
    the first), and which readings it may trust (driver.take)."""
    before = t_last
    for i in range(len(t)):
        take(inp[i], gyro[i], acc[i], (t[i] - before) * scale, flags[i])
        before = t[i]


@kernel
def _outputs(flags, filter_bias, bias):
    """bias[i] = filter_bias[i] where HAS_BIAS is set (else 0); the index of the last accepted sample, or -1."""
    last = -1
    for i in range(len(flags)):
        if not flags[i] & INPUT_REJECTED:
            last = i
        has = (flags[i] & HAS_BIAS) != 0
        for k in range(3):
            bias[i, k] = filter_bias[i, k] if has else 0.0
    return last


def run(filter: Filter, t, gyro, acc, in_flags=None) -> Result:
    """Fuse a whole recording from its first sample (the filter is reset first)."""
    return Runner(filter).run(t, gyro, acc, in_flags)


def records(result: Result, source: np.ndarray | None = None) -> np.ndarray:
    """ATTITUDE records from a Result; seq, times and the flags in driver.PASSED_ON are copied from source."""
    n = len(result.flags)
    out = messages.empty(messages.Kind.ATTITUDE, n)
    if source is None:
        source = messages.empty(messages.Kind.CALIBRATED, n)
    _fill(np.ascontiguousarray(result.up, dtype=np.float64), np.ascontiguousarray(result.q, dtype=np.float64),
          np.ascontiguousarray(result.bias, dtype=np.float64), np.asarray(result.flags, dtype=np.uint32), source,
          out)
    return out


@kernel
def _fill(up, q, bias, flags, source, out):
    """out[i] from the filter's outputs and source[i] (driver.give), in one compiled loop: a numpy call per field
    costs more than the arithmetic of a small batch."""
    for i in range(len(out)):
        give(out[i], source[i], up[i], q[i], bias[i], flags[i])
