"""The seed's filter ("simplified Kalman"), faithful to SPEC §2: a weighted mean of Racc and Rgyro."""

import math
from dataclasses import dataclass

from imubus_contract.messages import ACC_DISTURBED, GYRO_SKIPPED
from imubus_contract.units import STANDARD_GRAVITY

from . import driver
from .base import Params, param, register
from .geometry import kernel, norm3, quat_from_up

# The seed uses every accelerometer reading; one this far from 1 g is not gravity alone, so the
# sample is flagged ACC_DISTURBED (the arithmetic stays the seed's).
DISTURBED_G = 0.25


@dataclass(frozen=True)
class StarlinoParams(Params):
    """Parameters of the seed's filter."""

    w_gyro: float = param(10.0, ge=0.0, help="weight of the gyro estimate against the accelerometer (seed: 5..20)")
    rz_threshold: float = param(0.1, ge=0.0, le=1.0,
                                help="skip the gyro when |RzEst(n-1)| is below this (unit vector component)")
    average_rate: bool = param(False, help="integrate the mean of this and the previous rate")


# Rest: the estimate (unit, sensor frame); rates: RateAxz, RateAyz of the previous accepted sample, rad/s.
STATE = driver.state_dtype(("rest", 3), ("rates", 2))


@kernel
def _normalise(x, y, z, out):
    """out (3,) = (x, y, z) / |(x, y, z)|."""
    n = norm3(x, y, z)
    out[0], out[1], out[2] = x / n, y / n, z / n


@kernel
def _init(s, p, gyro, acc):
    _normalise(acc[0], acc[1], acc[2], s.rest)  # Rest(0) = Racc(0), normalised
    s.rates[0], s.rates[1] = -gyro[1], gyro[0]


@kernel
def _disturbed(acc, has_acc):
    """ACC_DISTURBED when | |acc| - 1 g | > DISTURBED_G (a reading that is used), else 0."""
    if has_acc and abs(norm3(acc[0], acc[1], acc[2]) / STANDARD_GRAVITY - 1.0) > DISTURBED_G:
        return ACC_DISTURBED
    return 0


@kernel
def _step(s, p, gyro, acc, has_gyro, has_acc, dt):
    """Rest(n) = normalize((Racc + w·Rgyro) / (1 + w)), Rgyro from the angles Axz, Ayz moved by the gyro."""
    rx_est, ry_est, rz_est = s.rest[0], s.rest[1], s.rest[2]
    flags = _disturbed(acc, has_acc)
    if not has_gyro:
        # An untrusted gyro: Rgyro = Rest(n-1), as the seed does when the gyro cannot be used;
        # the rate memory keeps the last trusted rate.
        _fuse(s, p, rx_est, ry_est, rz_est, acc, has_acc)
        return flags
    # The seed's gyro channels: RateAxz turns R in the XZ plane (about Y), RateAyz in the YZ plane.
    rate_axz, rate_ayz = -gyro[1], gyro[0]
    prev_axz, prev_ayz = s.rates[0], s.rates[1]
    s.rates[0], s.rates[1] = rate_axz, rate_ayz
    if p.average_rate != 0.0:
        rate_axz, rate_ayz = (rate_axz + prev_axz) / 2, (rate_ayz + prev_ayz) / 2

    if abs(rz_est) < p.rz_threshold:
        # Axz and Ayz are ill-defined near the horizon: trust the previous estimate instead.
        rx_gyro, ry_gyro, rz_gyro = rx_est, ry_est, rz_est
        flags |= GYRO_SKIPPED
    else:
        axz = math.atan2(rx_est, rz_est) + rate_axz * dt
        ayz = math.atan2(ry_est, rz_est) + rate_ayz * dt
        rx_gyro = math.sin(axz) / math.sqrt(1 + math.cos(axz) ** 2 * math.tan(ayz) ** 2)
        ry_gyro = math.sin(ayz) / math.sqrt(1 + math.cos(ayz) ** 2 * math.tan(axz) ** 2)
        sign = 1.0 if rz_est >= 0 else -1.0
        # 1 - Rx² - Ry² equals cos²Axz·cos²Ayz / (cos²Axz + cos²Ayz - cos²Axz·cos²Ayz) >= 0 exactly;
        # the clamp only absorbs the rounding that can make it a hair below zero.
        rz_gyro = sign * math.sqrt(max(0.0, 1 - rx_gyro ** 2 - ry_gyro ** 2))
    _fuse(s, p, rx_gyro, ry_gyro, rz_gyro, acc, has_acc)
    return flags


@kernel
def _fuse(s, p, rx_gyro, ry_gyro, rz_gyro, acc, has_acc):
    """Rest(n) from Rgyro and Racc (has_acc False: not trusted) with the seed's weighted mean."""
    if not has_acc:
        # No accelerometer this step: the gyro alone, the limit of an infinite weight.
        _normalise(rx_gyro, ry_gyro, rz_gyro, s.rest)
        return
    n = norm3(acc[0], acc[1], acc[2])  # the seed insists: Racc normalised
    rx_acc, ry_acc, rz_acc = acc[0] / n, acc[1] / n, acc[2] / n
    w = p.w_gyro
    ex = (rx_acc + w * rx_gyro) / (1 + w)
    ey = (ry_acc + w * ry_gyro) / (1 + w)
    ez = (rz_acc + w * rz_gyro) / (1 + w)
    if norm3(ex, ey, ez) == 0.0:
        ex, ey, ez = rx_gyro, ry_gyro, rz_gyro  # Racc exactly opposite w·Rgyro (w = 1): the mean has no direction
    _normalise(ex, ey, ez, s.rest)


@kernel
def _output(s, o):
    o.up[:] = s.rest
    quat_from_up(s.rest[0], s.rest[1], s.rest[2], o.q)
    o.bias[:] = 0.0


@kernel
def _loop(s, flat, fresh, p, inp, out, counts):
    driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, False)


@kernel
def _records(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
    return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts, False, t_last, before)


@register
class Starlino(driver.KernelFilter):
    """Rest(n) = normalize((Racc + w·Rgyro) / (1 + w)), Rgyro from the angles Axz, Ayz moved by the gyro."""

    name = "starlino"
    Params = StarlinoParams
    STATE = STATE
    _loop = _loop
    _records = _records

    def fresh(self, s) -> None:
        s["rest"][2] = 1.0
