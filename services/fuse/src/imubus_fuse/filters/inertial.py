"""Inclination from the accelerometer low-passed in an almost-inertial frame, with a Kalman gyro-bias estimate.

The gyro (bias removed) is integrated into q_g, the rotation from the sensor to a frame I that
would be inertial if the gyro were perfect. Each accelerometer reading is turned into I and
low-passed there by a 2nd-order Butterworth filter. In I gravity is constant while a linear
acceleration integrates to a bounded change of velocity, so the low-passed vector is gravity,
delayed by nothing the gyro saw: a rotation does not lag, a translation averages out. The
inclination correction q_a (I to earth, no yaw) turns that vector onto earth z every sample. The
output is q = q_a ⊗ q_g, sensor to earth, yaw integrated.

The time constant trades two errors: a linear acceleration leaves ~Δv / (g·τ), a gyro error ε
leaves ~ε·τ. What the reading adds to the low-pass output in I is linear acceleration (gravity
does not move there), so its running rms says which error dominates: τ goes from tau_min (still
or only turning: the gyro's errors are all that is left) to tau_acc (accelerated well beyond
motion_level).

The correction is a rotation rate c/dt. A gyro bias b makes I turn at R(q)·b in earth
coordinates, and the correction answers with the low-passed version of it, so
-c/dt + LP(R(q)·b̂) measures the horizontal rows of LP(R(q))·b (the vertical row is unobservable
and is only weakly held at zero). A three-state Kalman filter on b takes these measurements
during motion and the low-passed gyro reading itself at rest (gyro and accelerometer steady for
rest_time). Its noises are set from physical targets: the bias may drift by bias_walk over
bias_forgetting, and the measurement variances are chosen so that the bias uncertainty settles
at bias_sigma_motion (moving) or bias_sigma_rest (at rest), which keeps the estimator's time
constants in seconds at any sample rate.

This is the structure of VQF's 6D filter (Laidig & Seel 2023), written for variable sample
intervals, with the time constant adapted to the measured linear acceleration.
"""

import math
from dataclasses import dataclass

import numba
import numpy as np
from imubus_contract.messages import INPUT_REJECTED

from .base import Params, param, register
from .kernels import INIT, STEP, CompiledFilter, is_unit, normalise4, rotate_body, up_from_quat

DEG = math.pi / 180.0


@dataclass(frozen=True)
class InertialParams(Params):
    """Time constants, thresholds and bias-noise targets of the almost-inertial low-pass filter."""

    tau_acc: float = param(3.0, gt=0.0, help="s; time constant of the accelerometer low-pass in the almost-inertial "
                                             "frame while the sensor is accelerated: longer averages out longer "
                                             "translations, but lets a gyro error act for longer")
    tau_min: float = param(1.0, gt=0.0, help="s; the time constant when there is no linear acceleration (only the "
                                             "gyro's errors then matter); tau_min >= tau_acc: always tau_acc")
    motion_level: float = param(0.5, gt=0.0, help="m/s²; rms linear acceleration (seen in the almost-inertial frame) "
                                                  "at which the time constant is halfway from tau_min to tau_acc")
    bias_sigma_init: float = param(0.5, ge=0.0, help="deg/s; bias uncertainty at start (a calibrated gyro)")
    bias_walk: float = param(0.1, gt=0.0, help="deg/s; the bias may drift by this over bias_forgetting")
    bias_forgetting: float = param(100.0, gt=0.0, help="s; time over which the bias drifts by bias_walk")
    bias_sigma_motion: float = param(0.1, gt=0.0, help="deg/s; settled bias uncertainty while moving: sets how "
                                                       "much a motion measurement weighs")
    bias_sigma_rest: float = param(0.03, gt=0.0, help="deg/s; settled bias uncertainty at rest")
    vertical_weight: float = param(1e-4, ge=0.0, help="weight (relative to a motion measurement) of the pseudo-"
                                                      "measurement holding the unobservable vertical bias at zero")
    bias_max: float = param(2.0, ge=0.0, help="deg/s; the bias estimate is clipped to ±this per axis")
    motion_window: float = param(1.0, gt=0.0, help="s; time constant of the running linear-acceleration level "
                                                   "(a couple of periods of a hand's motion)")
    rest_gyro: float = param(2.0, gt=0.0, help="deg/s; at rest the rate stays within this of its rest_tau mean")
    rest_acc: float = param(0.5, gt=0.0, help="m/s²; at rest the accelerometer stays within this of its rest_tau mean")
    rest_time: float = param(1.5, gt=0.0, help="s; that long within both before the gyro reading counts as the bias")
    rest_tau: float = param(0.5, gt=0.0, help="s; averaging time of the rest detector (a few tremor periods)")
    gyro_z_absent: bool = param(False, help="the gyro has no Z axis (a GYRO_Z_ABSENT stream): gz is taken as 0 and "
                                            "no Z bias is estimated")


