"""The seed's filter turned by all three gyro rates at once (its DCM direction): no |Rz| blind spot.

The seed moves the angles Axz and Ayz separately and rebuilds Rgyro from them, which breaks
down near |RzEst| = 0 (it skips the gyro there) and ignores the coupling between the axes.
Here Rgyro is Rest(n-1) turned exactly by the body rotation over the step: an earth-fixed
direction seen from the sensor obeys d(up)/dt = -ω × up, so over dt it turns by the rotation
vector -ω·dt (Rodrigues' formula). The weighted mean with the accelerometer is the seed's.

This file holds the step of the whole family (starlino_dcm, _tau, _adaptive, _bias, _plus): each
member is this step with some of its features switched on by its parameters (FEATURES below);
the features a member lacks take the values of NEUTRAL, which switch them off.
"""

import math
from dataclasses import dataclass

import numpy as np
from imubus_contract.units import STANDARD_GRAVITY

from . import driver
from .base import Params, param, register
from .geometry import kernel, norm3, normalise3, quat_from_up, rotate

# The family's parameters record (SI): every member's Params fills the fields it has, NEUTRAL the rest.
FAMILY = np.dtype([(name, "<f8") for name in (
    "max_dt", "w_gyro", "tau_acc",  # a fixed weight, or (w_gyro NaN) a time constant, s
    "adaptive", "norm_scale", "norm_reject", "tau_change", "jerk_scale", "jerk_reject",  # m/s², s, m/s³
    "learn_bias", "tau_bias", "bias_max", "bias_z", "gyro_z_absent",  # s, rad/s
    "mean_stages", "tau_mean", "motion_level", "motion_window",  # s, m/s², s
    "rest", "rest_gyro", "rest_acc", "rest_time", "rest_tau", "tau_bias_rest")])  # rad/s, m/s², s, s, s
NEUTRAL = {"w_gyro": math.nan, "tau_acc": 1.0, "adaptive": 0.0, "norm_scale": math.inf, "norm_reject": math.inf,
           "tau_change": 1.0, "jerk_scale": math.inf, "jerk_reject": math.inf, "learn_bias": 0.0,
           "tau_bias": math.inf, "bias_max": 0.0, "bias_z": 0.0, "gyro_z_absent": 0.0, "mean_stages": 0.0,
           "tau_mean": 1.0, "motion_level": math.inf, "motion_window": 1.0, "rest": 0.0, "rest_gyro": 0.0,
           "rest_acc": 0.0, "rest_time": math.inf, "rest_tau": 1.0, "tau_bias_rest": 1.0}

BIAS_FROM_CORRECTION, BIAS_FROM_ERROR = 1.0, 2.0  # what learn_bias learns the bias from

# up: Rest (unit, sensor frame); bias, rad/s; mean_acc: the accelerometer over the last tau_change
# and mean1, mean2: over tau_mean, twice (m/s², turned with the gyro); motion: running mean square of
# the linear acceleration, m²/s⁴; the rest detector's rest_tau means of gyro (rad/s) and acc (m/s²)
# and the time at rest, s.
STATE = driver.state_dtype(("up", 3), ("bias", 3), ("mean_acc", 3), ("mean1", 3), ("mean2", 3), ("motion", ()),
                           ("rest_gyro", 3), ("rest_acc", 3), ("rest_time", ()))


@dataclass(frozen=True)
class DcmParams(Params):
    """Parameters of the seed's filter with the rotation-vector gyro step."""

    w_gyro: float = param(10.0, ge=0.0, help="weight of the gyro estimate against the accelerometer (seed: 5..20)")


@kernel
def _init(s, p, gyro, acc):
    n = norm3(acc[0], acc[1], acc[2])
    s.up[0], s.up[1], s.up[2] = acc[0] / n, acc[1] / n, acc[2] / n
    s.mean_acc[:] = acc
    s.mean1[:] = acc
    s.mean2[:] = acc
    s.motion = 0.0
    s.rest_acc[:] = acc
    s.rest_gyro[:] = 0.0
    s.rest_time = 0.0


