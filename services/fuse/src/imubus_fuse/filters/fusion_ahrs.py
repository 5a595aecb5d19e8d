"""x-io Fusion AHRS (Madgwick's revised algorithm) in its 6D form, through the `imufusion` package."""

import math
from dataclasses import dataclass

import imufusion
import numpy as np
from imubus_contract import frames
from imubus_contract.units import DEG, STANDARD_GRAVITY

from .base import Params, param, register
from .library import NO_BIAS, LibraryFilter

_ZERO = np.zeros(3)


@dataclass(frozen=True)
class FusionParams(Params):
    """Fusion's AHRS and gyro-offset settings (defaults: x-io's recommended values)."""

    gain: float = param(0.5, ge=0.0, le=100.0,
                        help="Fusion's gain: weight of the accelerometer feedback (about 1/gain s of time constant)")
    acceleration_rejection_deg: float = param(10.0, unit="deg", ge=0.0, le=180.0,
                                              help="the accelerometer is ignored while it disagrees by more than "
                                                   "this (0 disables)")
    rejection_timeout: float = param(5.0, unit="s", ge=0.0,
                                     help="after this long ignored, the accelerometer is trusted again (Fusion's "
                                          "recovery trigger period)")
    gyroscope_range_dps: float = param(2000.0, unit="deg/s", ge=0.0,
                                       help="the gyro's full scale: a rate near it restarts from the accelerometer "
                                            "(0 disables)")
    bias_estimation: bool = param(True, help="run Fusion's gyro offset estimation (Bias) before the AHRS")
    bias_threshold_dps: float = param(3.0, unit="deg/s", gt=0.0,
                                      help="rates below this on every axis count as stationary")
    bias_period: float = param(3.0, unit="s", gt=0.0, help="stationary this long before the offset is learnt")
    rate: float = param(0.0, unit="Hz", ge=0.0,
                        help="the nominal sample rate for Fusion's timers; 0: 1 / the first interval")


@register
class FusionAhrs(LibraryFilter):
    """x-io Fusion 6D: a complementary filter with acceleration rejection, recovery and gyro offset estimation.

    Fusion works in deg/s and g (converted here) and in single precision; its quaternion is
    sensor-to-earth (w, x, y, z, NWU: z up) like ours, renormalised in double. Each sample's
    interval is its own (set_sample_period); the rejection timeout and the offset estimator
    count samples at `rate`. The gyro offset estimate is published as the bias (HAS_BIAS, rad/s).
    """

    name = "fusion"
    Params = FusionParams
    has_bias = True

    def reset(self) -> None:
        super().reset()
        self._ahrs = None
        self._offset = None
        self._period = 0.0

    def _initialise(self, acc) -> None:
        a = np.array(acc, dtype=float)
        u = a / math.hypot(a[0], a[1], a[2])
        self._row[0:4], self._row[4:7] = frames.quat_from_up(u), u
        if self._ahrs is not None:
            self._ahrs.restart()
            self._ahrs.skip_startup()  # the attitude is set from this reading: no start-up ramp needed
            self._ahrs.set_quaternion(self._row[0:4].copy())
            self._period = 0.0

    def _create(self, dt: float) -> None:
        p = self.params
        rate = p.rate if p.rate > 0 else 1.0 / dt
        self._ahrs = imufusion.Ahrs()
        self._ahrs.set_settings(imufusion.AhrsSettings(
            sample_rate=rate, convention=imufusion.CONVENTION_NWU, gain=p.gain, gyroscope_range=p.gyroscope_range_dps,
            acceleration_rejection=p.acceleration_rejection_deg, magnetic_rejection=0.0,
            rejection_timeout=p.rejection_timeout))
        self._ahrs.skip_startup()
        self._ahrs.set_quaternion(self._row[0:4].copy())
        if p.bias_estimation:
            self._offset = imufusion.Bias()
            self._offset.set_settings(imufusion.BiasSettings(
                sample_rate=rate, stationary_threshold=p.bias_threshold_dps, stationary_period=p.bias_period))

    def _step(self, dt, use_gyro, use_acc):
        """One step; Fusion takes the gyro in deg/s and the accelerometer in g, and gives single precision."""
        if self._ahrs is None:
            self._create(dt)
        if dt != self._period:
            self._ahrs.set_sample_period(dt)
            self._period = dt
        r = self._in[0]
        if not use_gyro:
            g = _ZERO  # an untrusted gyro moves nothing, and does not teach the offset estimator
        else:
            g = r["gyro"] / DEG
            if self._offset is not None:
                g = self._offset.update(g)
        a = r["acc"] / STANDARD_GRAVITY if use_acc else _ZERO  # (a zero reading: Fusion skips it)
        self._ahrs.update_no_magnetometer(g, a)
        bias = NO_BIAS if self._offset is None else (self._offset.get_offset() * DEG).astype(np.float64)
        return self._ahrs.get_quaternion().astype(np.float64), bias
