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

import numpy as np

from . import driver
from .base import Params, param, register
from .geometry import kernel, normalise4, rotate_body, up_from_quat
from .lowpass import butterworth, hold, lowpass


@dataclass(frozen=True)
class InertialParams(Params):
    """Time constants, thresholds and bias-noise targets of the almost-inertial low-pass filter."""

    tau_acc: float = param(3.0, unit="s", gt=0.0,
                           help="time constant of the accelerometer low-pass in the almost-inertial frame while the "
                                "sensor is accelerated: longer averages out longer translations, but lets a gyro "
                                "error act for longer")
    tau_min: float = param(1.0, unit="s", gt=0.0,
                           help="the time constant when there is no linear acceleration (only the gyro's errors then "
                                "matter); tau_min >= tau_acc: always tau_acc")
    motion_level: float = param(0.5, unit="m/s²", gt=0.0,
                                help="rms linear acceleration (seen in the almost-inertial frame) at which the time "
                                     "constant is halfway from tau_min to tau_acc")
    bias_sigma_init_dps: float = param(0.5, unit="deg/s", ge=0.0,
                                       help="bias uncertainty at start (a calibrated gyro)")
    bias_walk_dps: float = param(0.1, unit="deg/s", gt=0.0, help="the bias may drift by this over bias_forgetting")
    bias_forgetting: float = param(100.0, unit="s", gt=0.0, help="time over which the bias drifts by bias_walk_dps")
    bias_sigma_motion_dps: float = param(0.1, unit="deg/s", gt=0.0,
                                         help="settled bias uncertainty while moving: sets how much a motion "
                                              "measurement weighs")
    bias_sigma_rest_dps: float = param(0.03, unit="deg/s", gt=0.0, help="settled bias uncertainty at rest")
    vertical_weight: float = param(1e-4, ge=0.0,
                                   help="weight (relative to a motion measurement) of the pseudo-measurement holding "
                                        "the unobservable vertical bias at zero")
    bias_max_dps: float = param(2.0, unit="deg/s", ge=0.0, help="the bias estimate is clipped to ±this per axis")
    motion_window: float = param(1.0, unit="s", gt=0.0,
                                 help="time constant of the running linear-acceleration level (a couple of periods "
                                      "of a hand's motion)")
    rest_gyro_dps: float = param(2.0, unit="deg/s", gt=0.0,
                                 help="at rest the rate stays within this of its rest_tau mean")
    rest_acc: float = param(0.5, unit="m/s²", gt=0.0,
                            help="at rest the accelerometer stays within this of its rest_tau mean")
    rest_time: float = param(1.5, unit="s", gt=0.0,
                             help="that long within both before the gyro reading counts as the bias")
    rest_tau: float = param(0.5, unit="s", gt=0.0, help="averaging time of the rest detector (a few tremor periods)")
    gyro_z_absent: bool = param(False,
                                help="the gyro has no Z axis (a GYRO_Z_ABSENT stream): gz is taken as 0 and no Z "
                                     "bias is estimated")


# q_g: sensor to I; q_a: I to earth (no yaw); bias (rad/s) and its covariance; the Butterworth states
# x[n-1], x[n-2], y[n-1], y[n-2] of the accelerometer in I (m/s², per axis), of the horizontal rows of
# R(q)·b̂ (rad/s) and of R(q) itself; the rest detector's rest_tau means of gyro (rad/s) and acc (m/s²)
# and the time at rest (s); the running mean square of the linear acceleration in I (m²/s⁴); the time
# (s) and accelerometer samples since the filter (re)started.
STATE = driver.state_dtype(("q_g", 4), ("q_a", 4), ("bias", 3), ("bias_cov", (3, 3)), ("acc_lp", (3, 4)),
                           ("bias_lp", (2, 4)), ("rot_lp", (9, 4)), ("rest_gyro", 3), ("rest_acc", 3),
                           ("rest_time", ()), ("motion", ()), ("warm_time", ()), ("warm_samples", ()))
@kernel
def _lp_or_mean(z, x, coef, count):
    """The Butterworth, or while warming up (count > 0) the mean of the count inputs so far, held in its states.

    A start from the mean of the first tau_acc seconds is not thrown by one bad first reading.
    """
    if count <= 0.0:
        return lowpass(z, x, coef)
    m = z[2] + (x - z[2]) / count
    hold(z, m)
    return m


