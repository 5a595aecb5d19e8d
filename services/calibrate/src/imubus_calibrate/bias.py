"""Online gyro-bias tracking at rest: x-io Fusion's FusionOffset, guarded by the shared rest test.

FusionOffset: once every gyro axis (after the bias) has stayed below a threshold for a while,
bias <- bias + k·(gyro - bias) with k = 2π·f_c·dt, a first-order low-pass of corner f_c.
The threshold is applied to the gyro low-passed over smoothing_s, so that the noise and the
quantisation of a coarse ADC (1.6 deg/s a count on the seed's board) do not keep restarting the
rest timer. A gyro threshold alone takes a slow rotation (a few deg/s) for bias, so the device
must also be at rest by the one definition of stillness.py (gyro and accelerometer steady, the
accelerometer's direction not turning, |acc| near 1 g), applied to the last window of samples
every tenth of a window. Rest is counted from the start of that window, or from the last sample
seen moving if later. An increment is applied only once confirm_s more rest has followed it, so
the first moments of a motion, before the window has seen it, are discarded rather than learnt.
|bias| is clamped at max_bias_dps, where tracking stops: a zero rate that far off needs a new
zero-rate measurement, not a slow correction.

A rotation about the vertical does not move the accelerometer's direction, so it cannot be told
from a bias on that axis; it is bounded by the gyro threshold and the clamp only.

The rules run sample by sample, compiled (bias_kernel.py); the rest test is stillness.assess.
"""

import math
from dataclasses import dataclass, fields

import numpy as np
from imubus_contract import messages
from imubus_contract.units import DEG

