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

import numba
import numpy as np
from imubus_contract.messages import INPUT_REJECTED

from .base import Params, param, register
from .kernels import INIT, STEP, CompiledFilter, is_unit, quat_from_up

G = 9.80665  # m/s²


@dataclass(frozen=True)
class KalmanParams(Params):
    """Noise model of the gravity Kalman filter, in physical units."""

    gyro_noise: float = param(0.003, gt=0.0, help="rad/s/√Hz; effective gyro error density: white noise plus the "
                                                   "bias instability and vibration of a consumer MEMS gyro")
    gyro_scale_error: float = param(0.003, ge=0.0, help="√s; rate-proportional gyro error (scale factor, "
                                                        "misalignment): adds (this·|ω|)² to the noise density²")
    bias_walk: float = param(3e-4, ge=0.0, help="rad/s/√s; gyro bias random walk")
    bias_sigma: float = param(0.02, ge=0.0, help="rad/s; uncertainty of the bias at start (a calibrated gyro)")
    bias_max: float = param(0.1, ge=0.0, help="rad/s; the bias estimate is clipped to ±this per axis")
    acc_noise: float = param(0.003, gt=0.0, help="m/s²/√Hz; accelerometer noise density")
    motion_acc: float = param(0.5, ge=0.0, help="m/s²; std of the linear acceleration of ordinary motion")
    motion_tau: float = param(0.5, gt=0.0, help="s; correlation time of that linear acceleration")
    motion_window: float = param(2.0, gt=0.0, help="s; time constant of the running estimate of the current "
                                                    "linear-acceleration level, from |acc| - g")
    rest_gyro: float = param(0.035, gt=0.0, help="rad/s; at rest the rate stays within this of its 0.5 s mean "
                                                  "(and of zero, bias removed); 0.035 = 2 deg/s")
    rest_acc: float = param(0.5, gt=0.0, help="m/s²; at rest the accelerometer stays within this of its 0.5 s mean")
    rest_time: float = param(1.5, gt=0.0, help="s; that long within both before the gyro reading counts as the bias")
    huber: float = param(3.0, gt=0.0, help="innovations beyond this many standard deviations are down-weighted")
    init_sigma: float = param(10.0, gt=0.0, le=180.0, help="deg; tilt uncertainty of the initialising reading")
    gyro_z_absent: bool = param(False, help="the gyro has no Z axis (a GYRO_Z_ABSENT stream): gz is ignored "
                                            "and the unknown Z rate enters as noise")
    unmeasured_rate_noise: float = param(3.0, gt=0.0, help="rad/s/√Hz; noise standing in for a rate that is not "
                                                            "measured (the Z axis of a 2-axis gyro, a saturated gyro)")


# p indices
_NG, _NSF, _NB, _SB, _BMAX, _NA, _SA, _TAU, _HUB, _S0, _ZABS, _NU, _WIN, _RG, _RA, _RT = range(16)
_P = 6  # s[_P:_P+36] is the 6×6 covariance, row-major
_M = _P + 36  # s[_M]: running mean of (|acc| - g)², m²/s⁴
_GLP, _ALP, _REST = _M + 1, _M + 4, _M + 7  # rest detection: 0.5 s means of gyro and acc, time at rest (s)
_SIZE = _REST + 1
REST_TAU = 0.5  # s; the averaging time of the rest detector (a few tremor periods)


@numba.njit(cache=True)
def _fresh(s, p):
    s[:] = 0.0
    s[2] = 1.0
    for k in range(3):
        if k < 2 or p[_ZABS] == 0.0:
            s[_P + (3 + k) * 6 + 3 + k] = p[_SB] * p[_SB]


