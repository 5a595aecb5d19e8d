"""The bias tracker's per-sample state machine, compiled: in Python it cost about 35 µs a sample
(most of calibrate's time at 8 kHz), here it costs about 1.

track() runs bias.BiasTracker's rules over a batch and stops where Python has to act: when the rest
window is due to be assessed (stillness.assess, a tenth of a window apart) or when a buffer
needs more room. The state is a STATE record; a reason is kept as a code and a figure, and bias.py
turns it into words only when asked.
"""

import math

import numba
import numpy as np
from imubus_contract.units import DEG, STANDARD_GRAVITY

from .stillness import _EPS

MOVING, SETTLING, TRACKING, CLAMPED = range(4)  # the tracker's state: an index into bias.STATES
# Why the device is not at rest (AT_REST: it is).
AT_REST, NO_SAMPLES, START, TIME_STEP, NON_FINITE, GYRO, SHORT, WINDOW = range(8)
# Why track() returned: the batch is done, or Python has to assess the window or grow a buffer.
DONE, ASSESS, GROW_WINDOW, GROW_PENDING = range(4)
HOPS = 10  # assessments per window: a motion shows a tenth of a window late at most, at a tenth of the cost

STATE = np.dtype([
    ("bias", "<f8", 3),  # in force, rad/s
    ("lp_gyro", "<f8", 3),  # the gyro low-passed over smoothing_s, rad/s
    ("t", "<f8"),  # sensor time of the previous sample, s (nan: none yet)
    ("dt", "<f8"),  # the step to the sample being handled, s
    ("rest_since", "<f8"),  # sensor time from which the device has been at rest, s (nan: not at rest)
    ("moved_t", "<f8"),  # sensor time of the last sample seen moving, s
    ("rest_time", "<f8"),  # time at rest so far, s
    ("window_t0", "<f8"),  # first sample of the window in force, s (nan: none since the last restart)
    ("window_still", "<i8"),  # whether that window is at rest
    ("next_assess", "<f8"),  # sensor time of the window's next assessment, s
    ("w0", "<i8"), ("w1", "<i8"),  # the window's rows in its buffer: [w0, w1)
    ("p0", "<i8"), ("p1", "<i8"),  # the increments waiting for confirm_s more rest: [p0, p1)
    ("pushed", "<i8"),  # the sample track() resumes at is in the window already
    ("resumed_gyro", "<f8", 3),  # ...and its gyro reading, rad/s
    ("state", "<i8"), ("updates", "<i8"),
    ("reason", "<i8"), ("reason_axis", "<i8"), ("reason_value", "<f8"),  # the value: a step (s) or a rate (rad/s)
])

PARAMS = np.dtype([
    ("axes", "<i8", 3), ("threshold", "<f8"), ("rest_s", "<f8"), ("two_pi_cutoff", "<f8"), ("smoothing_s", "<f8"),
    ("confirm_s", "<f8"), ("max_bias", "<f8"), ("max_dt_s", "<f8"), ("window_s", "<f8"), ("hop_s", "<f8"),
])


def params(axes, bias, limits) -> np.ndarray:
    """The PARAMS record of BiasParams `bias` and StillLimits `limits` (rates in rad/s)."""
    p = np.zeros(1, dtype=PARAMS)
    p["axes"] = axes
    p["threshold"], p["max_bias"] = bias.threshold_dps * DEG, bias.max_bias_dps * DEG
    p["two_pi_cutoff"] = 2 * math.pi * bias.cutoff_hz
    for name in ("rest_s", "smoothing_s", "confirm_s", "max_dt_s"):
        p[name] = getattr(bias, name)
    p["window_s"], p["hop_s"] = limits.window_s, limits.window_s / HOPS * (1 - _EPS)
    return p


def reset(state: np.ndarray, bias_rad_s) -> None:
    """Start again from bias_rad_s (3,), not at rest, with no samples."""
    state[:] = 0
    s = state[0]
    s["bias"] = bias_rad_s
    s["t"] = s["rest_since"] = s["window_t0"] = math.nan
    s["moved_t"] = s["next_assess"] = -math.inf
    s["state"], s["reason"] = MOVING, NO_SAMPLES


@numba.njit(cache=True, error_model="numpy")
def _covers(t_first, t_last, n, window_s):
    """stillness.covers: whether n >= 2 samples from t_first to t_last (s) fill window_s."""
    return (t_last - t_first) * n / (n - 1) >= window_s * (1 - _EPS)


@numba.njit(cache=True, error_model="numpy")
def _not_at_rest(s, reason, moved_t):
    """Not at rest now; moved_t (nan: rest is just not known yet) is the time of a sample seen moving."""
    s.reason = reason
    s.rest_time = 0.0
    s.rest_since = math.nan
    s.p0 = s.p1 = 0  # increments not yet confirmed may hold the start of this motion
    if not math.isnan(moved_t):
        s.moved_t = moved_t
    if s.state != CLAMPED:
        s.state = MOVING


@numba.njit(cache=True, error_model="numpy")
def _restart(s, reason, moved_t):
    """A gap, a step back or a bad sample: the rest window starts again after it."""
    s.w0 = s.w1 = 0
    s.next_assess = -math.inf
    s.window_t0 = math.nan
    _not_at_rest(s, reason, moved_t)


@numba.njit(cache=True, error_model="numpy")
def _room(buf, lo, hi):
    """Whether rows [lo, hi) of buf leave room for one more row, once moved to the front (_front)."""
    return hi < buf.shape[0] or lo > 0


