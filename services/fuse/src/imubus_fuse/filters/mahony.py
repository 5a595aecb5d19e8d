"""Mahony's explicit complementary filter (6D) with integral gyro-bias estimation, compiled."""

import math
from dataclasses import dataclass


from . import driver
from .base import Params, param, register
from .geometry import kernel, quat_from_up, rotate_body, up_from_quat


@dataclass(frozen=True)
class MahonyParams(Params):
    """Gains of the Mahony filter, as physical rates.

    kp = 0.5 /s (Mahony's reference value): a 2 s accelerometer time constant, longer than the
    linear-acceleration bursts of hand-held or robot motion, short enough to hold gyro drift;
    ki = kp / 100: a 100 s bias time constant, slow against motion so motion is not learnt as bias.
    """

    kp: float = param(0.5, unit="1/s", gt=0.0, le=100.0,
                      help="proportional gain: rad/s of correction per unit of tilt error (1/kp is the accelerometer "
                           "time constant in s)")
    ki: float = param(0.005, unit="1/s²", ge=0.0, le=100.0,
                      help="integral gain: rad/s² of bias correction per unit of error (kp/ki is the bias time "
                           "constant in s; 0 disables bias estimation)")
    bias_max: float = param(0.1, unit="rad/s", ge=0.0, help="the bias estimate is clipped to ±this per axis")
    bias_gate_deg: float = param(5.0, unit="deg", gt=0.0, le=90.0,
                                 help="the integral learns only while the tilt error is below this: larger errors "
                                      "are transients (start-up, linear acceleration), not bias")


STATE = driver.state_dtype(("q", 4), ("bias", 3))  # sensor-to-earth attitude; gyro bias, rad/s


@kernel
def _init(s, p, gyro, acc):
    n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
    quat_from_up(acc[0] / n, acc[1] / n, acc[2] / n, s.q)


@kernel
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """ω_c = ω - b + kp·e, ḃ = -ki·e with e = â × v (v: estimated up)."""
    q, b = s.q, s.bias
    gate = math.sin(p.bias_gate)  # |e| is the sine of the tilt error
    wx = wy = wz = 0.0
    if has_gyro:
        wx, wy, wz = gyro[0] - b[0], gyro[1] - b[1], gyro[2] - b[2]
    if has_acc:
        n = math.hypot(math.hypot(acc[0], acc[1]), acc[2])
        ax, ay, az = acc[0] / n, acc[1] / n, acc[2] / n
        w, x, y, z = q[0], q[1], q[2], q[3]
        vx, vy, vz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
        # e turns v towards â: v̇ = v × ω, and v × (â × v) = â - v(v·â).
        ex, ey, ez = ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx
        small = ex * ex + ey * ey + ez * ez < gate * gate and ax * vx + ay * vy + az * vz > 0.0
        if has_gyro and p.ki > 0.0 and small:
            # The bias is what the gyro reads on top of the true rate: only a trusted gyro teaches it.
            lim = p.bias_max
            b[0] = min(max(b[0] - p.ki * ex * dt, -lim), lim)
            b[1] = min(max(b[1] - p.ki * ey * dt, -lim), lim)
            b[2] = min(max(b[2] - p.ki * ez * dt, -lim), lim)
            wx, wy, wz = gyro[0] - b[0], gyro[1] - b[1], gyro[2] - b[2]
        wx += p.kp * ex
        wy += p.kp * ey
        wz += p.kp * ez
    rotate_body(q, wx, wy, wz, dt)
    return 0


@kernel
def _output(s, o):
    o.q[:] = s.q
    up_from_quat(s.q, o.up)
    o.bias[:] = s.bias


@kernel
def _loop(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, True)


@kernel
def _records(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
    return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts, True, t_last, before)


@register
class Mahony(driver.KernelFilter):
    """Mahony et al. (2008), 6D: the gyro integrated with a PI correction from the accelerometer.

    Assumes the accelerometer reads gravity on average (linear accelerations are short) and a
    gyro bias that changes slowly compared with kp/ki. Yaw is integrated from the gyro, unobserved.
    """

    name = "mahony"
    Params = MahonyParams
    STATE = STATE
    has_bias = True
    _loop = _loop
    _records = _records

    def fresh(self, s) -> None:
        s["q"] = (1.0, 0.0, 0.0, 0.0)
