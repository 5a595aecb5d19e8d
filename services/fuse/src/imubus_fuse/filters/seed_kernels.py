"""Compiled batch loop of the improved seed filters (starlino_dcm .. starlino_plus), one kernel for all.

The readable formulation lives in the filter classes (starlino_dcm.py and the files building on
it); this module repeats it step for step over whole arrays, with the base class's input guard,
so that run_batch() equals update() sample by sample. A configuration array switches the
features: fixed weight or time constant, adaptive accelerometer trust, gyro-bias learning.
"""

import math

import numba
import numpy as np
from imubus_contract.messages import ACC_IGNORED, GAP, GYRO_SKIPPED, HAS_BIAS, INPUT_REJECTED

from .base import MAX_ACC, MAX_GYRO, REASONS

STANDARD_GRAVITY = 9.80665  # m/s²; the accelerometer's "1 g"
SMALL_ANGLE = 1e-4  # rad; below it the Rodrigues coefficients come from their series (error < 1e-18)

# Configuration array: one float per entry (NaN or 0 switches a feature off).
C_MAX_DT, C_W_GYRO, C_TAU_ACC, C_ADAPTIVE, C_NORM_SCALE, C_NORM_REJECT, C_TAU_CHANGE, C_JERK_SCALE, \
    C_JERK_REJECT, C_BIAS, C_TAU_BIAS, C_BIAS_MAX, C_BIAS_Z, C_TAU_MEAN = range(14)
CONFIG_SIZE = 14
# State array: initialised flag, Rest (3), gyro bias rad/s (3), the accelerometer's mean over the
# last tau_change (g, 3) and over the last tau_mean (g, 3), both turned with the gyro.
S_INIT, S_UP, S_BIAS, S_MEAN_ACC, S_EARTH_ACC = 0, 1, 4, 7, 10
STATE_SIZE = 13

(R_GYRO_NONFINITE, R_ACC_NONFINITE, R_ACC_ZERO, R_ACC_ABSURD, R_GYRO_ABSURD, R_TIME_NOT_INCREASING,
 R_TIME_JUMP, R_NUMERIC) = range(8)
if REASONS != ("gyro_nonfinite", "acc_nonfinite", "acc_zero", "acc_absurd", "gyro_absurd",
               "time_not_increasing", "time_jump", "numeric"):
    raise ImportError("filters.base.REASONS changed: update the kernel's reason indices")


def config(max_dt: float, *, w_gyro: float = math.nan, tau_acc: float = math.nan, adaptive: bool = False,
           norm_scale: float = math.inf, norm_reject: float = math.inf, tau_change: float = 1.0,
           jerk_scale: float = math.inf, jerk_reject: float = math.inf, bias: bool = False,
           tau_bias: float = math.inf, bias_max: float = 0.0, bias_z: bool = False,
           tau_mean: float = 0.0) -> np.ndarray:
    """The kernel's configuration array; w_gyro (fixed weight) or tau_acc (s) must be given."""
    c = np.zeros(CONFIG_SIZE)
    c[C_MAX_DT], c[C_W_GYRO], c[C_TAU_ACC] = max_dt, w_gyro, tau_acc
    c[C_ADAPTIVE], c[C_NORM_SCALE], c[C_NORM_REJECT] = adaptive, norm_scale, norm_reject
    c[C_TAU_CHANGE], c[C_JERK_SCALE], c[C_JERK_REJECT] = tau_change, jerk_scale, jerk_reject
    c[C_BIAS], c[C_TAU_BIAS], c[C_BIAS_MAX], c[C_BIAS_Z] = bias, tau_bias, bias_max, bias_z
    c[C_TAU_MEAN] = tau_mean
    return c


@numba.njit(cache=True)
def _norm3(x, y, z):
    """|(x, y, z)| without overflow or underflow (as math.hypot)."""
    m = max(abs(x), abs(y), abs(z))
    if m == 0.0 or not math.isfinite(m):
        return m
    x, y, z = x / m, y / m, z / m
    return m * math.sqrt(x * x + y * y + z * z)


@numba.njit(cache=True)
def _rotate(v, tx, ty, tz):
    """v turned in place by the rotation vector (tx, ty, tz) rad (Rodrigues)."""
    theta2 = tx * tx + ty * ty + tz * tz
    theta = math.sqrt(theta2)
    if theta < SMALL_ANGLE:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    cx, cy, cz = ty * v[2] - tz * v[1], tz * v[0] - tx * v[2], tx * v[1] - ty * v[0]  # t × v
    dx, dy, dz = ty * cz - tz * cy, tz * cx - tx * cz, tx * cy - ty * cx  # t × (t × v)
    v[0], v[1], v[2] = v[0] + a * cx + b * dx, v[1] + a * cy + b * dy, v[2] + a * cz + b * dz


