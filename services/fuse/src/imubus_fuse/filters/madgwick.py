"""Madgwick's gradient-descent orientation filter (6D, the IMU variant), compiled."""

import math
from dataclasses import dataclass


from . import driver
from .base import Params, param, register
from .geometry import kernel, normalise4, quat_from_up, rotate_body, up_from_quat


@dataclass(frozen=True)
class MadgwickParams(Params):
    """The Madgwick filter's single gain."""

    beta: float = param(0.041, unit="rad/s", gt=0.0, le=10.0,
                        help="the rate at which the accelerometer pulls the attitude (Madgwick: sqrt(3/4)·gyro "
                             "error; 0.041 for 2.7 deg/s)")


STATE = driver.state_dtype(("q", 4))  # sensor-to-earth attitude


@kernel
def _init(s, p, gyro, acc):
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    quat_from_up(acc[0] / n, acc[1] / n, acc[2] / n, s.q)


@kernel
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """q ← q ⊗ exp(ω·dt/2), then a step of beta·dt down the normalised gradient of |v(q) - â|²."""
    q = s.q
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
            k = p.beta * dt / gn
            normalise4(w - k * gw, x - k * gx, y - k * gy, z - k * gz, q)
    return 0


@kernel
def _output(s, o):
    o.q[:] = s.q
    up_from_quat(s.q, o.up)
    o.bias[:] = 0.0


@kernel
def _loop(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, False)


@kernel
def _records(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
    return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts, False, t_last, before)


@register
class Madgwick(driver.KernelFilter):
    """Madgwick et al. (2011), 6D: gyro integration plus a fixed-rate gradient step towards the accelerometer.

    Assumes the accelerometer reads gravity on average and a gyro error below about beta/0.87
    rad/s; no bias estimate (a constant bias leaves a small steady tilt error). Yaw is integrated
    from the gyro, unobserved.
    """

    name = "madgwick"
    Params = MadgwickParams
    STATE = STATE
    _loop = _loop
    _records = _records

    def fresh(self, s) -> None:
        s["q"] = (1.0, 0.0, 0.0, 0.0)
