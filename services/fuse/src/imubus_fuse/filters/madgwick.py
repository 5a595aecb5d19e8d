"""Madgwick's gradient-descent orientation filter (6D, the IMU variant), compiled."""

import math
from dataclasses import dataclass

import numba
import numpy as np
from imubus_contract.messages import INPUT_REJECTED

from .base import Params, param, register
from .kernels import INIT, STEP, CompiledFilter, is_unit, normalise4, quat_from_up, rotate_body, up_from_quat


@dataclass(frozen=True)
class MadgwickParams(Params):
    """The Madgwick filter's single gain."""

    beta: float = param(0.041, gt=0.0, le=10.0,
                        help="rad/s; the rate at which the accelerometer pulls the attitude "
                             "(Madgwick: sqrt(3/4)·gyro error; 0.041 for 2.7 deg/s)")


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
    """s = q (4); q ← q ⊗ exp(ω·dt/2), then a step of beta·dt down the normalised gradient of |v(q) - â|²."""
    beta = p[0]
    q = s[0:4]
    if has_gyro:
        rotate_body(q, gyro[0], gyro[1], gyro[2], dt)
    if has_acc:
        n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
        ax, ay, az = acc[0] / n, acc[1] / n, acc[2] / n
        w, x, y, z = q[0], q[1], q[2], q[3]
        # f = v(q) - â with v the estimated up; the gradient is Jᵀ·f (Madgwick 2010, eq. 25-26).
        f0 = 2 * (x * z - w * y) - ax
        f1 = 2 * (w * x + y * z) - ay
        f2 = 1 - 2 * (x * x + y * y) - az
        gw = -2 * y * f0 + 2 * x * f1
        gx = 2 * z * f0 + 2 * w * f1 - 4 * x * f2
        gy = -2 * w * f0 + 2 * z * f1 - 4 * y * f2
        gz = 2 * x * f0 + 2 * y * f1
        gn = math.sqrt(gw * gw + gx * gx + gy * gy + gz * gz)
        if gn > 0.0:
            k = beta * dt / gn
            normalise4(w - k * gw, x - k * gx, y - k * gy, z - k * gz, q)
    return 0


@numba.njit(cache=True)
def _out(s, up, q, bias):
    q[:] = s[0:4]
    up_from_quat(q, up)
    bias[:] = 0.0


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
class Madgwick(CompiledFilter):
    """Madgwick et al. (2011), 6D: gyro integration plus a fixed-rate gradient step towards the accelerometer.

    Assumes the accelerometer reads gravity on average and a gyro error below about beta/0.87
    rad/s; no bias estimate (a constant bias leaves a small steady tilt error). Yaw is integrated
    from the gyro, unobserved.
    """

    name = "madgwick"
    Params = MadgwickParams
    STATE_SIZE = 4
    _k_fresh, _k_init, _k_step, _k_out, _k_run = _fresh, _init, _step, _out, _run

    def _params(self) -> np.ndarray:
        return np.array([self.params.beta])
