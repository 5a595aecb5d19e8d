"""A Kalman filter on the gravity direction with gyro-bias states and robust accelerometer updates.

State x = [u, b]: u the unit "up" vector in the sensor frame, b the gyro bias (rad/s).
Prediction: u turns against the bias-corrected rate, u' = exp(-[(ω - b)·dt]×)·u, so
F = [[R, -dt·[u']×], [0, I]]; the gyro's white noise (density N, rad/s/√Hz) moves u across
itself, Q_uu = N²·dt·(I - u'u'ᵀ), and the bias walks, Q_bb = N_b²·dt·I.
Measurement: z = acc / |acc| = u + v. Linear acceleration, not the sensor's noise, is what
makes the accelerometer wrong, and it is coloured: a disturbance of std σ_a (m/s²) with a
correlation time τ acts like white noise of variance σ_a²·2τ / dt per sample, which keeps the
filter's time constants in seconds at any rate. |acc| ≠ g is direct evidence of a larger
disturbance: σ_a² + (|acc| - g)². Innovations beyond `huber` standard deviations are
down-weighted (Huber), so taps and shocks move the estimate by a bounded amount. The estimate is
renormalised after each update and its covariance projected onto the tangent plane of u.
"""

import math
from dataclasses import dataclass

import numpy as np
from imubus_contract.units import STANDARD_GRAVITY as G

from . import driver
from .base import Params, param, register
from .geometry import kernel, quat_from_up


@dataclass(frozen=True)
class KalmanParams(Params):
    """Noise model of the gravity Kalman filter, in physical units."""

    gyro_noise: float = param(0.003, unit="rad/s/√Hz", gt=0.0,
                              help="effective gyro error density: white noise plus the bias instability and "
                                   "vibration of a consumer MEMS gyro")
    gyro_scale_error: float = param(0.003, unit="√s", ge=0.0,
                                    help="rate-proportional gyro error (scale factor, misalignment): adds "
                                         "(this·|ω|)² to the noise density²")
    bias_walk: float = param(3e-4, unit="rad/s/√s", ge=0.0, help="gyro bias random walk")
    bias_sigma: float = param(0.02, unit="rad/s", ge=0.0, help="uncertainty of the bias at start (a calibrated gyro)")
    bias_max: float = param(0.1, unit="rad/s", ge=0.0, help="the bias estimate is clipped to ±this per axis")
    acc_noise: float = param(0.003, unit="m/s²/√Hz", gt=0.0, help="accelerometer noise density")
    motion_acc: float = param(0.5, unit="m/s²", ge=0.0, help="std of the linear acceleration of ordinary motion")
    motion_tau: float = param(0.5, unit="s", gt=0.0, help="correlation time of that linear acceleration")
    motion_window: float = param(2.0, unit="s", gt=0.0,
                                 help="time constant of the running estimate of the current linear-acceleration "
                                      "level, from |acc| - g")
    rest_gyro: float = param(0.035, unit="rad/s", gt=0.0,
                             help="at rest the rate stays within this of its 0.5 s mean (and of zero, bias removed); "
                                  "0.035 = 2 deg/s")
    rest_acc: float = param(0.5, unit="m/s²", gt=0.0,
                            help="at rest the accelerometer stays within this of its 0.5 s mean")
    rest_time: float = param(1.5, unit="s", gt=0.0,
                             help="that long within both before the gyro reading counts as the bias")
    huber: float = param(3.0, gt=0.0, help="innovations beyond this many standard deviations are down-weighted")
    init_sigma_deg: float = param(10.0, unit="deg", gt=0.0, le=180.0,
                                  help="tilt uncertainty of the initialising reading")
    gyro_z_absent: bool = param(False,
                                help="the gyro has no Z axis (a GYRO_Z_ABSENT stream): gz is ignored and the unknown "
                                     "Z rate enters as noise")
    unmeasured_rate_noise: float = param(3.0, unit="rad/s/√Hz", gt=0.0,
                                         help="noise standing in for a rate that is not measured (the Z axis of a "
                                              "2-axis gyro, a saturated gyro)")