# p indices
(_TAU, _TMIN, _ML, _MWIN, _BS0, _BV, _BSM, _BSR, _VW, _BMAX, _RG, _RA, _RT, _RTAU, _ZABS) = range(15)
# s layout
_QG, _QA, _B, _P = 0, 4, 8, 11  # q_g (4), q_a (4), bias rad/s (3), bias covariance 3×3 row-major (9)
_LP = 20  # 3 channels × 4 Butterworth states: the accelerometer in I (m/s²)
_BLP = 32  # 2 channels × 4 Butterworth states: the horizontal rows of R(q)·b̂ (rad/s)
_RLP = 40  # 9 channels × 4 Butterworth states: R(q) low-passed like the accelerometer
_RGYR, _RACC, _RTIME = 76, 79, 82  # rest detector: rest_tau means of gyro and acc, time at rest (s)
_LLEV = 83  # running mean of the squared linear acceleration in I, m²/s⁴
_WARM, _NWARM = 84, 85  # time (s) and accelerometer samples since the filter (re)started
_SIZE = 86
SQRT2 = math.sqrt(2.0)


@numba.njit(cache=True)
def _butter(tau, dt, coef):
    """2nd-order Butterworth low-pass of time constant tau (s) at interval dt: b0, b1, b2, a1, a2 (bilinear)."""
    fc = SQRT2 / (2.0 * math.pi * tau)  # Hz; VQF's choice: the step response settles like a first order of tau
    c = math.tan(math.pi * min(fc * dt, 0.49))  # a cut-off above Nyquist: almost no filtering
    d = c * c + SQRT2 * c + 1.0
    b0 = c * c / d
    coef[0], coef[1], coef[2] = b0, 2.0 * b0, b0
    coef[3], coef[4] = 2.0 * (c * c - 1.0) / d, (1.0 - SQRT2 * c + c * c) / d


@numba.njit(cache=True)
def _lp(s, k, x, coef):
    """One sample x through the Butterworth whose states are s[k:k+4] = x[n-1], x[n-2], y[n-1], y[n-2].

    Direct form I: its state does not depend on the coefficients, so a changing dt changes the
    filter, not its memory.
    """
    y = coef[0] * x + coef[1] * s[k] + coef[2] * s[k + 1] - coef[3] * s[k + 2] - coef[4] * s[k + 3]
    s[k + 1], s[k] = s[k], x
    s[k + 3], s[k + 2] = s[k + 2], y
    return y


@numba.njit(cache=True)
def _lp_hold(s, k, x):
    """The Butterworth at rest at input x (its DC gain is 1)."""
    s[k] = s[k + 1] = s[k + 2] = s[k + 3] = x


@numba.njit(cache=True)
def _lp_or_mean(s, k, x, coef, count):
    """The Butterworth, or while warming up (count > 0) the mean of the count inputs so far, held in its states.

    A start from the mean of the first tau_acc seconds is not thrown by one bad first reading.
    """
    if count <= 0.0:
        return _lp(s, k, x, coef)
    m = s[k + 2] + (x - s[k + 2]) / count
    _lp_hold(s, k, m)
    return m


@numba.njit(cache=True)
def _rot(q, v, out):
    """out = R(q)·v for a unit quaternion q (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = (1 - 2 * (y * y + z * z)) * v[0] + 2 * (x * y - w * z) * v[1] + 2 * (x * z + w * y) * v[2]
    out[1] = 2 * (x * y + w * z) * v[0] + (1 - 2 * (x * x + z * z)) * v[1] + 2 * (y * z - w * x) * v[2]
    out[2] = 2 * (x * z - w * y) * v[0] + 2 * (y * z + w * x) * v[1] + (1 - 2 * (x * x + y * y)) * v[2]


@numba.njit(cache=True)
def _mul(a, b, out):
    """out = a ⊗ b."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    normalise4(aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
               aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw, out)


@numba.njit(cache=True)
def _matrix(q, out):
    """out (3×3) = R(q)."""
    unit = np.zeros(3)
    col = np.empty(3)
    for j in range(3):
        unit[:] = 0.0
        unit[j] = 1.0
        _rot(q, unit, col)
        out[0, j], out[1, j], out[2, j] = col[0], col[1], col[2]


