"""Filters whose state lives in a library (vqf, imufusion), stepped from Python after the driver's guard."""

import math

import numpy as np
from imubus_contract import codec
from imubus_contract.compiled import entry
from imubus_contract.messages import ACC_IGNORED, GYRO_SKIPPED, INPUT_REJECTED

from . import driver
from .base import IDENTITY, NOT_FUSED, REASONS, SAMPLE, UP, Batch, Filter
from .geometry import kernel, norm3

_NUMERIC = REASONS.index("numeric")
NO_BIAS = np.zeros(3)  # the bias a library without an estimate gives


@kernel
def outputs(quat, bias, row):
    """row (q, up, bias) from a library's quaternion (float64, renormalised here) and bias (float64, rad/s), if its
    up is a unit vector and its bias finite (the safety net's test); whether they were. Otherwise row keeps the last
    good outputs."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
    m = math.sqrt(ux * ux + uy * uy + uz * uz)  # as a batch path computes it element by element, to the last bit
    ux, uy, uz = ux / m, uy / m, uz / m
    length = norm3(ux, uy, uz)
    if not (math.isfinite(length) and abs(length - 1.0) < 1e-9):
        return False
    if not (math.isfinite(bias[0]) and math.isfinite(bias[1]) and math.isfinite(bias[2])):
        return False
    row[0], row[1], row[2], row[3] = w, x, y, z
    row[4], row[5], row[6] = ux, uy, uz
    row[7], row[8], row[9] = bias[0], bias[1], bias[2]
    return True


@kernel
def outputs_and_record(quat, bias, row, out, src, flags):
    """outputs(), then, if they were good, the ATTITUDE payload out from them and the CALIBRATED payload src
    (driver.give_payload): a live message's step in one call after the library's."""
    if not outputs(quat, bias, row):
        return False
    driver.give_payload(out, src, row, flags)
    return True


class LibraryFilter(Filter):
    """A filter stepped through a library: the driver decides (driver.admit), the library steps.

    The sample being fused is self._in (one SAMPLE record), its outputs self._row (q, up, bias).
    Subclasses implement _initialise(acc) (the attitude from one reading, m/s², into self._row[0:7];
    the library's other state kept) and _step(dt, use_gyro, use_acc) -> (quaternion, bias) (the
    library stepped on self._in's readings; its quaternion and bias estimate, rad/s, as float64
    arrays: the compiled call that reads them is loaded for those), and restart the library in
    reset(). The safety net restarts a filter whose up is no longer a unit vector, or whose bias
    is not finite, from its last good up.
    """

    # The compiled entries of a live message (driver.admit_payload, give_payload, outputs_and_record): loaded by the
    # first one, and kept by reset(), which does not change the types they are for.
    _admit = _give = _finish = None

    def reset(self) -> None:
        super().reset()
        self._initialised = False
        self._in = np.zeros(1, dtype=SAMPLE)
        self._in_flat = self._in.view(np.float64)
        self._row = np.array(IDENTITY + UP + (0.0, 0.0, 0.0))
        # The compiled entries (imubus_contract.compiled) of the guard and of outputs(), and the batches' guard.
        # Loaded now, not when the first sample arrives.
        self._decide_one = entry(driver.decide_one, self._in, False, self.params.max_dt, self.has_bias, self._counts)
        self._outputs = entry(outputs, np.zeros(4), NO_BIAS, self._row)
        empty = np.zeros(0, dtype=np.int64)  # (no samples: nothing changes, nothing is counted)
        driver.decide(self._in[:0], False, self.params.max_dt, self.has_bias, self._counts, empty, np.zeros(0), empty)

    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def up(self):
        return tuple(self._row[4:7].tolist())

    @property
    def quaternion(self):
        return tuple(self._row[0:4].tolist())

    @property
    def bias(self):
        return tuple(self._row[7:10].tolist()) if self.has_bias else None

    def update(self, gyro, acc, dt: float, acc_trusted: bool = True, gyro_trusted: bool = True) -> int:
        self._in_flat[:] = (gyro[0], gyro[1], gyro[2], acc[0], acc[1], acc[2], dt, acc_trusted, gyro_trusted)
        action, dt_eff, flags = self._decide_one(self._in, self._initialised, self.params.max_dt, self.has_bias,
                                                 self._counts)
        if action != driver.REJECT:
            self._initialised = action >= driver.INIT
        return self._one(action, dt_eff, flags)

    def fuse_message(self, src, out, t_last: int, before: int) -> tuple[int, int]:
        # A payload of one sample, as live at a sample per message: read and guarded in one compiled call, stepped,
        # its outputs and record made in one more. Anything else (types entry() is not loaded for) goes the general way.
        if type(src) is not bytes or type(out) is not bytearray or codec.count(src) != 1:
            return NOT_FUSED, t_last
        max_dt, has_bias = self.params.max_dt, self.has_bias
        if self._admit is None:
            self._admit = entry(driver.admit_payload, src, self._in, t_last, before, False, max_dt, has_bias,
                                self._counts)
            self._give = entry(driver.give_payload, out, src, self._row, 0)
            self._finish = entry(outputs_and_record, np.zeros(4), NO_BIAS, self._row, out, src, 0)
        action, dt, flags, t = self._admit(src, self._in, t_last, before, self._initialised, max_dt, has_bias,
                                           self._counts)
        if action == NOT_FUSED:
            return NOT_FUSED, t_last
        if action != driver.REJECT:
            self._initialised = action >= driver.INIT
        if action == driver.STEP:
            quat, bias = self._step(dt, not flags & GYRO_SKIPPED, not flags & ACC_IGNORED)
            if self._finish(quat, bias, self._row, out, src, flags):
                return 0, t  # (a step is never a rejected sample)
            flags = self._restart(flags)
        else:
            flags = self._one(action, dt, flags)
        self._give(out, src, self._row, flags)
        return (-1, t_last) if flags & INPUT_REJECTED else (0, t)

    def run_samples(self, inp) -> Batch:
        n = len(inp)
        action, dt_eff, flags = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n, dtype=np.int64)
        self._initialised = bool(driver.decide(inp, self._initialised, self.params.max_dt, self.has_bias,
                                               self._counts, action, dt_eff, flags))
        rows = np.empty((n, 10))  # q, up, bias
        self._steps(inp, action, dt_eff, flags, rows, 0, n)
        return Batch(up=rows[:, 4:7], q=rows[:, 0:4], bias=rows[:, 7:10] if self.has_bias else None,
                     flags=flags.astype(np.uint32))

    def _steps(self, inp, action, dt, flags, rows, lo: int, hi: int) -> None:
        """Samples lo..hi-1 of a batch, one by one as update() takes them; their outputs into rows."""
        for i, a, d, f in zip(range(lo, hi), action[lo:hi].tolist(), dt[lo:hi].tolist(), flags[lo:hi].tolist()):
            self._in[0] = inp[i]
            flags[i] = self._one(a, d, f)
            rows[i] = self._row

    def _one(self, action: int, dt: float, flags: int) -> int:
        """The sample in self._in as the guard decided (initialise, step, or neither), through the safety net; its
        flags."""
        if action == driver.INIT:
            self._initialise(self._in["acc"][0])
        elif action == driver.STEP:
            quat, bias = self._step(dt, not flags & GYRO_SKIPPED, not flags & ACC_IGNORED)
            if not self._outputs(quat, bias, self._row):
                flags = self._restart(flags)
        return flags

    def _restart(self, flags: int) -> int:
        """The safety net, for a step whose outputs were broken: never publish them, but a fresh library from the
        last good up, as if read; the sample's flags, now with INPUT_REJECTED."""
        self._counts[_NUMERIC] += 1
        counts, initialised, before = self._counts, self._initialised, self._row[4:7].copy()
        self.reset()
        self._counts, self._initialised = counts, initialised
        self._initialise(before)
        return flags | INPUT_REJECTED