@numba.njit(cache=True)
def _normalise(v):
    n = _norm3(v[0], v[1], v[2])
    v[0], v[1], v[2] = v[0] / n, v[1] / n, v[2] / n


@numba.njit(cache=True)
def _initialise(s, ax, ay, az):
    n = _norm3(ax, ay, az)
    s[S_UP], s[S_UP + 1], s[S_UP + 2] = ax / n, ay / n, az / n
    for m in (S_MEAN_ACC, S_EARTH_ACC):
        s[m], s[m + 1], s[m + 2] = ax / STANDARD_GRAVITY, ay / STANDARD_GRAVITY, az / STANDARD_GRAVITY
    s[S_INIT] = 1.0


@numba.njit(cache=True)
def _acc_trust(c, s, ax, ay, az, dt):
    """Weight factor (0: rejected, 1: full) of this accelerometer reading; moves the mean acc on."""
    gx, gy, gz = ax / STANDARD_GRAVITY, ay / STANDARD_GRAVITY, az / STANDARD_GRAVITY
    off_g = abs(_norm3(gx, gy, gz) - 1.0)
    m = S_MEAN_ACC
    jerk = _norm3(gx - s[m], gy - s[m + 1], gz - s[m + 2]) / c[C_TAU_CHANGE]
    alpha = -math.expm1(-dt / c[C_TAU_CHANGE])
    s[m] += alpha * (gx - s[m])
    s[m + 1] += alpha * (gy - s[m + 1])
    s[m + 2] += alpha * (gz - s[m + 2])
    if off_g > c[C_NORM_REJECT] or jerk > c[C_JERK_REJECT]:
        return 0.0
    return 1.0 / (1.0 + (off_g / c[C_NORM_SCALE]) ** 2 + (jerk / c[C_JERK_SCALE]) ** 2)


@numba.njit(cache=True)
def _advance(c, s, gyro_ok, wx, wy, wz, acc_ok, ax, ay, az, dt):
    """One step of an initialised filter (inputs already guarded); returns the step's flags."""
    up = s[S_UP:S_UP + 3]
    flags = 0
    if gyro_ok:
        # d(up)/dt = -ω × up: over dt, up turns by the rotation vector -(ω - bias)·dt.
        tx, ty, tz = -(wx - s[S_BIAS]) * dt, -(wy - s[S_BIAS + 1]) * dt, -(wz - s[S_BIAS + 2]) * dt
        _rotate(up, tx, ty, tz)
        _normalise(up)
        if c[C_ADAPTIVE] != 0.0:
            _rotate(s[S_MEAN_ACC:S_MEAN_ACC + 3], tx, ty, tz)
        if c[C_TAU_MEAN] > 0.0:
            _rotate(s[S_EARTH_ACC:S_EARTH_ACC + 3], tx, ty, tz)
    if not acc_ok:
        return flags
    trust = _acc_trust(c, s, ax, ay, az, dt) if c[C_ADAPTIVE] != 0.0 else 1.0
    if c[C_TAU_MEAN] > 0.0:
        # Racc from the mean specific force in the earth frame: the linear acceleration averages out.
        m, alpha = S_EARTH_ACC, -math.expm1(-dt / c[C_TAU_MEAN])
        s[m] += alpha * (ax / STANDARD_GRAVITY - s[m])
        s[m + 1] += alpha * (ay / STANDARD_GRAVITY - s[m + 1])
        s[m + 2] += alpha * (az / STANDARD_GRAVITY - s[m + 2])
        if _norm3(s[m], s[m + 1], s[m + 2]) > 0.0:
            ax, ay, az = s[m], s[m + 1], s[m + 2]
    if trust == 0.0:
        return flags  # the reading is judged not to be gravity (ACC_IGNORED is kept for untrusted input)
    if math.isnan(c[C_W_GYRO]):
        alpha = -math.expm1(-dt * trust / c[C_TAU_ACC])  # 1 - exp(-dt/tau)
    else:
        alpha = 1.0 / (1.0 + c[C_W_GYRO])
    gx, gy, gz = up[0], up[1], up[2]  # Rgyro
    n = _norm3(ax, ay, az)
    ex, ey, ez = alpha * ax / n + (1.0 - alpha) * gx, alpha * ay / n + (1.0 - alpha) * gy, \
        alpha * az / n + (1.0 - alpha) * gz
    if _norm3(ex, ey, ez) == 0.0:
        ex, ey, ez = gx, gy, gz
    up[0], up[1], up[2] = ex, ey, ez
    _normalise(up)
    if c[C_BIAS] != 0.0 and gyro_ok:
        # The correction turned Rgyro onto Rest by the rotation vector Rest × Rgyro (small angle):
        # a persistent correction is a gyro bias, integrated with the time constant tau_bias. A
        # correction faster than the largest bias believed in is a transient, not counted.
        b, lim = S_BIAS, c[C_BIAS_MAX]
        kx, ky, kz = up[1] * gz - up[2] * gy, up[2] * gx - up[0] * gz, up[0] * gy - up[1] * gx
        if _norm3(kx, ky, kz) <= lim * dt:
            s[b] = min(lim, max(-lim, s[b] - kx / c[C_TAU_BIAS]))
            s[b + 1] = min(lim, max(-lim, s[b + 1] - ky / c[C_TAU_BIAS]))
            if c[C_BIAS_Z] != 0.0:
                s[b + 2] = min(lim, max(-lim, s[b + 2] - kz / c[C_TAU_BIAS]))
    return flags