@kernel
def _acc_trust(s, p, acc, dt):
    """How far to trust this reading (1 fully, 0 not at all) from how it looks; moves mean_acc on.

    Two signs of linear acceleration: |acc| off 1 g, and the jerk not explained by rotation (the
    reading's change from its mean over tau_change, which is turned with the gyro like Rest).
    """
    off = abs(norm3(acc[0], acc[1], acc[2]) - STANDARD_GRAVITY)
    m = s.mean_acc
    jerk = norm3(acc[0] - m[0], acc[1] - m[1], acc[2] - m[2]) / p.tau_change
    alpha = -math.expm1(-dt / p.tau_change)
    for k in range(3):
        m[k] += alpha * (acc[k] - m[k])
    if off > p.norm_reject or jerk > p.jerk_reject:
        return 0.0
    return 1.0 / (1.0 + (off / p.norm_scale) ** 2 + (jerk / p.jerk_scale) ** 2)


@kernel
def _rest_bias(s, p, gyro, acc, dt):
    """At rest (gyro and accelerometer steady for rest_time) the gyro reads its bias: learn it there."""
    k = -math.expm1(-dt / p.rest_tau)
    gm, am = s.rest_gyro, s.rest_acc
    axes = 2 if p.gyro_z_absent != 0.0 else 3  # a missing z channel says nothing about rest
    dg = da = mean_rate = 0.0
    for i in range(3):
        am[i] += k * (acc[i] - am[i])
        da += (acc[i] - am[i]) ** 2
    for i in range(axes):
        gm[i] += k * (gyro[i] - gm[i])
        dg += (gyro[i] - gm[i]) ** 2
        mean_rate = max(mean_rate, abs(gm[i]))
    if dg < p.rest_gyro * p.rest_gyro and da < p.rest_acc * p.rest_acc and mean_rate < p.rest_gyro:
        s.rest_time += dt
    else:
        s.rest_time = 0.0
    if s.rest_time >= p.rest_time:
        kb = -math.expm1(-dt / p.tau_bias_rest)
        for i in range(3 if p.bias_z != 0.0 and p.gyro_z_absent == 0.0 else 2):
            s.bias[i] = min(p.bias_max, max(-p.bias_max, s.bias[i] + kb * (gm[i] - s.bias[i])))


