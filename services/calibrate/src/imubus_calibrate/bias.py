"""Online gyro-bias tracking at rest: x-io Fusion's FusionOffset, guarded by the shared rest test.

FusionOffset: once every gyro axis (after the bias) has stayed below a threshold for a while,
bias <- bias + k·(gyro - bias) with k = 2π·f_c·dt, a first-order low-pass of corner f_c.
The threshold is applied to the gyro low-passed over smoothing_s, so that the noise and the
quantisation of a coarse ADC (1.6 deg/s a count on the seed's board) do not keep restarting the
rest timer. A gyro threshold alone takes a slow rotation (a few deg/s) for bias, so the device
must also be at rest by the one definition of stillness.py (gyro and accelerometer steady, the
accelerometer's direction not turning, |acc| near 1 g), applied to the last window of samples
(stillness.RestWatch). Rest is counted from the start of that window, or from the last sample
seen moving if later. An increment is applied only once confirm_s more rest has followed it, so
the first moments of a motion, before the window has seen it, are discarded rather than learnt.
|bias| is clamped at max_bias_dps, where tracking stops: a zero rate that far off needs a new
zero-rate measurement, not a slow correction.

A rotation about the vertical does not move the accelerometer's direction, so it cannot be told
from a bias on that axis; it is bounded by the gyro threshold and the clamp only.
"""

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np
from imubus_contract.units import DEG, STANDARD_GRAVITY

from .stillness import RestWatch, StillLimits, Window

STATES = ("moving", "settling", "tracking", "clamped")


@dataclass(frozen=True)
class BiasParams:
    """How the bias follows the gyro while at rest (sensor time, s); what rest is comes from StillLimits."""

    threshold_dps: float = 3.0  # every gyro axis (smoothed, bias removed) below this, deg/s (FusionOffset's 3)
    rest_s: float = 3.0  # ...and at rest for this long before the bias adapts, s
    cutoff_hz: float = 0.02  # corner frequency of the adaptation (FusionOffset's 0.02 Hz: τ ≈ 8 s)
    smoothing_s: float = 0.25  # time constant of the low-pass on the gyro before the threshold, s
    confirm_s: float = 1.0  # an increment is applied only after this much further rest, s
    max_bias_dps: float = 5.0  # |bias| is clamped here and tracking stops, deg/s
    max_dt_s: float = 0.5  # a longer step in sensor time (a gap, a reset) restarts the rest timer, s

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"bias tracking: {f.name} must be a positive number, got {value!r}")