# x: up (3, unit, sensor frame) and gyro bias (3, rad/s); P its covariance; disturbance: running mean of
# (|acc| - g)², m²/s⁴; the rest detector's 0.5 s means of gyro (rad/s) and acc (m/s²) and time at rest (s).
STATE = driver.state_dtype(("x", 6), ("P", (6, 6)), ("disturbance", ()), ("gyro_mean", 3), ("acc_mean", 3),
                           ("rest_time", ()))
REST_TAU = 0.5  # s; the averaging time of the rest detector (a few tremor periods)


@kernel
def _init(s, p, gyro, acc):
    """u from the reading; the bias and its variance are the sensor's and stay; tilt covariance reset."""
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    u = s.x[0:3]
    u[0], u[1], u[2] = acc[0] / n, acc[1] / n, acc[2] / n
    P = s.P
    s0 = p.init_sigma * p.init_sigma
    for i in range(6):
        for j in range(6):
            if i < 3 or j < 3:
                P[i, j] = 0.0
    for i in range(3):
        for j in range(3):
            P[i, j] = s0 * ((1.0 if i == j else 0.0) - u[i] * u[j])
    s.gyro_mean[:] = 0.0
    s.acc_mean[:] = acc
    s.rest_time = 0.0


@kernel
def _predict(s, p, gyro, has_gyro, dt):
    u = s.x[0:3]
    b = s.x[3:6]
    P = s.P
    zabs = p.gyro_z_absent != 0.0
    F = np.eye(6)
    Q = np.zeros((6, 6))
    if has_gyro:
        wx, wy = gyro[0] - b[0], gyro[1] - b[1]
        wz = 0.0 if zabs else gyro[2] - b[2]
        # u' = R(-θ)·u, Rodrigues; R(-θ) is also ∂u'/∂u.
        tx, ty, tz = -wx * dt, -wy * dt, -wz * dt
        a = math.sqrt(tx * tx + ty * ty + tz * tz)
        if a < 1e-12:
            sa, one_c = 1.0, 0.5  # sin(a)/a and (1 - cos a)/a² in the limit
        else:
            sa, one_c = math.sin(a) / a, (1.0 - math.cos(a)) / (a * a)
        R = np.empty((3, 3))
        K = np.array([[0.0, -tz, ty], [tz, 0.0, -tx], [-ty, tx, 0.0]])
        for i in range(3):
            for j in range(3):
                kk = 0.0
                for m in range(3):
                    kk += K[i, m] * K[m, j]
                R[i, j] = (1.0 if i == j else 0.0) + sa * K[i, j] + one_c * kk
        nu = np.empty(3)
        for i in range(3):
            nu[i] = R[i, 0] * u[0] + R[i, 1] * u[1] + R[i, 2] * u[2]
        n = math.sqrt(nu[0] * nu[0] + nu[1] * nu[1] + nu[2] * nu[2])
        u[0], u[1], u[2] = nu[0] / n, nu[1] / n, nu[2] / n
        for i in range(3):
            for j in range(3):
                F[i, j] = R[i, j]
        # ∂u'/∂b = -dt·[u']× (a larger bias turns u' the other way)
        F[0, 4], F[0, 5] = dt * u[2], -dt * u[1]
        F[1, 3], F[1, 5] = -dt * u[2], dt * u[0]
        F[2, 3], F[2, 4] = dt * u[1], -dt * u[0]
        if zabs:
            F[0, 5] = F[1, 5] = F[2, 5] = 0.0
        rate = math.sqrt(gyro[0] * gyro[0] + gyro[1] * gyro[1] + (0.0 if zabs else gyro[2] * gyro[2]))
        q = (p.gyro_noise * p.gyro_noise + (p.gyro_scale_error * rate) ** 2) * dt
        for i in range(3):
            for j in range(3):
                Q[i, j] = q * ((1.0 if i == j else 0.0) - u[i] * u[j])
        qb = p.bias_walk * p.bias_walk * dt
        Q[3, 3] = Q[4, 4] = qb
        if not zabs:
            Q[5, 5] = qb
        if zabs:
            # The unmeasured Z rate turns u about the sensor's z: along c = u × e_z.
            qz = p.unmeasured_rate_noise * p.unmeasured_rate_noise * dt
            cx, cy = u[1], -u[0]
            Q[0, 0] += qz * cx * cx
            Q[0, 1] += qz * cx * cy
            Q[1, 0] += qz * cx * cy
            Q[1, 1] += qz * cy * cy
    else:
        # No usable gyro: u stays, every rate is unknown.
        qu = p.unmeasured_rate_noise * p.unmeasured_rate_noise * dt
        for i in range(3):
            for j in range(3):
                Q[i, j] = qu * ((1.0 if i == j else 0.0) - u[i] * u[j])
    FP = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            acc_ = 0.0
            for m in range(6):
                acc_ += F[i, m] * P[m, j]
            FP[i, j] = acc_
    for i in range(6):
        for j in range(6):
            acc_ = 0.0
            for m in range(6):
                acc_ += FP[i, m] * F[j, m]
            P[i, j] = acc_ + Q[i, j]


