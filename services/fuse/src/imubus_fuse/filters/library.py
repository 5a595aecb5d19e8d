"""Filters whose state lives in a library (vqf, imufusion), stepped from Python after the driver's guard."""

import struct

import numpy as np
from imubus_contract import codec
from imubus_contract.codec import HEADER_SIZE
from imubus_contract.compiled import entry
from imubus_contract.messages import ACC_SATURATED, GYRO_SATURATED, INPUT_REJECTED, RESTART

from . import driver
from .base import IDENTITY, NOT_FUSED, REASONS, SAMPLE, UP, Batch, Filter, is_unit

_NUMERIC = REASONS.index("numeric")
_NO_BIAS = (0.0, 0.0, 0.0)
# A CALIBRATED record as Python values: seq, t_sensor_ns, t_host_ns, flags, acc (3), gyro (3), calibration_id.
_CALIBRATED = struct.Struct("<QqqI3d3dI")


class LibraryFilter(Filter):
    """A filter stepped through a library: the driver decides (driver.decide), the library steps.

    Subclasses implement _initialise(acc) (the attitude from one reading, m/s²; the library's other
    state kept) and _step(gyro, acc, dt) -> flags (gyro rad/s or None when untrusted, acc m/s² or
    None), keep the outputs in self._q, self._up and self._bias, and restart the library in reset().
    The safety net restarts a filter whose up is no longer a unit vector from its last good up.
    """

    def reset(self) -> None:
        super().reset()
        self._initialised = False
        self._q, self._up = IDENTITY, UP
        self._bias = _NO_BIAS if self.has_bias else None
        self._in = np.zeros(1, dtype=SAMPLE)  # update()'s one sample
        self._row = np.zeros(10)  # the outputs (q, up, bias) a live sample's record is made from
        self._in_flat = self._in.view(np.float64)
        # Load the compiled guard now, not when the first sample arrives: an all-untrusted sample
        # that nothing initialised waits, and no batch at all, change and count nothing.
        self._decide_one = entry(driver.decide_one, self._in, False, self.params.max_dt, self.has_bias, self._counts)
        self._give = None  # driver.give_payload's compiled entry for a live message (fuse_message)
        empty = np.zeros(0, dtype=np.int64)
        driver.decide(self._in[:0], False, self.params.max_dt, self.has_bias, self._counts, empty, np.zeros(0), empty)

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

    def update(self, gyro, acc, dt: float, acc_trusted: bool = True, gyro_trusted: bool = True) -> int:
        # run_samples on one sample without building arrays: the cost of one live sample.
        self._in_flat[:] = (gyro[0], gyro[1], gyro[2], acc[0], acc[1], acc[2], dt, acc_trusted, gyro_trusted)
        action, dt_eff, flags = self._decide_one(self._in, self._initialised, self.params.max_dt, self.has_bias,
                                                 self._counts)
        if action != driver.REJECT:
            self._initialised = action >= driver.INIT
        return self._one(action, gyro if gyro_trusted else None, acc if acc_trusted else None, dt_eff, flags)

    def fuse_message(self, src, out, t_last: int, before: int) -> tuple[int, int]:
        # A payload of one sample, as live at a sample per message: update() on its values, read without
        # numpy, and its record made in one compiled call. Anything else takes the general path.
        if isinstance(src, np.ndarray) or codec.count(src) != 1:
            return NOT_FUSED, t_last
        _, t, _, flags, ax, ay, az, gx, gy, gz, calibration = _CALIBRATED.unpack_from(src, HEADER_SIZE)
        if flags & RESTART or calibration != before:
            return NOT_FUSED, t_last
        out_flags = self.update((gx, gy, gz), (ax, ay, az), (t - t_last) * 1e-9, not flags & ACC_SATURATED,
                                not flags & GYRO_SATURATED)
        self._row[:] = self._q + self._up + (self._bias or _NO_BIAS)
        if type(src) is bytes and type(out) is bytearray:  # a live message: the types entry() is for
            if self._give is None:
                self._give = entry(driver.give_payload, out, src, self._row, out_flags)
            self._give(out, src, self._row, out_flags)
        else:
            driver.give_payload(out, src, self._row, out_flags)
        return (-1, t_last) if out_flags & INPUT_REJECTED else (0, t)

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
        gyro, acc = inp["gyro"][lo:hi].tolist(), inp["acc"][lo:hi].tolist()
        g_ok, a_ok = inp["gyro_ok"][lo:hi].tolist(), inp["acc_ok"][lo:hi].tolist()
        dts, fl, out = dt[lo:hi].tolist(), flags[lo:hi].tolist(), []
        for k, a in enumerate(action[lo:hi].tolist()):
            fl[k] = self._one(a, gyro[k] if g_ok[k] else None, acc[k] if a_ok[k] else None, dts[k], fl[k])
            out.append(self._q + self._up + (self._bias or _NO_BIAS))
        flags[lo:hi], rows[lo:hi] = fl, out

    def _one(self, action: int, gyro, acc, dt: float, flags: int) -> int:
        """One sample as the guard decided (initialise, step, or neither) through the safety net; its flags."""
        if action == driver.INIT:
            self._initialise(acc)
        elif action == driver.STEP:
            before = self._up
            flags |= self._step(gyro, acc, dt)
            if not is_unit(self._up):
                # Never publish a broken state: a fresh library from the last good up, as if read.
                self._counts[_NUMERIC] += 1
                counts, initialised = self._counts, self._initialised
                self.reset()
                self._counts, self._initialised = counts, initialised
                self._initialise(before)
                flags |= INPUT_REJECTED
        return flags