class BiasTracker:
    """Feed calibrated batches (t s, gyro rad/s, acc m/s²); returns the gyro with the bias removed.

    axes says which gyro axes exist (a 2-axis board: x and y); the others are passed through
    and keep a zero bias. limits says what counts as at rest (the zero-rate measurement's).
    state is one of STATES; reason says why the device is not at rest.
    """

    def __init__(self, axes=(True, True, True), params: BiasParams = BiasParams(), bias_rad_s=None,
                 limits: StillLimits = StillLimits()):
        self.axes = tuple(bool(a) for a in axes)
        if len(self.axes) != 3 or not any(self.axes):
            raise ValueError(f"bias tracking: axes must name 3 flags with at least one set, got {axes!r}")
        self.params = params
        self.limits = limits
        self._watch = RestWatch(limits, names=[a for a, on in zip("xyz", self.axes) if on])
        self.reset(bias_rad_s)

    def reset(self, bias_rad_s=None) -> None:
        """Start again from bias_rad_s (default zero), not at rest; also lifts a clamp."""
        b = np.zeros(3) if bias_rad_s is None else np.asarray(bias_rad_s, dtype=float).reshape(3)
        if not np.isfinite(b).all():
            raise ValueError(f"bias tracking: initial bias {b.tolist()} is not finite")
        self._bias = [float(v) if on else 0.0 for v, on in zip(b, self.axes)]
        self.state = "moving"
        self.reason = "no samples yet"
        self.rest_time_s = 0.0  # time at rest so far, s
        self.updates = 0  # increments applied since the reset
        self._t = None  # sensor time of the previous sample, s
        self._lp_gyro = None  # low-passed gyro, rad/s
        self._watch.restart()
        self._window: Window | None = None  # the rest test in force: the last window assessed
        self._rest_since = None  # sensor time from which the device has been at rest, s
        self._moved_t = -math.inf  # sensor time of the last sample seen moving, s
        self._pending = deque()  # (t, increment) waiting for confirm_s more rest

    @property
    def bias(self) -> np.ndarray:
        """The bias in force, rad/s (3,); zero on absent axes."""
        return np.array(self._bias)

    @property
    def bias_dps(self) -> list[float]:
        """The bias in force, deg/s, per axis x, y, z."""
        return [b / DEG for b in self._bias]

    def update(self, t_s, gyro, acc) -> np.ndarray:
        """One batch: t (n,) s, gyro (n, 3) rad/s, acc (n, 3) m/s² -> gyro - bias (n, 3) rad/s.

        Each sample gets the bias in force before it (as FusionOffset); non-finite samples are
        not at rest and come back non-finite.
        """
        t = np.asarray(t_s, dtype=float).reshape(-1)
        gyro = np.asarray(gyro, dtype=float).reshape(-1, 3)
        acc = np.asarray(acc, dtype=float).reshape(-1, 3)
        if not len(t) == len(gyro) == len(acc):
            raise ValueError(f"bias tracking: {len(t)} times, {len(gyro)} gyro and {len(acc)} acc samples")
        # Python scalars throughout: the state machine is sequential, and for the usual small batch a
        # numpy call per step would cost more than the arithmetic.
        used = []
        axes = [i for i, on in enumerate(self.axes) if on]  # the rest test sees the axes that exist
        for ti, g, a in zip(t.tolist(), gyro.tolist(), acc.tolist()):
            used.append(self._bias)  # replaced, never changed in place, by _step
            if math.isfinite(ti) and all(map(math.isfinite, g)) and all(map(math.isfinite, a)):
                self._step(ti, g, [x / STANDARD_GRAVITY for x in a], [g[i] / DEG for i in axes])
            else:
                self._restart("a non-finite sample")
        return gyro - np.array(used).reshape(-1, 3)

    # -- one sample ---------------------------------------------------------------------------------
    def _step(self, t: float, gyro, acc_g, gyro_dps) -> None:
        p = self.params
        dt = None if self._t is None else t - self._t
        self._t = t
        if dt is None or not 0.0 < dt <= p.max_dt_s:
            self._restart("start" if dt is None else f"a time step of {dt:.3g} s", t)
            self._watch.push(t, acc_g, gyro_dps)  # the first sample of the next window
            self._lp_gyro = list(gyro)
            return
        window = self._watch.push(t, acc_g, gyro_dps)
        if window is not None:
            self._window = window
        alpha = dt / (p.smoothing_s + dt)
        self._lp_gyro = [l + alpha * (g - l) for l, g in zip(self._lp_gyro, gyro)]
        for axis, g, b, on in zip("xyz", self._lp_gyro, self._bias, self.axes):
            if on and not abs(g - b) < p.threshold_dps * DEG:
                return self._not_at_rest(f"gyro {axis} {(g - b) / DEG:+.2f} deg/s beyond ±{p.threshold_dps:g}: "
                                         "the device is rotating", t)
        if self._window is None:
            return self._not_at_rest(f"less than {self.limits.window_s:g} s of samples to judge rest")
        if not self._window.still:
            return self._not_at_rest(self._window.reason, t)
        if self._rest_since is None:
            self._rest_since = max(self._window.t_start_s, self._moved_t)
        self.rest_time_s = t - self._rest_since
        self.reason = ""
        if self.state == "clamped":
            return
        if self.rest_time_s < p.rest_s:
            self.state = "settling"
            return
        self.state = "tracking"
        k = 2 * math.pi * p.cutoff_hz * dt
        self._pending.append((t, [k * (g - b) if on else 0.0 for g, b, on in zip(gyro, self._bias, self.axes)]))
        while self._pending and t - self._pending[0][0] >= p.confirm_s:
            _, inc = self._pending.popleft()
            self._bias = [b + d for b, d in zip(self._bias, inc)]
            self.updates += 1
            size = math.hypot(*self._bias)
            if size > p.max_bias_dps * DEG:
                self._bias = [b * (p.max_bias_dps * DEG / size) for b in self._bias]
                self.state = "clamped"
                self._pending.clear()
                return

    def _restart(self, reason: str, t: float | None = None) -> None:
        """A gap, a step back or a bad sample: the rest window starts again after it."""
        self._watch.restart()
        self._window = None
        self._not_at_rest(reason, t)

    def _not_at_rest(self, reason: str, moved_t: float | None = None) -> None:
        """Not at rest now (moved_t: the sensor time of a sample seen moving, else rest is just not known yet)."""
        self.reason = reason
        self.rest_time_s = 0.0
        self._rest_since = None
        self._pending.clear()  # increments not yet confirmed may hold the start of this motion
        if moved_t is not None:
            self._moved_t = moved_t
        if self.state != "clamped":
            self.state = "moving"