@numba.njit(cache=True, error_model="numpy")
def _front(buf, lo, hi):
    """Rows [lo, hi) of buf, moved to its front if it is full; their new (lo, hi)."""
    if hi < buf.shape[0]:
        return lo, hi
    # Row by row, front first (each row moves towards the front): a slice assignment compiles for seconds.
    for r in range(hi - lo):
        for c in range(buf.shape[1]):
            buf[r, c] = buf[lo + r, c]
    return 0, hi - lo


@numba.njit(cache=True, error_model="numpy")
def _push(s, p, win, t, acc, gyro):
    """Add a sample (t s, acc m/s², gyro rad/s) to the rest window, in g and deg/s; True if it is due to be assessed."""
    s.w0, s.w1 = _front(win, s.w0, s.w1)
    row = s.w1
    win[row, 0] = t
    for k in range(3):
        win[row, 1 + k] = acc[k] / STANDARD_GRAVITY
    col = 4
    for k in range(3):
        if p.axes[k]:
            win[row, col] = gyro[k] / DEG
            col += 1
    s.w1 = row + 1
    while s.w1 - s.w0 > 2 and _covers(win[s.w0 + 1, 0], t, s.w1 - s.w0 - 1, p.window_s):
        s.w0 += 1  # the newer samples alone fill the window
    m = s.w1 - s.w0
    if t < s.next_assess or m < 2 or not _covers(win[s.w0, 0], t, m, p.window_s):
        return False
    s.next_assess = t + p.hop_s
    return True


@numba.njit(cache=True, error_model="numpy")
def track(state, params, win, pend, t, t_unit, gyro, acc, corrected, start):
    """Samples start.. of t (n,) in units of 1/t_unit s (1.0: s; 1e9: ns), gyro (n, 3) rad/s, acc (n, 3) m/s²;
    corrected (n, 3) gets each gyro less the bias it had.

    corrected may be gyro itself. Returns (i, DONE) at the end, or (i, why) where Python must act before
    sample i goes on.
    """
    s, p = state[0], params[0]
    g = np.empty(3)  # sample i's gyro, read before corrected[i] is written
    for i in range(start, t.shape[0]):
        ti = t[i] / t_unit  # as numpy divides an array of ns by 1e9
        if s.pushed:
            s.pushed = 0  # resumed after the assessment: the rest of this sample's step
            g[:] = s.resumed_gyro  # corrected[i] (maybe gyro[i] itself) is written already
        else:
            for k in range(3):
                g[k] = gyro[i, k]
            if not _room(win, s.w0, s.w1):
                return i, GROW_WINDOW
            if not _room(pend, s.p0, s.p1):
                return i, GROW_PENDING
            for k in range(3):
                corrected[i, k] = g[k] - s.bias[k]
            finite = math.isfinite(ti)
            for k in range(3):
                finite = finite and math.isfinite(g[k]) and math.isfinite(acc[i, k])
            if not finite:
                _restart(s, NON_FINITE, math.nan)
                continue
            first = math.isnan(s.t)
            dt = ti - s.t
            s.t = ti
            if first or not 0.0 < dt <= p.max_dt_s:
                _restart(s, START if first else TIME_STEP, ti)
                s.reason_value = dt
                _push(s, p, win, ti, acc[i], g)  # the first sample of the next window
                for k in range(3):
                    s.lp_gyro[k] = g[k]
                continue
            s.dt = dt
            if _push(s, p, win, ti, acc[i], g):
                s.pushed = 1
                s.resumed_gyro[:] = g
                return i, ASSESS
        dt = s.dt
        alpha = dt / (p.smoothing_s + dt)
        rotating = False
        for k in range(3):
            s.lp_gyro[k] += alpha * (g[k] - s.lp_gyro[k])
        for k in range(3):
            if p.axes[k] and not abs(s.lp_gyro[k] - s.bias[k]) < p.threshold:
                _not_at_rest(s, GYRO, ti)
                s.reason_axis, s.reason_value = k, s.lp_gyro[k] - s.bias[k]
                rotating = True
                break
        if rotating:
            continue
        if math.isnan(s.window_t0):
            _not_at_rest(s, SHORT, math.nan)
            continue
        if not s.window_still:
            _not_at_rest(s, WINDOW, ti)
            continue
        if math.isnan(s.rest_since):
            s.rest_since = max(s.window_t0, s.moved_t)
        s.rest_time = ti - s.rest_since
        s.reason = AT_REST
        if s.state == CLAMPED:
            continue
        if s.rest_time < p.rest_s:
            s.state = SETTLING
            continue
        s.state = TRACKING
        gain = p.two_pi_cutoff * dt
        s.p0, s.p1 = _front(pend, s.p0, s.p1)
        row = s.p1
        pend[row, 0] = ti
        for k in range(3):
            pend[row, 1 + k] = gain * (g[k] - s.bias[k]) if p.axes[k] else 0.0
        s.p1 = row + 1
        # An increment is applied once confirm_s more rest has followed it.
        while s.p0 < s.p1 and ti - pend[s.p0, 0] >= p.confirm_s:
            for k in range(3):
                s.bias[k] += pend[s.p0, 1 + k]
            s.p0 += 1
            s.updates += 1
            size = math.sqrt(s.bias[0] ** 2 + s.bias[1] ** 2 + s.bias[2] ** 2)
            if size > p.max_bias:
                for k in range(3):
                    s.bias[k] *= p.max_bias / size
                s.state = CLAMPED
                s.p0 = s.p1 = 0
                break
    return t.shape[0], DONE