from . import bias_kernel as kernel
from .stillness import StillLimits, Window, assess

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
    state is one of STATES; reason says why the device is not at rest. The rest test is assessed
    over the last window of samples a tenth of a window apart (window: the latest assessed).
    """

    def __init__(self, axes=(True, True, True), params: BiasParams = BiasParams(), bias_rad_s=None,
                 limits: StillLimits = StillLimits()):
        self.axes = tuple(bool(a) for a in axes)
        if len(self.axes) != 3 or not any(self.axes):
            raise ValueError(f"bias tracking: axes must name 3 flags with at least one set, got {axes!r}")
        self.params = params
        self.limits = limits
        self._names = [a for a, on in zip("xyz", self.axes) if on]
        self._params = kernel.params(self.axes, params, limits)
        self._state = np.zeros(1, dtype=kernel.STATE)
        self._state_code = self._state["state"]  # a view: the service reads it after every batch
        self._win = np.empty((256, 4 + len(self._names)))  # the rest window's rows: t s, acc g, gyro deg/s
        self._pending = np.empty((256, 4))  # increments waiting for confirm_s more rest: t s, rad/s
        self.reset(bias_rad_s)
        # Load (or compile) the kernel now for the arrays it is given: seconds, and a CALIBRATED batch's fields.
        self.update(np.empty(0), np.empty((0, 3)), np.empty((0, 3)))
        self.correct(messages.empty(messages.Kind.CALIBRATED, 0))

    def reset(self, bias_rad_s=None) -> None:
        """Start again from bias_rad_s (default zero), not at rest; also lifts a clamp."""
        b = np.zeros(3) if bias_rad_s is None else np.asarray(bias_rad_s, dtype=float).reshape(3)
        if not np.isfinite(b).all():
            raise ValueError(f"bias tracking: initial bias {b.tolist()} is not finite")
        kernel.reset(self._state, np.where(self.axes, b, 0.0))
        self.window: Window | None = None

    @property
    def bias(self) -> np.ndarray:
        """The bias in force, rad/s (3,); zero on absent axes."""
        return self._state[0]["bias"].copy()

    @property
    def bias_dps(self) -> list[float]:
        """The bias in force, deg/s, per axis x, y, z."""
        return [b / DEG for b in self._state[0]["bias"].tolist()]

    @property
    def state(self) -> str:
        """One of STATES."""
        return STATES[self._state_code[0]]

    @property
    def rest_time_s(self) -> float:
        """Time at rest so far, s."""
        return float(self._state[0]["rest_time"])

    @property
    def updates(self) -> int:
        """Increments applied since the reset."""
        return int(self._state[0]["updates"])

    @property
    def reason(self) -> str:
        """Why the device is not at rest ('' when it is)."""
        s, p = self._state[0], self.params
        code, value = int(s["reason"]), float(s["reason_value"])
        if code == kernel.GYRO:
            return (f"gyro {'xyz'[int(s['reason_axis'])]} {value / DEG:+.2f} deg/s beyond ±{p.threshold_dps:g}: "
                    "the device is rotating")
        if code == kernel.TIME_STEP:
            return f"a time step of {value:.3g} s"
        if code == kernel.WINDOW:
            return self.window.reason
        if code == kernel.SHORT:
            return f"less than {self.limits.window_s:g} s of samples to judge rest"
        return {kernel.AT_REST: "", kernel.NO_SAMPLES: "no samples yet", kernel.START: "start",
                kernel.NON_FINITE: "a non-finite sample"}[code]

    def update(self, t, gyro, acc) -> np.ndarray:
        """One batch: t (n,) s (float) or ns (integer), gyro (n, 3) rad/s, acc (n, 3) m/s² -> gyro - bias (n, 3)
        rad/s.

        Each sample gets the bias in force before it (as FusionOffset); non-finite samples are
        not at rest and come back non-finite. The fields of a CALIBRATED batch go in as they are
        (t_sensor_ns, gyro, acc), without copies.
        """
        t = np.asarray(t).reshape(-1)
        unit = 1e9 if t.dtype.kind in "iu" else 1.0
        if unit == 1.0:
            t = t.astype(np.float64, copy=False)
        gyro = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
        acc = np.asarray(acc, dtype=np.float64).reshape(-1, 3)
        if not len(t) == len(gyro) == len(acc):
            raise ValueError(f"bias tracking: {len(t)} times, {len(gyro)} gyro and {len(acc)} acc samples")
        corrected = np.empty((len(t), 3))
        self._track(t, unit, gyro, acc, corrected, *kernel.track(*self.kernel_args, t, unit, gyro, acc, corrected, 0))
        return corrected

    @property
    def kernel_args(self) -> tuple:
        """(state, params, window, pending): what kernel.track() works on, for a caller that runs it itself."""
        return self._state, self._params, self._win, self._pending

    def correct(self, records: np.ndarray) -> None:
        """update() on CALIBRATED records, their gyro corrected in place: the live path, without copies."""
        gyro = records["gyro"]
        self.resume(records, *kernel.track(*self.kernel_args, records["t_sensor_ns"], 1e9, gyro, records["acc"],
                                           gyro, 0))

    def resume(self, records: np.ndarray, i: int, why: int) -> None:
        """Go on with correct() of records where kernel.track() stopped, at sample i, for why."""
        if why != kernel.DONE:
            gyro = records["gyro"]
            self._track(records["t_sensor_ns"], 1e9, gyro, records["acc"], gyro, i, why)

    def _track(self, t, unit, gyro, acc, corrected, i: int, why: int) -> None:
        """What Python does where the kernel stopped (assess the window, grow a buffer), and the kernel again from
        sample i, until the batch is done."""
        while why != kernel.DONE:
            s = self._state[0]
            if why == kernel.ASSESS:
                rows = self._win[s["w0"]:s["w1"]]  # (the window's arrays are views of them: only its figures last)
                self.window = assess(rows[:, 0], rows[:, 1:4], rows[:, 4:], self.limits, self._names)
                s["window_t0"], s["window_still"] = self.window.t_start_s, self.window.still
            elif why == kernel.GROW_WINDOW:
                self._win = np.concatenate([self._win, np.empty_like(self._win)])
            else:
                self._pending = np.concatenate([self._pending, np.empty_like(self._pending)])
            i, why = kernel.track(*self.kernel_args, t, unit, gyro, acc, corrected, i)