@kernel
def _inv3(A, out):
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    out[0, 0], out[0, 1], out[0, 2] = (e * i - f * h) / det, (c * h - b * i) / det, (b * f - c * e) / det
    out[1, 0], out[1, 1], out[1, 2] = (f * g - d * i) / det, (a * i - c * g) / det, (c * d - a * f) / det
    out[2, 0], out[2, 1], out[2, 2] = (d * h - e * g) / det, (b * g - a * h) / det, (a * e - b * d) / det


@kernel
def _correct(s, p, acc, dt):
    x = s.x
    u = x[0:3]
    P = s.P
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    nu = np.array([acc[0] / n - u[0], acc[1] / n - u[1], acc[2] / n - u[2]])
    dev = n - G
    # The current disturbance level: only its vertical part changes |acc| to first order, a third of
    # its power for a disturbance of random direction, hence the factor 3.
    k = min(dt / p.motion_window, 1.0)
    s.disturbance += k * (dev * dev - s.disturbance)
    level = p.motion_acc * p.motion_acc + max(dev * dev, 3.0 * s.disturbance)
    # Per-sample variance of the direction: sensor noise plus coloured linear acceleration.
    r = (p.acc_noise * p.acc_noise + level * 2.0 * p.motion_tau) / (dt * G * G)
    S = np.empty((3, 3))
    Si = np.empty((3, 3))
    for _ in range(2):
        for i in range(3):
            for j in range(3):
                S[i, j] = P[i, j] + (r if i == j else 0.0)
        _inv3(S, Si)
        d2 = 0.0
        for i in range(3):
            for j in range(3):
                d2 += nu[i] * Si[i, j] * nu[j]
        d = math.sqrt(max(d2, 0.0))
        if d <= p.huber:
            break
        r *= d / p.huber  # Huber: beyond the threshold the innovation's influence stops growing
    K = np.empty((6, 3))
    for i in range(6):
        for j in range(3):
            K[i, j] = P[i, 0] * Si[0, j] + P[i, 1] * Si[1, j] + P[i, 2] * Si[2, j]
    for i in range(6):
        x[i] += K[i, 0] * nu[0] + K[i, 1] * nu[1] + K[i, 2] * nu[2]
    # Joseph form: P = (I - KH) P (I - KH)ᵀ + r·K Kᵀ, H = [I 0].
    A = np.eye(6)
    for i in range(6):
        for j in range(3):
            A[i, j] -= K[i, j]
    AP = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            t = 0.0
            for m in range(6):
                t += A[i, m] * P[m, j]
            AP[i, j] = t
    for i in range(6):
        for j in range(6):
            t = r * (K[i, 0] * K[j, 0] + K[i, 1] * K[j, 1] + K[i, 2] * K[j, 2])
            for m in range(6):
                t += AP[i, m] * A[j, m]
            P[i, j] = t


