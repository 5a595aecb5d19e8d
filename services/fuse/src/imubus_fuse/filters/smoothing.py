"""Offline-only filters: the guard's decisions over a whole recording, then each segment estimated at once."""

import numpy as np
from imubus_contract.messages import INPUT_REJECTED

from . import driver
from .base import IDENTITY, REASONS, UP, Batch, Filter

_NUMERIC = REASONS.index("numeric")


class OfflineFilter(Filter):
    """A filter that needs all of a recording: each run_batch() is estimated at once, past and future.

    The driver decides sample by sample as for any filter (driver.decide); the samples it lets move
    the state form segments, each starting where the filter (re)initialises (the first sample, a
    time jump). Subclasses implement segment(gyro, acc, dt, acc_ok, gyro_ok) -> (q, up, bias) over
    one segment's samples (dt: since the previous one; where gyro_ok or acc_ok is False that reading
    is not to be used, and is zero). Samples the guard rejects, or that wait for a trusted
    accelerometer, repeat the last estimate, as update() would. A run_batch() is one recording: the
    next call starts afresh (offline tools give the whole recording in one call).
    """

    offline_only = True
    has_bias = True

    def reset(self) -> None:
        super().reset()
        self._initialised = False
        self._q, self._up, self._bias = IDENTITY, UP, (0.0, 0.0, 0.0)

    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def up(self):
        return self._up

    @property
    def quaternion(self):
        return self._q

    @property
    def bias(self):
        return self._bias

    def segment(self, gyro, acc, dt, acc_ok, gyro_ok):
        """q (m, 4), up (m, 3), bias (m, 3) for the m samples of one segment."""
        raise NotImplementedError

    def run_samples(self, inp) -> Batch:
        n = len(inp)
        action, dt_eff, flags = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n, dtype=np.int64)
        self._initialised = bool(driver.decide(inp, False, self.params.max_dt, True, self._counts, action, dt_eff,
                                               flags))
        rows = np.empty((n, 10))  # q, up, bias
        rows[:] = IDENTITY + UP + (0.0, 0.0, 0.0)
        moving = np.flatnonzero(action >= driver.INIT)
        starts = np.flatnonzero(action[moving] == driver.INIT).tolist() + [len(moving)]
        for a, b in zip(starts[:-1], starts[1:]):
            idx = moving[a:b]
            s = inp[idx]
            acc_ok, gyro_ok = s["acc_ok"] != 0, s["gyro_ok"] != 0
            # An untrusted reading was not checked: it reaches the segment as zeros, never as NaN.
            gyro, acc = np.where(gyro_ok[:, None], s["gyro"], 0.0), np.where(acc_ok[:, None], s["acc"], 0.0)
            q, up, bias = self.segment(gyro, acc, dt_eff[idx], acc_ok, gyro_ok)
            rows[idx] = np.column_stack([q, up, bias])
        # Never publish a broken estimate: a row that is not a unit vector repeats the last good one.
        bad = ~(np.abs(np.linalg.norm(rows[moving, 4:7], axis=1) - 1.0) < 1e-9)
        if bad.any():
            self._counts[_NUMERIC] += int(bad.sum())
            flags[moving[bad]] |= INPUT_REJECTED
        keep = np.zeros(n, dtype=bool)
        keep[moving[~bad]] = True
        last = np.maximum.accumulate(np.where(keep, np.arange(n), -1))
        rows = np.where((last >= 0)[:, None], rows[np.maximum(last, 0)], np.array(IDENTITY + UP + (0.0, 0.0, 0.0)))
        if n:
            self._q, self._up, self._bias = (tuple(rows[-1, 0:4].tolist()), tuple(rows[-1, 4:7].tolist()),
                                             tuple(rows[-1, 7:10].tolist()))
        return Batch(up=rows[:, 4:7], q=rows[:, 0:4], bias=rows[:, 7:10], flags=flags.astype(np.uint32))
