"""x-io Fusion AHRS (Madgwick's revised algorithm) in its 6D form, through the `imufusion` package."""

import math
from dataclasses import dataclass

import imufusion
import numpy as np
from imubus_contract import frames
from imubus_contract.messages import INPUT_REJECTED

from .base import UP, Filter, Params, param, register
from .kernels import INIT, Guarded, forward_fill, unit_quat_and_up

PER_G = 1.0 / 9.80665  # g per m/s²: Fusion wants g
DEG = math.degrees(1.0)  # deg per rad: Fusion wants deg/s
_ZERO = np.zeros(3)


@dataclass(frozen=True)
class FusionParams(Params):
    """Fusion's AHRS and gyro-offset settings (defaults: x-io's recommended values)."""

    gain: float = param(0.5, ge=0.0, le=100.0, help="Fusion's gain: weight of the accelerometer feedback "
                                                    "(about 1/gain s of time constant)")
    acceleration_rejection: float = param(10.0, ge=0.0, le=180.0,
                                          help="deg; the accelerometer is ignored while it disagrees by more "
                                               "than this (0 disables)")
    rejection_timeout: float = param(5.0, ge=0.0, help="s; after this long ignored, the accelerometer is "
                                                       "trusted again (Fusion's recovery trigger period)")
    gyroscope_range: float = param(2000.0, ge=0.0, help="deg/s; the gyro's full scale: a rate near it restarts "
                                                         "from the accelerometer (0 disables)")
    bias_estimation: bool = param(True, help="run Fusion's gyro offset estimation (Bias) before the AHRS")
    bias_threshold: float = param(3.0, gt=0.0, help="deg/s; rates below this on every axis count as stationary")
    bias_period: float = param(3.0, gt=0.0, help="s; stationary this long before the offset is learnt")
    rate: float = param(0.0, ge=0.0, help="Hz; the nominal sample rate for Fusion's timers; 0: 1 / the first interval")