@kernel
def _rest(s, p, gyro, acc, dt):
    """At rest the true rate is zero: then every gyro reading measures the bias (white noise N²/dt)."""
    k = min(dt / REST_TAU, 1.0)
    dg = da = rate = 0.0
    x, gm, am = s.x, s.gyro_mean, s.acc_mean
    axes = 2 if p.gyro_z_absent != 0.0 else 3  # a missing z channel says nothing about rest
    for i in range(3):
        am[i] += k * (acc[i] - am[i])
        da += (acc[i] - am[i]) ** 2
    for i in range(axes):
        gm[i] += k * (gyro[i] - gm[i])
        dg += (gyro[i] - gm[i]) ** 2
        rate += (gyro[i] - x[3 + i]) ** 2
    if dg < p.rest_gyro * p.rest_gyro and rate < p.rest_gyro * p.rest_gyro and da < p.rest_acc * p.rest_acc:
        s.rest_time += dt
    else:
        s.rest_time = 0.0
    if s.rest_time < p.rest_time:
        return
    P = s.P
    r = p.gyro_noise * p.gyro_noise / dt
    for axis in range(axes):
        m = 3 + axis
        S = P[m, m] + r
        K = P[:, m] / S
        nu = gyro[axis] - x[m]
        for i in range(6):
            x[i] += K[i] * nu
        for i in range(6):
            for j in range(6):
                P[i, j] -= K[i] * K[j] * S


@kernel
def _project(s, p):
    """Back onto the sphere: u normalised, its covariance onto the tangent plane; symmetric P; bias clipped."""
    x = s.x
    u = x[0:3]
    n = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    u[0], u[1], u[2] = u[0] / n, u[1] / n, u[2] / n
    P = s.P
    T = np.eye(6)
    for i in range(3):
        for j in range(3):
            T[i, j] -= u[i] * u[j]
    TP = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            t = 0.0
            for m in range(6):
                t += T[i, m] * P[m, j]
            TP[i, j] = t
    for i in range(6):
        for j in range(i, 6):
            t = 0.0
            for m in range(6):
                t += TP[i, m] * T[j, m]
            P[i, j] = t
            P[j, i] = t
    for k in range(3, 6):
        x[k] = min(max(x[k], -p.bias_max), p.bias_max)
    if p.gyro_z_absent != 0.0:
        x[5] = 0.0


@kernel
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """One predict (with or without the gyro) and, with a trusted accelerometer, one robust update."""
    _predict(s, p, gyro, has_gyro, dt)
    if has_acc:
        _correct(s, p, acc, dt)
        if has_gyro:
            _rest(s, p, gyro, acc, dt)
    _project(s, p)
    return 0


@kernel
def _output(s, o):
    o.up[:] = s.x[0:3]
    quat_from_up(s.x[0], s.x[1], s.x[2], o.q)
    o.bias[:] = s.x[3:6]


@kernel
def _loop(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, True)


@kernel
def _records(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
    return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts, True, t_last, before)


@register
class Kalman(driver.KernelFilter):
    """An extended Kalman filter on the gravity direction and the gyro bias, robust to linear acceleration.

    Assumes linear accelerations average out over about motion_tau (bounded velocity), a gyro
    whose bias walks slowly, and white sensor noise. A 2-axis gyro (GYRO_Z_ABSENT) needs
    gyro_z_absent=true: the Z rate is then unknown, which matters only as far as the sensor is
    tilted (a rotation about z leaves u = z unchanged), exactly what its noise term models.
    Yaw is not estimated: the quaternion is the yaw-zero one of u.
    """

    name = "kalman"
    Params = KalmanParams
    STATE = STATE
    has_bias = True
    _loop = _loop
    _records = _records

    def fresh(self, s) -> None:
        s["x"][2] = 1.0  # up = z
        axes = 2 if self.params.gyro_z_absent else 3
        s["P"][range(3, 3 + axes), range(3, 3 + axes)] = self.params.bias_sigma * self.params.bias_sigma
