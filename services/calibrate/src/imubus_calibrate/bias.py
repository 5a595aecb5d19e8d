"""Online gyro-bias tracking at rest: x-io Fusion's FusionOffset, guarded by the accelerometer.

FusionOffset: once every gyro axis (after the bias) has stayed below a threshold for a while,
bias <- bias + k·(gyro - bias) with k = 2π·f_c·dt, a first-order low-pass of corner f_c.
The threshold is applied to the gyro low-passed over smoothing_s, so that the noise and the
quantisation of a coarse ADC (1.6 deg/s a count on the seed's board) do not keep restarting the
rest timer. A gyro threshold alone takes a slow rotation (a few deg/s) for bias, so rest also
requires the accelerometer to agree: |acc| near 1 g, and its (smoothed) direction within max_tilt_deg of
where it was at most rest_s earlier. An increment is applied only once confirm_s more rest has
followed it, so the first moments of a motion, before the accelerometer has seen it, are
discarded rather than learnt. |bias| is clamped at max_bias_dps, where tracking stops: a zero
rate that far off needs a new zero-rate measurement, not a slow correction.

A rotation about the vertical does not move the accelerometer's direction, so it cannot be told
from a bias on that axis; it is bounded by the gyro threshold and the clamp only.
"""

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

DEG = math.pi / 180.0  # rad per degree
STANDARD_GRAVITY = 9.80665  # m/s² per g
STATES = ("moving", "settling", "tracking", "clamped")


@dataclass(frozen=True)
class BiasParams:
    """When the device counts as at rest, and how fast the bias follows (sensor time, s)."""

    threshold_dps: float = 3.0  # every gyro axis (smoothed, bias removed) below this, deg/s (FusionOffset's 3)
    rest_s: float = 3.0  # ...for this long before the bias adapts, s
    cutoff_hz: float = 0.02  # corner frequency of the adaptation (FusionOffset's 0.02 Hz: τ ≈ 8 s)
    max_tilt_deg: float = 0.5  # the smoothed acc direction moves less than this over rest_s, deg
    acc_tol_g: float = 0.1  # every |acc| within 1 g ± this, g
    smoothing_s: float = 0.25  # time constant of the low-pass on gyro and acc before the rest tests, s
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
    and keep a zero bias. state is one of STATES; reason says why the device is not at rest.
    """

    def __init__(self, axes=(True, True, True), params: BiasParams = BiasParams(), bias_rad_s=None):
        self.axes = tuple(bool(a) for a in axes)
        if len(self.axes) != 3 or not any(self.axes):
            raise ValueError(f"bias tracking: axes must name 3 flags with at least one set, got {axes!r}")
        self.params = params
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
        self._lp = None  # low-passed acc, m/s²
        self._anchor = None  # unit direction of _lp at _anchor_t
        self._anchor_t = 0.0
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
        used = np.zeros((len(t), 3))
        finite = (np.isfinite(t) & np.isfinite(gyro).all(axis=1) & np.isfinite(acc).all(axis=1)).tolist()
        norm_g = (np.linalg.norm(acc, axis=1) / STANDARD_GRAVITY).tolist()
        # Python scalars in the loop: the state machine is sequential, and per-sample numpy
        # indexing would cost more than the arithmetic.
        for i, (ti, g, a, ok, ng) in enumerate(zip(t.tolist(), gyro.tolist(), acc.tolist(), finite, norm_g)):
            used[i] = self._bias
            if ok:
                self._step(ti, g, a, ng)
            else:
                self._not_at_rest("a non-finite sample")
        return gyro - used

    # -- one sample ---------------------------------------------------------------------------------
    def _step(self, t: float, gyro, acc, norm_g: float) -> None:
        p = self.params
        dt = None if self._t is None else t - self._t
        self._t = t
        if dt is None or not 0.0 < dt <= p.max_dt_s:
            self._lp, self._lp_gyro = list(acc), list(gyro)
            self._not_at_rest("start" if dt is None else f"a time step of {dt:.3g} s")
            return
        alpha = dt / (p.smoothing_s + dt)
        lp = self._lp = [l + alpha * (a - l) for l, a in zip(self._lp, acc)]
        self._lp_gyro = [l + alpha * (g - l) for l, g in zip(self._lp_gyro, gyro)]
        for axis, g, b, on in zip("xyz", self._lp_gyro, self._bias, self.axes):
            if on and not abs(g - b) < p.threshold_dps * DEG:
                return self._not_at_rest(f"gyro {axis} {(g - b) / DEG:+.2f} deg/s beyond ±{p.threshold_dps:g}")
        if not abs(norm_g - 1.0) <= p.acc_tol_g:
            return self._not_at_rest(f"|acc| {norm_g:.3f} g outside 1 ± {p.acc_tol_g:g} g")
        n = math.hypot(*lp)
        up = [v / n for v in lp] if n > 0 else [0.0, 0.0, 1.0]
        if self._anchor is None:
            self._anchor, self._anchor_t = up, t
        tilt = _angle_deg(up, self._anchor)
        if tilt > p.max_tilt_deg:
            return self._not_at_rest(f"acc direction moved {tilt:.2f} deg in {t - self._anchor_t:.2f} s "
                                     f"(more than {p.max_tilt_deg:g})")
        if t - self._anchor_t >= p.rest_s:
            self._anchor, self._anchor_t = up, t  # the test always spans at most the last rest_s
        self.rest_time_s += dt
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

    def _not_at_rest(self, reason: str) -> None:
        self.reason = reason
        self.rest_time_s = 0.0
        self._pending.clear()  # increments not yet confirmed may hold the start of this motion
        self._anchor = None
        if self.state != "clamped":
            self.state = "moving"


def _angle_deg(u, v) -> float:
    """Angle between unit vectors u and v, deg (atan2 form: exact near 0)."""
    cx = u[1] * v[2] - u[2] * v[1]
    cy = u[2] * v[0] - u[0] * v[2]
    cz = u[0] * v[1] - u[1] * v[0]
    return math.degrees(math.atan2(math.hypot(cx, cy, cz), u[0] * v[0] + u[1] * v[1] + u[2] * v[2]))