@numba.njit(cache=True)
def _init(s, p, acc):
    """u from the reading; the bias and its variance are the sensor's and stay; tilt covariance reset."""
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    u = s[0:3]
    u[0], u[1], u[2] = acc[0] / n, acc[1] / n, acc[2] / n
    P = s[_P:_P + 36].reshape(6, 6)
    s0 = p[_S0] * p[_S0]
    for i in range(6):
        for j in range(6):
            if i < 3 or j < 3:
                P[i, j] = 0.0
    for i in range(3):
        for j in range(3):
            P[i, j] = s0 * ((1.0 if i == j else 0.0) - u[i] * u[j])
    s[_GLP:_GLP + 3] = 0.0
    s[_ALP:_ALP + 3] = acc
    s[_REST] = 0.0


@numba.njit(cache=True)
def _predict(s, p, gyro, has_gyro, dt):
    u = s[0:3]
    b = s[3:6]
    P = s[_P:_P + 36].reshape(6, 6)
    zabs = p[_ZABS] != 0.0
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
        q = (p[_NG] * p[_NG] + (p[_NSF] * rate) ** 2) * dt
        for i in range(3):
            for j in range(3):
                Q[i, j] = q * ((1.0 if i == j else 0.0) - u[i] * u[j])
        qb = p[_NB] * p[_NB] * dt
        Q[3, 3] = Q[4, 4] = qb
        if not zabs:
            Q[5, 5] = qb
        if zabs:
            # The unmeasured Z rate turns u about the sensor's z: along c = u × e_z.
            qz = p[_NU] * p[_NU] * dt
            cx, cy = u[1], -u[0]
            Q[0, 0] += qz * cx * cx
            Q[0, 1] += qz * cx * cy
            Q[1, 0] += qz * cx * cy
            Q[1, 1] += qz * cy * cy
    else:
        # No usable gyro: u stays, every rate is unknown.
        qu = p[_NU] * p[_NU] * dt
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


@numba.njit(cache=True)
def _inv3(A, out):
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    out[0, 0], out[0, 1], out[0, 2] = (e * i - f * h) / det, (c * h - b * i) / det, (b * f - c * e) / det
    out[1, 0], out[1, 1], out[1, 2] = (f * g - d * i) / det, (a * i - c * g) / det, (c * d - a * f) / det
    out[2, 0], out[2, 1], out[2, 2] = (d * h - e * g) / det, (b * g - a * h) / det, (a * e - b * d) / det


@numba.njit(cache=True)
def _correct(s, p, acc, dt):
    u = s[0:3]
    P = s[_P:_P + 36].reshape(6, 6)
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    nu = np.array([acc[0] / n - u[0], acc[1] / n - u[1], acc[2] / n - u[2]])
    dev = n - G
    # The current disturbance level: only its vertical part changes |acc| to first order, a third of
    # its power for a disturbance of random direction, hence the factor 3.
    k = min(dt / p[_WIN], 1.0)
    s[_M] += k * (dev * dev - s[_M])
    level = p[_SA] * p[_SA] + max(dev * dev, 3.0 * s[_M])
    # Per-sample variance of the direction: sensor noise plus coloured linear acceleration.
    r = (p[_NA] * p[_NA] + level * 2.0 * p[_TAU]) / (dt * G * G)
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
        if d <= p[_HUB]:
            break
        r *= d / p[_HUB]  # Huber: beyond the threshold the innovation's influence stops growing
    K = np.empty((6, 3))
    for i in range(6):
        for j in range(3):
            K[i, j] = P[i, 0] * Si[0, j] + P[i, 1] * Si[1, j] + P[i, 2] * Si[2, j]
    for i in range(6):
        s[i] += K[i, 0] * nu[0] + K[i, 1] * nu[1] + K[i, 2] * nu[2]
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