@numba.njit(cache=True)
def run(c, s, gyro, acc, dt, acc_trusted, gyro_trusted, up_out, bias_out, flags_out, counts):
    """The filter over n samples from state s (updated in place); the base class's update() per sample.

    dt[i] is the time since the previous sample (dt[0]: since the last accepted one); a rejected
    sample's time is carried over, so each step sees the time since the last accepted sample.
    """
    has_bias = HAS_BIAS if c[C_BIAS] != 0.0 else 0
    pending = 0.0
    for i in range(gyro.shape[0]):
        step_dt = pending + dt[i]
        g_ok, a_ok = gyro_trusted[i], acc_trusted[i]
        wx, wy, wz = (gyro[i, 0], gyro[i, 1], gyro[i, 2]) if g_ok else (0.0, 0.0, 0.0)
        ax, ay, az = acc[i, 0], acc[i, 1], acc[i, 2]
        reason = -1
        if g_ok:
            if not (math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wz)):
                reason = R_GYRO_NONFINITE
            elif _norm3(wx, wy, wz) > MAX_GYRO:
                reason = R_GYRO_ABSURD
        if reason < 0 and a_ok:
            if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
                reason = R_ACC_NONFINITE
            else:
                norm = _norm3(ax, ay, az)
                if norm == 0.0:
                    reason = R_ACC_ZERO
                elif norm > MAX_ACC:
                    reason = R_ACC_ABSURD
        if reason < 0 and s[S_INIT] != 0.0 and not (step_dt > 0.0) and not (step_dt < -c[C_MAX_DT]):
            reason = R_TIME_NOT_INCREASING
        flags = has_bias
        if reason >= 0:
            counts[reason] += 1
            pending = step_dt
            flags |= INPUT_REJECTED
        else:
            pending = 0.0
            if not a_ok:
                flags |= ACC_IGNORED
            if not g_ok:
                flags |= GYRO_SKIPPED
            if s[S_INIT] != 0.0 and (step_dt > c[C_MAX_DT] or step_dt < -c[C_MAX_DT]):
                counts[R_TIME_JUMP] += 1
                s[S_INIT] = 0.0
                flags |= GAP
            if s[S_INIT] == 0.0:
                if a_ok:
                    _initialise(s, ax, ay, az)
                flags |= GYRO_SKIPPED
            else:
                bx, by, bz = s[S_UP], s[S_UP + 1], s[S_UP + 2]
                flags |= _advance(c, s, g_ok, wx, wy, wz, a_ok, ax, ay, az, step_dt)
                n = _norm3(s[S_UP], s[S_UP + 1], s[S_UP + 2])
                if not (math.isfinite(n) and abs(n - 1.0) < 1e-9):
                    # As the base class: restart from the last good state, as if the accelerometer read it.
                    counts[R_NUMERIC] += 1
                    s[:] = 0.0
                    _initialise(s, bx, by, bz)
                    flags |= INPUT_REJECTED
        up_out[i, 0], up_out[i, 1], up_out[i, 2] = s[S_UP], s[S_UP + 1], s[S_UP + 2]
        bias_out[i, 0], bias_out[i, 1], bias_out[i, 2] = s[S_BIAS], s[S_BIAS + 1], s[S_BIAS + 2]
        flags_out[i] = flags
