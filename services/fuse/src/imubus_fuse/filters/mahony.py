"""Mahony's explicit complementary filter (6D) with integral gyro-bias estimation, compiled."""

import math
from dataclasses import dataclass

import numba
import numpy as np
from imubus_contract.messages import INPUT_REJECTED

from .base import Params, param, register
from .kernels import INIT, STEP, CompiledFilter, is_unit, quat_from_up, rotate_body, up_from_quat


@dataclass(frozen=True)
class MahonyParams(Params):
    """Gains of the Mahony filter, as physical rates.

    kp = 0.5 /s (Mahony's reference value): a 2 s accelerometer time constant, longer than the
    linear-acceleration bursts of hand-held or robot motion, short enough to hold gyro drift;
    ki = kp / 100: a 100 s bias time constant, slow against motion so motion is not learnt as bias.
    """

    kp: float = param(0.5, gt=0.0, le=100.0,
                      help="1/s; proportional gain: rad/s of correction per unit of tilt error "
                           "(1/kp is the accelerometer time constant in s)")
    ki: float = param(0.005, ge=0.0, le=100.0,
                      help="1/s²; integral gain: rad/s² of bias correction per unit of error "
                           "(kp/ki is the bias time constant in s; 0 disables bias estimation)")
    bias_max: float = param(0.1, ge=0.0, help="rad/s; the bias estimate is clipped to ±this per axis")
    bias_gate: float = param(5.0, gt=0.0, le=90.0,
                             help="deg; the integral learns only while the tilt error is below this: larger "
                                  "errors are transients (start-up, linear acceleration), not bias")


@numba.njit(cache=True)
def _fresh(s, p):
    s[:] = 0.0
    s[0] = 1.0


@numba.njit(cache=True)
def _init(s, p, acc):
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    quat_from_up(acc[0] / n, acc[1] / n, acc[2] / n, s[0:4])


@numba.njit(cache=True)
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """s = [q (4), bias (3)]; ω_c = ω - b + kp·e, ḃ = -ki·e with e = â × v (v: estimated up)."""
    kp, ki, bias_max, gate = p[0], p[1], p[2], p[3]
    q = s[0:4]
    wx = wy = wz = 0.0
    if has_gyro:
        wx, wy, wz = gyro[0] - s[4], gyro[1] - s[5], gyro[2] - s[6]
    if has_acc:
        n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
        ax, ay, az = acc[0] / n, acc[1] / n, acc[2] / n
        w, x, y, z = q[0], q[1], q[2], q[3]
        vx, vy, vz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
        # e turns v towards â: v̇ = v × ω, and v × (â × v) = â - v(v·â).
        ex, ey, ez = ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx
        if has_gyro and ki > 0.0 and ex * ex + ey * ey + ez * ez < gate * gate and ax * vx + ay * vy + az * vz > 0.0:
            # The bias is what the gyro reads on top of the true rate: only a trusted gyro teaches it.
            s[4] = min(max(s[4] - ki * ex * dt, -bias_max), bias_max)
            s[5] = min(max(s[5] - ki * ey * dt, -bias_max), bias_max)
            s[6] = min(max(s[6] - ki * ez * dt, -bias_max), bias_max)
            wx, wy, wz = gyro[0] - s[4], gyro[1] - s[5], gyro[2] - s[6]
        wx += kp * ex
        wy += kp * ey
        wz += kp * ez
    rotate_body(q, wx, wy, wz, dt)
    return 0


@numba.njit(cache=True)
def _out(s, up, q, bias):
    q[:] = s[0:4]
    up_from_quat(q, up)
    bias[:] = s[4:7]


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
            if not is_unit(up[i]):
                numeric += 1
                _fresh(s, p)
                _init(s, p, before)
                step_flags[i] |= INPUT_REJECTED
        _out(s, up[i], q[i], bias[i])
    return numeric


@register
class Mahony(CompiledFilter):
    """Mahony et al. (2008), 6D: the gyro integrated with a PI correction from the accelerometer.

    Assumes the accelerometer reads gravity on average (linear accelerations are short) and a
    gyro bias that changes slowly compared with kp/ki. Yaw is integrated from the gyro, unobserved.
    """

    name = "mahony"
    Params = MahonyParams
    HAS_BIAS = True
    STATE_SIZE = 7
    _k_fresh, _k_init, _k_step, _k_out, _k_run = _fresh, _init, _step, _out, _run

    def _params(self) -> np.ndarray:
        p = self.params
        return np.array([p.kp, p.ki, p.bias_max, math.sin(math.radians(p.bias_gate))])