@kernel
def _rot(q, v, out):
    """out = R(q)·v for a unit quaternion q (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = (1 - 2 * (y * y + z * z)) * v[0] + 2 * (x * y - w * z) * v[1] + 2 * (x * z + w * y) * v[2]
    out[1] = 2 * (x * y + w * z) * v[0] + (1 - 2 * (x * x + z * z)) * v[1] + 2 * (y * z - w * x) * v[2]
    out[2] = 2 * (x * z - w * y) * v[0] + 2 * (y * z + w * x) * v[1] + (1 - 2 * (x * x + y * y)) * v[2]


@kernel
def _mul(a, b, out):
    """out = a ⊗ b."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    normalise4(aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
               aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw, out)


@kernel
def _matrix(q, out):
    """out (3×3) = R(q)."""
    unit = np.zeros(3)
    col = np.empty(3)
    for j in range(3):
        unit[:] = 0.0
        unit[j] = 1.0
        _rot(q, unit, col)
        out[0, j], out[1, j], out[2, j] = col[0], col[1], col[2]


@kernel
def _init(s, p, gyro, acc):
    """q_g from one reading (the yaw-zero attitude), q_a = 1, the low-pass at that reading; bias kept."""
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    ux, uy, uz = acc[0] / n, acc[1] / n, acc[2] / n
    roll = math.atan2(uy, uz)
    pitch = math.atan2(-ux, math.hypot(uy, uz))
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    s.q_g[0], s.q_g[1], s.q_g[2], s.q_g[3] = cr * cp, sr * cp, cr * sp, -sr * sp
    s.q_a[0], s.q_a[1], s.q_a[2], s.q_a[3] = 1.0, 0.0, 0.0, 0.0
    for i in range(3):
        hold(s.acc_lp[i], n if i == 2 else 0.0)
        s.rest_acc[i] = acc[i]
        s.rest_gyro[i] = 0.0
    q6 = np.empty(4)
    _mul(s.q_a, s.q_g, q6)
    rb = np.empty(3)
    _rot(q6, s.bias, rb)
    for i in range(2):
        hold(s.bias_lp[i], rb[i])
    H = np.empty((3, 3))
    _matrix(q6, H)
    for k in range(9):
        hold(s.rot_lp[k], H[k // 3, k % 3])
    s.rest_time = 0.0
    s.motion = 0.0
    s.warm_time = s.warm_samples = 0.0


@kernel
def _rest(s, p, gyro, acc, dt):
    """Whether the sensor has been at rest for rest_time: gyro and acc within thresholds of their means."""
    k = -math.expm1(-dt / p.rest_tau)
    dg = da = 0.0
    gm, am = s.rest_gyro, s.rest_acc
    axes = 2 if p.gyro_z_absent != 0.0 else 3  # a missing z channel says nothing about rest
    for i in range(3):
        am[i] += k * (acc[i] - am[i])
        da += (acc[i] - am[i]) ** 2
    for i in range(axes):
        gm[i] += k * (gyro[i] - gm[i])
        dg += (gyro[i] - gm[i]) ** 2
    mean_rate = 0.0
    for i in range(axes):
        mean_rate = max(mean_rate, abs(gm[i]))
    if dg < p.rest_gyro * p.rest_gyro and da < p.rest_acc * p.rest_acc and mean_rate < p.rest_gyro:
        s.rest_time += dt
    else:
        s.rest_time = 0.0
    return s.rest_time >= p.rest_time


@kernel
def _bias_update(s, H, e, w):
    """Kalman update of the bias with measurement rows H (3×3), innovation e (3,), variances w (3,)."""
    P = s.bias_cov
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
        s.bias[i] += K[i, 0] * e[0] + K[i, 1] * e[1] + K[i, 2] * e[2]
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


@kernel
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """Gyro strapdown into I; with a trusted accelerometer: low-pass in I, inclination correction, bias update."""
    zabs = p.gyro_z_absent != 0.0
    b = s.bias
    if has_gyro:
        rotate_body(s.q_g, gyro[0] - b[0], gyro[1] - b[1], 0.0 if zabs else gyro[2] - b[2], dt)
    if not has_acc:
        return 0
    a_i = np.empty(3)
    _rot(s.q_g, acc, a_i)
    # In I gravity stands still: what the reading adds to the low-pass output is linear acceleration.
    lin2 = 0.0
    for i in range(3):
        lin2 += (a_i[i] - s.acc_lp[i, 2]) ** 2
    s.motion += -math.expm1(-dt / p.motion_window) * (lin2 - s.motion)
    tau = p.tau_acc
    if p.tau_min < tau:
        x = s.motion / (s.motion + p.motion_level * p.motion_level)
        tau = p.tau_min + (tau - p.tau_min) * x
    coef = np.empty(5)
    butterworth(tau, dt, coef)
    s.warm_time += dt
    s.warm_samples += 1.0
    # Warming up: the initialising reading counts as the first of the mean.
    count = s.warm_samples + 1.0 if s.warm_time < p.tau_acc else 0.0
    lp = np.empty(3)
    for i in range(3):
        lp[i] = _lp_or_mean(s.acc_lp[i], a_i[i], coef, count)
    a_e = np.empty(3)
    _rot(s.q_a, lp, a_e)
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
        _mul(c, s.q_a, qa)
        s.q_a[:] = qa
    # Gyro bias: the Kalman filter on b, its noises in physical units.
    q6 = np.empty(4)
    _mul(s.q_a, s.q_g, q6)
    # The correction answers LP(R·b): with b constant that is LP(R)·b, so H = LP(R).
    H = np.empty((3, 3))
    _matrix(q6, H)
    rb = np.empty(3)
    _rot(q6, b, rb)
    blp0 = _lp_or_mean(s.bias_lp[0], rb[0], coef, count)
    blp1 = _lp_or_mean(s.bias_lp[1], rb[1], coef, count)
    for k in range(9):
        H[k // 3, k % 3] = _lp_or_mean(s.rot_lp[k], H[k // 3, k % 3], coef, count)
    for i in range(3):
        rb[i] = H[i, 0] * b[0] + H[i, 1] * b[1] + H[i, 2] * b[2]
    if zabs:
        for i in range(3):
            H[i, 2] = 0.0
    P = s.bias_cov
    v = p.bias_walk * p.bias_walk / p.bias_forgetting * dt  # variance gained per step (rad²/s²)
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
            e[i] = s.rest_gyro[i] - b[i]
        if zabs:
            e[2] = 0.0
        pr = p.bias_sigma_rest * p.bias_sigma_rest
        w[:] = pr * pr / v + pr  # the steady-state variance under this measurement is then pr
        if zabs:
            w[2] = 1e30
        _bias_update(s, H, e, w)
    elif has_gyro and count == 0.0:
        # (While warming up, the corrections remove the start's error, not a bias.)
        e[0] = -corr[0] / dt + blp0 - rb[0]
        e[1] = -corr[1] / dt + blp1 - rb[1]
        e[2] = -rb[2]
        pm = p.bias_sigma_motion * p.bias_sigma_motion
        wm = pm * pm / v + pm
        w[0] = w[1] = wm
        w[2] = wm / p.vertical_weight if p.vertical_weight > 0.0 else 1e30
        lim = p.bias_max
        for i in range(3):
            e[i] = min(max(e[i], -lim), lim)  # also bounds what the first, large corrections can do
        _bias_update(s, H, e, w)
    lim = p.bias_max
    p0 = p.bias_sigma_init * p.bias_sigma_init
    for i in range(3):
        b[i] = min(max(b[i], -lim), lim)
        P[i, i] = min(P[i, i], p0)
    if zabs:
        b[2] = 0.0
        for i in range(3):
            P[2, i] = P[i, 2] = 0.0
    return 0


@kernel
def _output(s, o):
    _mul(s.q_a, s.q_g, o.q)
    up_from_quat(o.q, o.up)
    o.bias[:] = s.bias


@kernel
def _loop(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, True)


@kernel
def _records(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
    return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts, True, t_last, before)


@register
class Inertial(driver.KernelFilter):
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
    STATE = STATE
    has_bias = True
    _loop = _loop
    _records = _records

    def fresh(self, s) -> None:
        s["q_g"][0] = s["q_a"][0] = 1.0
        axes = 2 if self.params.gyro_z_absent else 3
        sigma = self.params.si()["bias_sigma_init"]
        s["bias_cov"][range(axes), range(axes)] = sigma * sigma