@register
class FusionAhrs(Filter):
    """x-io Fusion 6D: a complementary filter with acceleration rejection, recovery and gyro offset estimation.

    Fusion works in deg/s and g (converted here) and in single precision; its quaternion is
    sensor-to-earth (w, x, y, z, NWU: z up) like ours, renormalised in double. Each sample's
    interval is its own (set_sample_period); the rejection timeout and the offset estimator
    count samples at `rate`. The gyro offset estimate is published as the bias (HAS_BIAS, rad/s).
    """

    name = "fusion"
    Params = FusionParams
    native_quaternion = True

    def reset(self) -> None:
        super().reset()
        self._ahrs = None
        self._offset = None
        self._period = 0.0
        self._q, self._up, self._bias = (1.0, 0.0, 0.0, 0.0), UP, (0.0, 0.0, 0.0)

    @property
    def up(self):
        return self._up

    @property
    def quaternion(self):
        return self._q

    @property
    def bias(self):
        return self._bias

    def _initialise(self, gyro, acc) -> None:
        a = np.array(acc, dtype=float)
        u = a / math.hypot(a[0], a[1], a[2])
        self._up = tuple(u.tolist())
        self._q = tuple(frames.quat_from_up(u).tolist())
        if self._ahrs is not None:
            self._ahrs.restart()
            self._ahrs.skip_startup()  # the attitude is set from this reading: no start-up ramp needed
            self._ahrs.set_quaternion(np.array(self._q))
            self._period = 0.0

    def _create(self, dt: float) -> None:
        p = self.params
        rate = p.rate if p.rate > 0 else 1.0 / dt
        self._ahrs = imufusion.Ahrs()
        self._ahrs.set_settings(imufusion.AhrsSettings(
            sample_rate=rate, convention=imufusion.CONVENTION_NWU, gain=p.gain, gyroscope_range=p.gyroscope_range,
            acceleration_rejection=p.acceleration_rejection, magnetic_rejection=0.0,
            rejection_timeout=p.rejection_timeout))
        self._ahrs.skip_startup()
        self._ahrs.set_quaternion(np.array(self._q))
        if p.bias_estimation:
            self._offset = imufusion.Bias()
            self._offset.set_settings(imufusion.BiasSettings(sample_rate=rate, stationary_threshold=p.bias_threshold,
                                                             stationary_period=p.bias_period))

    def _step(self, gyro, acc, dt: float) -> int:
        self._move(np.array(gyro, dtype=float) * DEG, None if acc is None else np.array(acc, dtype=float) * PER_G, dt)
        self._publish()
        return 0

    def _step_without_gyro(self, acc, dt: float) -> int:
        self._move(None, None if acc is None else np.array(acc, dtype=float) * PER_G, dt)
        self._publish()
        return 0

    def _move(self, g, a, dt) -> bool:
        """One step, the gyro in deg/s and the accelerometer in g (None: untrusted); False if q broke."""
        if self._ahrs is None:
            self._create(dt)
        if dt != self._period:
            self._ahrs.set_sample_period(dt)
            self._period = dt
        if g is None:
            g = _ZERO  # an untrusted gyro moves nothing, and does not teach the offset estimator
        elif self._offset is not None:
            g = self._offset.update(g)
        self._ahrs.update_no_magnetometer(g, _ZERO if a is None else a)  # a zero reading: Fusion skips it
        q = self._raw_q = self._ahrs.get_quaternion()
        if self._offset is not None:
            self._raw_offset = self._offset.get_offset()
        norm2 = float(q @ q)
        return math.isfinite(norm2) and norm2 > 0.0

    def _publish(self) -> None:
        """The outputs from the library's last quaternion and offset (NaN if the quaternion broke)."""
        q = self._raw_q
        norm2 = float(q @ q)
        if math.isfinite(norm2) and norm2 > 0.0:
            self._q, self._up = unit_quat_and_up(q)
        else:
            self._up = (math.nan,) * 3  # caught by update()'s safety net
        if self._offset is not None:
            self._bias = tuple((self._raw_offset / DEG).tolist())

    def run_batch(self, gyro, acc, dt, acc_trusted=None, gyro_trusted=None) -> dict:
        """Fusion has no batch call: the guard over the arrays, then the library sample by sample."""
        g = Guarded(self, gyro, acc, dt, acc_trusted, gyro_trusted)
        n = len(g.dt)
        first = np.array(self._q + self._up + self._bias)
        step_flags = np.zeros(n, dtype=np.uint32)
        numeric = 0
        moves = g.action >= INIT
        moved = np.flatnonzero(moves).tolist()
        action, dts = g.action.tolist(), g.dt_eff.tolist()
        with np.errstate(over="ignore", invalid="ignore"):  # rejected rows may hold anything
            gyr, acc_g = list(g.gyro * DEG), list(g.acc * PER_G)
        g_ok, a_ok = g.gyro_ok.tolist(), g.acc_ok.tolist()
        qs, offsets = np.empty((len(moved), 4)), np.zeros((len(moved), 3))
        stale = False  # the library moved since the outputs were last published
        for k, i in enumerate(moved):
            if action[i] == INIT:
                self._initialise(None, g.acc[i])
                qs[k], stale = self._q, False
            elif self._move(gyr[i] if g_ok[i] else None, acc_g[i] if a_ok[i] else None, dts[i]):
                qs[k], stale = self._raw_q, True
            else:
                numeric += 1
                step_flags[i] = INPUT_REJECTED
                self._restart(qs[k - 1] if k else first[0:4])
                qs[k], stale = self._q, False
            if self._offset is not None:
                offsets[k] = self._raw_offset
        if stale:
            self._publish()
        qs /= np.linalg.norm(qs, axis=1, keepdims=True)
        w, x, y, z = qs.T
        up = np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        rows = np.empty((n, 10))
        rows[moved] = np.column_stack([qs, up, offsets / DEG])
        rows = forward_fill(moves, rows, first)
        return {"q": rows[:, 0:4], "up": rows[:, 4:7], "bias": rows[:, 7:10],
                "flags": g.flags(self, step_flags, numeric)}

    def _restart(self, q_before) -> None:
        """update()'s safety net: a fresh filter initialised from the last good up."""
        rejected, initialised = self.rejected, self.initialised
        self.reset()
        self.rejected, self.initialised = rejected, initialised
        self._initialise(None, unit_quat_and_up(q_before)[1])


def _is_unit(v) -> bool:
    n = math.hypot(*v)
    return math.isfinite(n) and abs(n - 1.0) < 1e-9