@numba.njit(cache=True)
def _rest(s, p, gyro, acc, dt):
    """At rest the true rate is zero: then every gyro reading measures the bias (white noise N²/dt)."""
    k = min(dt / REST_TAU, 1.0)
    dg = da = rate = 0.0
    axes = 2 if p[_ZABS] != 0.0 else 3  # a missing z channel says nothing about rest
    for i in range(3):
        s[_ALP + i] += k * (acc[i] - s[_ALP + i])
        da += (acc[i] - s[_ALP + i]) ** 2
    for i in range(axes):
        s[_GLP + i] += k * (gyro[i] - s[_GLP + i])
        dg += (gyro[i] - s[_GLP + i]) ** 2
        rate += (gyro[i] - s[3 + i]) ** 2
    if dg < p[_RG] * p[_RG] and rate < p[_RG] * p[_RG] and da < p[_RA] * p[_RA]:
        s[_REST] += dt
    else:
        s[_REST] = 0.0
    if s[_REST] < p[_RT]:
        return
    P = s[_P:_P + 36].reshape(6, 6)
    r = p[_NG] * p[_NG] / dt
    for axis in range(axes):
        m = 3 + axis
        S = P[m, m] + r
        K = P[:, m] / S
        nu = gyro[axis] - s[m]
        for i in range(6):
            s[i] += K[i] * nu
        for i in range(6):
            for j in range(6):
                P[i, j] -= K[i] * K[j] * S


@numba.njit(cache=True)
def _project(s, p):
    """Back onto the sphere: u normalised, its covariance onto the tangent plane; symmetric P; bias clipped."""
    u = s[0:3]
    n = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    u[0], u[1], u[2] = u[0] / n, u[1] / n, u[2] / n
    P = s[_P:_P + 36].reshape(6, 6)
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
        s[k] = min(max(s[k], -p[_BMAX]), p[_BMAX])
    if p[_ZABS] != 0.0:
        s[5] = 0.0


@numba.njit(cache=True)
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """One predict (with or without the gyro) and, with a trusted accelerometer, one robust update."""
    _predict(s, p, gyro, has_gyro, dt)
    if has_acc:
        _correct(s, p, acc, dt)
        if has_gyro:
            _rest(s, p, gyro, acc, dt)
    _project(s, p)
    return 0


@numba.njit(cache=True)
def _out(s, up, q, bias):
    up[:] = s[0:3]
    quat_from_up(s[0], s[1], s[2], q)
    bias[:] = s[3:6]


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
            before[:] = s[0:3]
            step_flags[i] = _step(s, p, gyro[i], acc[i], gyro_ok[i], acc_ok[i], dt[i])
            if not (is_unit(s[0:3]) and np.all(np.isfinite(s))):
                numeric += 1
                _fresh(s, p)
                _init(s, p, before)
                step_flags[i] |= INPUT_REJECTED
        _out(s, up[i], q[i], bias[i])
    return numeric


@register
class Kalman(CompiledFilter):
    """An extended Kalman filter on the gravity direction and the gyro bias, robust to linear acceleration.

    Assumes linear accelerations average out over about motion_tau (bounded velocity), a gyro
    whose bias walks slowly, and white sensor noise. A 2-axis gyro (GYRO_Z_ABSENT) needs
    gyro_z_absent=true: the Z rate is then unknown, which matters only as far as the sensor is
    tilted (a rotation about z leaves u = z unchanged), exactly what its noise term models.
    Yaw is not estimated: the quaternion is the yaw-zero one of u.
    """

    name = "kalman"
    Params = KalmanParams
    HAS_BIAS = True
    STATE_SIZE = _SIZE
    native_quaternion = False
    _k_fresh, _k_init, _k_step, _k_out, _k_run = _fresh, _init, _step, _out, _run

    def _params(self) -> np.ndarray:
        p = self.params
        return np.array([p.gyro_noise, p.gyro_scale_error, p.bias_walk, p.bias_sigma, p.bias_max, p.acc_noise,
                         p.motion_acc, p.motion_tau, p.huber, math.radians(p.init_sigma),
                         1.0 if p.gyro_z_absent else 0.0, p.unmeasured_rate_noise, p.motion_window,
                         p.rest_gyro, p.rest_acc, p.rest_time])

    def _publish(self) -> None:
        super()._publish()
        if not np.all(np.isfinite(self._s)):
            self._up_t = (math.nan,) * 3  # a broken covariance is a broken state: update()'s net catches it