@numba.njit(cache=True)
def _fresh(s, p):
    s[:] = 0.0
    s[_QG] = s[_QA] = 1.0
    for i in range(3):
        if i < 2 or p[_ZABS] == 0.0:
            s[_P + 4 * i] = p[_BS0] * p[_BS0]


@numba.njit(cache=True)
def _init(s, p, acc):
    """q_g from one reading (the yaw-zero attitude), q_a = 1, the low-pass at that reading; bias kept."""
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    ux, uy, uz = acc[0] / n, acc[1] / n, acc[2] / n
    roll = math.atan2(uy, uz)
    pitch = math.atan2(-ux, math.hypot(uy, uz))
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    s[_QG], s[_QG + 1], s[_QG + 2], s[_QG + 3] = cr * cp, sr * cp, cr * sp, -sr * sp
    s[_QA], s[_QA + 1], s[_QA + 2], s[_QA + 3] = 1.0, 0.0, 0.0, 0.0
    for i in range(3):
        _lp_hold(s, _LP + 4 * i, n if i == 2 else 0.0)
        s[_RACC + i] = acc[i]
        s[_RGYR + i] = 0.0
    q6 = np.empty(4)
    _mul(s[_QA:_QA + 4], s[_QG:_QG + 4], q6)
    rb = np.empty(3)
    _rot(q6, s[_B:_B + 3], rb)
    for i in range(2):
        _lp_hold(s, _BLP + 4 * i, rb[i])
    H = np.empty((3, 3))
    _matrix(q6, H)
    for k in range(9):
        _lp_hold(s, _RLP + 4 * k, H[k // 3, k % 3])
    s[_RTIME] = 0.0
    s[_LLEV] = 0.0
    s[_WARM] = s[_NWARM] = 0.0


@numba.njit(cache=True)
def _rest(s, p, gyro, acc, dt):
    """Whether the sensor has been at rest for rest_time: gyro and acc within thresholds of their means."""
    k = -math.expm1(-dt / p[_RTAU])
    dg = da = 0.0
    axes = 2 if p[_ZABS] != 0.0 else 3  # a missing z channel says nothing about rest
    for i in range(3):
        s[_RACC + i] += k * (acc[i] - s[_RACC + i])
        da += (acc[i] - s[_RACC + i]) ** 2
    for i in range(axes):
        s[_RGYR + i] += k * (gyro[i] - s[_RGYR + i])
        dg += (gyro[i] - s[_RGYR + i]) ** 2
    mean_rate = 0.0
    for i in range(axes):
        mean_rate = max(mean_rate, abs(s[_RGYR + i]))
    if dg < p[_RG] * p[_RG] and da < p[_RA] * p[_RA] and mean_rate < p[_RG]:
        s[_RTIME] += dt
    else:
        s[_RTIME] = 0.0
    return s[_RTIME] >= p[_RT]


@numba.njit(cache=True)
def _bias_update(s, H, e, w):
    """Kalman update of the bias with measurement rows H (3×3), innovation e (3,), variances w (3,)."""
    P = s[_P:_P + 9].reshape(3, 3)
    PHt = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            PHt[i, j] = P[i, 0] * H[j, 0] + P[i, 1] * H[j, 1] + P[i, 2] * H[j, 2]
    S = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            S[i, j] = H[i, 0] * PHt[0, j] + H[i, 1] * PHt[1, j] + H[i, 2] * PHt[2, j] + (w[i] if i == j else 0.0)
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, f, g = S[1, 1], S[1, 2], S[2, 2]
    det = a * (d * g - f * f) - b * (b * g - f * c) + c * (b * f - d * c)
    Si = np.empty((3, 3))
    Si[0, 0], Si[0, 1], Si[0, 2] = (d * g - f * f) / det, (c * f - b * g) / det, (b * f - c * d) / det
    Si[1, 1], Si[1, 2], Si[2, 2] = (a * g - c * c) / det, (b * c - a * f) / det, (a * d - b * b) / det
    Si[1, 0], Si[2, 0], Si[2, 1] = Si[0, 1], Si[0, 2], Si[1, 2]
    K = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            K[i, j] = PHt[i, 0] * Si[0, j] + PHt[i, 1] * Si[1, j] + PHt[i, 2] * Si[2, j]
    for i in range(3):
        s[_B + i] += K[i, 0] * e[0] + K[i, 1] * e[1] + K[i, 2] * e[2]
    # P = P - K H P, symmetrised
    KHP = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            KHP[i, j] = K[i, 0] * PHt[j, 0] + K[i, 1] * PHt[j, 1] + K[i, 2] * PHt[j, 2]
    for i in range(3):
        for j in range(i, 3):
            v = 0.5 * (P[i, j] - KHP[i, j] + P[j, i] - KHP[j, i])
            P[i, j] = v
            P[j, i] = v


@numba.njit(cache=True)
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """Gyro strapdown into I; with a trusted accelerometer: low-pass in I, inclination correction, bias update."""
    zabs = p[_ZABS] != 0.0
    b = s[_B:_B + 3]
    if has_gyro:
        rotate_body(s[_QG:_QG + 4], gyro[0] - b[0], gyro[1] - b[1], 0.0 if zabs else gyro[2] - b[2], dt)
    if not has_acc:
        return 0
    a_i = np.empty(3)
    _rot(s[_QG:_QG + 4], acc, a_i)
    # In I gravity stands still: what the reading adds to the low-pass output is linear acceleration.
    lin2 = 0.0
    for i in range(3):
        lin2 += (a_i[i] - s[_LP + 4 * i + 2]) ** 2
    s[_LLEV] += -math.expm1(-dt / p[_MWIN]) * (lin2 - s[_LLEV])
    tau = p[_TAU]
    if p[_TMIN] < tau:
        x = s[_LLEV] / (s[_LLEV] + p[_ML] * p[_ML])
        tau = p[_TMIN] + (tau - p[_TMIN]) * x
    coef = np.empty(5)
    _butter(tau, dt, coef)
    s[_WARM] += dt
    s[_NWARM] += 1.0
    # Warming up: the initialising reading counts as the first of the mean.
    count = s[_NWARM] + 1.0 if s[_WARM] < p[_TAU] else 0.0
    lp = np.empty(3)
    for i in range(3):
        lp[i] = _lp_or_mean(s, _LP + 4 * i, a_i[i], coef, count)
    a_e = np.empty(3)
    _rot(s[_QA:_QA + 4], lp, a_e)
    n = math.sqrt(a_e[0] * a_e[0] + a_e[1] * a_e[1] + a_e[2] * a_e[2])
    corr = np.zeros(2)  # the correction's rotation vector (earth x, y), rad
    if n > 0.0:
        ex, ey, ez = a_e[0] / n, a_e[1] / n, a_e[2] / n
        c = np.empty(4)
        qw = math.sqrt(max(0.5 * (ez + 1.0), 0.0))
        if qw > 1e-6:
            c[0], c[1], c[2], c[3] = qw, 0.5 * ey / qw, -0.5 * ex / qw, 0.0
        else:
            c[0], c[1], c[2], c[3] = 0.0, 1.0, 0.0, 0.0  # upside down: half a turn about x
        half = math.sqrt(c[1] * c[1] + c[2] * c[2])
        if half > 0.0:
            angle = 2.0 * math.atan2(half, c[0])
            corr[0], corr[1] = angle * c[1] / half, angle * c[2] / half
        qa = np.empty(4)
        _mul(c, s[_QA:_QA + 4], qa)
        s[_QA:_QA + 4] = qa
    # Gyro bias: the Kalman filter on b, its noises in physical units.
    q6 = np.empty(4)
    _mul(s[_QA:_QA + 4], s[_QG:_QG + 4], q6)
    # The correction answers LP(R·b): with b constant that is LP(R)·b, so H = LP(R).
    H = np.empty((3, 3))
    _matrix(q6, H)
    rb = np.empty(3)
    _rot(q6, b, rb)
    blp0 = _lp_or_mean(s, _BLP, rb[0], coef, count)
    blp1 = _lp_or_mean(s, _BLP + 4, rb[1], coef, count)
    for k in range(9):
        H[k // 3, k % 3] = _lp_or_mean(s, _RLP + 4 * k, H[k // 3, k % 3], coef, count)
    for i in range(3):
        rb[i] = H[i, 0] * b[0] + H[i, 1] * b[1] + H[i, 2] * b[2]
    if zabs:
        for i in range(3):
            H[i, 2] = 0.0
    P = s[_P:_P + 9].reshape(3, 3)
    v = p[_BV] * dt  # variance gained per step (rad²/s²)
    for i in range(3):
        if i < 2 or not zabs:
            P[i, i] += v
    rest = has_gyro and _rest(s, p, gyro, acc, dt)
    e = np.empty(3)
    w = np.empty(3)
    if rest:
        for i in range(3):
            for j in range(3):
                H[i, j] = 1.0 if i == j else 0.0
            e[i] = s[_RGYR + i] - b[i]
        if zabs:
            e[2] = 0.0
        pr = p[_BSR] * p[_BSR]
        w[:] = pr * pr / v + pr  # the steady-state variance under this measurement is then pr
        if zabs:
            w[2] = 1e30
        _bias_update(s, H, e, w)
    elif has_gyro and count == 0.0:
        # (While warming up, the corrections remove the start's error, not a bias.)
        e[0] = -corr[0] / dt + blp0 - rb[0]
        e[1] = -corr[1] / dt + blp1 - rb[1]
        e[2] = -rb[2]
        pm = p[_BSM] * p[_BSM]
        wm = pm * pm / v + pm
        w[0] = w[1] = wm
        w[2] = wm / p[_VW] if p[_VW] > 0.0 else 1e30
        lim = p[_BMAX]
        for i in range(3):
            e[i] = min(max(e[i], -lim), lim)  # also bounds what the first, large corrections can do
        _bias_update(s, H, e, w)
    lim = p[_BMAX]
    p0 = p[_BS0] * p[_BS0]
    for i in range(3):
        s[_B + i] = min(max(s[_B + i], -lim), lim)
        P[i, i] = min(P[i, i], p0)
    if zabs:
        s[_B + 2] = 0.0
        for i in range(3):
            P[2, i] = P[i, 2] = 0.0
    return 0


@numba.njit(cache=True)
def _out(s, up, q, bias):
    _mul(s[_QA:_QA + 4], s[_QG:_QG + 4], q)
    up_from_quat(q, up)
    bias[:] = s[_B:_B + 3]


@numba.njit(cache=True)
def _run(s, p, action, gyro, acc, dt, acc_ok, gyro_ok, up, q, bias, step_flags):
    """The batch loop: INIT/STEP samples move the state, the others republish it; returns numeric restarts."""
    numeric = 0
    before = np.empty(3)
    for i in range(len(action)):
        a = action[i]
        if a == INIT:
            _init(s, p, acc[i])
        elif a == STEP:
            _out(s, before, q[i], bias[i])
            step_flags[i] = _step(s, p, gyro[i], acc[i], gyro_ok[i], acc_ok[i], dt[i])
            _out(s, up[i], q[i], bias[i])
            if not (is_unit(up[i]) and np.all(np.isfinite(s))):
                numeric += 1
                _fresh(s, p)
                _init(s, p, before)
                step_flags[i] |= INPUT_REJECTED
        _out(s, up[i], q[i], bias[i])
    return numeric


@register
class Inertial(CompiledFilter):
    """Accelerometer low-passed in the gyro's almost-inertial frame, with rest and motion gyro-bias estimation.

    Assumes that linear accelerations integrate to bounded velocity changes (they average out over
    tau_acc seconds, whatever their size), a gyro whose bias drifts slowly, and a roughly constant
    gyro scale (a rotation is trusted to the gyro for about tau_acc). Choose it for hand-held or
    moving sensors with translations, shaking and taps, and a gyro good to a fraction of a deg/s
    over tau_acc. A 2-axis gyro (GYRO_Z_ABSENT) wants gyro_z_absent=true: whatever gz carries is
    ignored and no Z bias is estimated or applied. The turn about the sensor's z is then simply
    missing from I, which is harmless while the sensor does not turn about its own z when tilted
    (the board's usual motions, the simulator's scripts), but a sustained turn about z at a tilt
    makes I rotate and the estimate fail: for such motion choose kalman with gyro_z_absent=true,
    which treats that rate as unknown. Yaw is integrated (no yaw reference).
    """

    name = "inertial"
    Params = InertialParams
    HAS_BIAS = True
    STATE_SIZE = _SIZE
    native_quaternion = True
    _k_fresh, _k_init, _k_step, _k_out, _k_run = _fresh, _init, _step, _out, _run

    def _params(self) -> np.ndarray:
        p = self.params
        walk = p.bias_walk * DEG
        return np.array([p.tau_acc, p.tau_min, p.motion_level, p.motion_window, p.bias_sigma_init * DEG,
                         walk * walk / p.bias_forgetting, p.bias_sigma_motion * DEG, p.bias_sigma_rest * DEG,
                         p.vertical_weight, p.bias_max * DEG, p.rest_gyro * DEG, p.rest_acc, p.rest_time, p.rest_tau,
                         1.0 if p.gyro_z_absent else 0.0])

    def _publish(self) -> None:
        super()._publish()
        if not np.all(np.isfinite(self._s)):
            self._up_t = (math.nan,) * 3  # a broken state: update()'s safety net catches it