@kernel
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """Rgyro = Rest(n-1) turned by -(ω - bias)·dt; Rest(n) = normalize(alpha·Racc + (1 - alpha)·Rgyro)."""
    up, b = s.up, s.bias
    stages = int(p.mean_stages)
    if has_gyro:
        # d(up)/dt = -ω × up: over dt, up turns by the rotation vector -(ω - bias)·dt.
        wz = 0.0 if p.gyro_z_absent != 0.0 else gyro[2] - b[2]
        tx, ty, tz = -(gyro[0] - b[0]) * dt, -(gyro[1] - b[1]) * dt, -wz * dt
        rotate(up, tx, ty, tz)
        normalise3(up)
        if p.adaptive != 0.0:
            rotate(s.mean_acc, tx, ty, tz)
        if stages >= 1:
            rotate(s.mean1, tx, ty, tz)
        if stages >= 2:
            rotate(s.mean2, tx, ty, tz)
    if not has_acc:
        return 0
    trust = _acc_trust(s, p, acc, dt) if p.adaptive != 0.0 else 1.0
    ax, ay, az = acc[0], acc[1], acc[2]
    gate = 1.0  # how far the bias learns from this step's correction
    if stages >= 1:
        # Racc from the mean specific force in the earth frame (the means are turned with the gyro):
        # a linear acceleration integrates to a bounded change of velocity, so its mean fades.
        last = s.mean2 if stages >= 2 else s.mean1
        lin2 = (ax - last[0]) ** 2 + (ay - last[1]) ** 2 + (az - last[2]) ** 2
        s.motion += -math.expm1(-dt / p.motion_window) * (lin2 - s.motion)
        gate = 1.0 / (1.0 + s.motion / (p.motion_level * p.motion_level))  # 1/2 at motion_level rms
        alpha = -math.expm1(-dt / p.tau_mean)
        m1, m2 = s.mean1, s.mean2
        for k in range(3):
            m1[k] += alpha * (acc[k] - m1[k])
            if stages >= 2:
                m2[k] += alpha * (m1[k] - m2[k])
        if norm3(last[0], last[1], last[2]) > 0.0:
            ax, ay, az = last[0], last[1], last[2]
    if trust == 0.0:
        return 0  # the reading is judged not to be gravity: the gyro alone
    if math.isnan(p.w_gyro):
        alpha = -math.expm1(-dt * trust / p.tau_acc)  # 1 - exp(-dt/tau): a time constant in seconds
    else:
        alpha = 1.0 / (1.0 + p.w_gyro)  # the seed's (Racc + w·Rgyro) / (1 + w)
    gx, gy, gz = up[0], up[1], up[2]  # Rgyro
    n = norm3(ax, ay, az)
    ex, ey, ez = alpha * ax / n + (1.0 - alpha) * gx, alpha * ay / n + (1.0 - alpha) * gy, \
        alpha * az / n + (1.0 - alpha) * gz
    if norm3(ex, ey, ez) == 0.0:
        ex, ey, ez = gx, gy, gz  # Racc exactly opposite Rgyro at alpha = 1/2: the mean has no direction
    up[0], up[1], up[2] = ex, ey, ez
    normalise3(up)
    if p.learn_bias != 0.0 and has_gyro:
        lim = p.bias_max
        if p.learn_bias == BIAS_FROM_ERROR:
            # The reading's direction against Rest, as a rotation (a·dt/tau_acc of it is the seed's own
            # correction): it has no lag, so its direction is the bias's even while the sensor turns.
            n = norm3(acc[0], acc[1], acc[2])
            scale = dt / (p.tau_acc * n)
            kx, ky, kz = (acc[1] * up[2] - acc[2] * up[1]) * scale, (acc[2] * up[0] - acc[0] * up[2]) * scale, \
                (acc[0] * up[1] - acc[1] * up[0]) * scale
        else:
            # The correction turned Rgyro onto Rest by the rotation vector Rest × Rgyro (small angle).
            kx, ky, kz = up[1] * gz - up[2] * gy, up[2] * gx - up[0] * gz, up[0] * gy - up[1] * gx
        # A persistent correction is a gyro bias, integrated with the time constant tau_bias. One faster
        # than the largest bias believed in is a transient, not counted; one made while the sensor
        # accelerates (gate < 1) is partly the acceleration's, and counts less.
        if norm3(kx, ky, kz) <= lim * dt:
            b[0] = min(lim, max(-lim, b[0] - gate * kx / p.tau_bias))
            b[1] = min(lim, max(-lim, b[1] - gate * ky / p.tau_bias))
            if p.bias_z != 0.0 and p.gyro_z_absent == 0.0:
                b[2] = min(lim, max(-lim, b[2] - gate * kz / p.tau_bias))
    if p.rest != 0.0 and has_gyro:
        _rest_bias(s, p, gyro, acc, dt)
    return 0


@kernel
def _output(s, o):
    o.up[:] = s.up
    quat_from_up(s.up[0], s.up[1], s.up[2], o.q)
    o.bias[:] = s.bias


@kernel
def _loop(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, False)


@kernel
def _records(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
    return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts, False, t_last, before)


@kernel
def _loop_with_bias(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, True)


@kernel
def _records_with_bias(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
    return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts, True, t_last, before)


@register
class StarlinoDcm(driver.KernelFilter):
    """Rest(n) = normalize((Racc + w·Rgyro) / (1 + w)), Rgyro = Rest(n-1) turned by -ω·dt."""

    name = "starlino_dcm"
    Params = DcmParams
    STATE = STATE
    FEATURES: dict = {}  # the family's switches this member turns on (see NEUTRAL)
    _loop = _loop
    _records = _records

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls._loop = _loop_with_bias if cls.has_bias else _loop
        cls._records = _records_with_bias if cls.has_bias else _records

    def fresh(self, s) -> None:
        s["up"][2] = 1.0

    def pack(self) -> np.ndarray:
        return driver.pack(self.params, FAMILY, {**NEUTRAL, **self.FEATURES})
