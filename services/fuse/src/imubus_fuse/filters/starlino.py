"""The seed's filter ("simplified Kalman"), faithful to SPEC §2: a weighted mean of Racc and Rgyro."""

import math
from dataclasses import dataclass

from imubus_contract.messages import ACC_DISTURBED, GYRO_SKIPPED
from imubus_contract.units import STANDARD_GRAVITY

from .base import UP, Filter, Params, normalize, param, register


# The seed uses every accelerometer reading; one this far from 1 g is not gravity alone, so the
# sample is flagged ACC_DISTURBED (the arithmetic stays the seed's).
DISTURBED_G = 0.25


def disturbed(acc) -> int:
    """ACC_DISTURBED when | |acc| - 1 g | > DISTURBED_G (acc m/s², None: not used), else 0."""
    if acc is None or abs(math.hypot(*acc) / STANDARD_GRAVITY - 1.0) <= DISTURBED_G:
        return 0
    return ACC_DISTURBED


@dataclass(frozen=True)
class StarlinoParams(Params):
    """Parameters of the seed's filter."""

    w_gyro: float = param(10.0, ge=0.0, help="weight of the gyro estimate against the accelerometer (seed: 5..20)")
    rz_threshold: float = param(0.1, ge=0.0, le=1.0,
                                help="skip the gyro when |RzEst(n-1)| is below this (unit vector component)")
    average_rate: bool = param(False, help="integrate the mean of this and the previous rate")


@register
class Starlino(Filter):
    """Rest(n) = normalize((Racc + w·Rgyro) / (1 + w)), Rgyro from the angles Axz, Ayz moved by the gyro."""

    name = "starlino"
    Params = StarlinoParams

    def reset(self) -> None:
        super().reset()
        self._rest = UP
        self._rates = (0.0, 0.0)  # RateAxz, RateAyz of the previous accepted sample, rad/s

    @property
    def up(self):
        return self._rest

    def _initialise(self, gyro, acc) -> None:
        self._rest = normalize(acc)  # Rest(0) = Racc(0), normalised
        self._rates = (-gyro[1], gyro[0])

    def _step(self, gyro, acc, dt: float) -> int:
        p = self.params
        rx_est, ry_est, rz_est = self._rest
        # The seed's gyro channels: RateAxz turns R in the XZ plane (about Y), RateAyz in the YZ plane.
        rate_axz, rate_ayz = -gyro[1], gyro[0]
        prev_axz, prev_ayz = self._rates
        self._rates = (rate_axz, rate_ayz)
        if p.average_rate:
            rate_axz, rate_ayz = (rate_axz + prev_axz) / 2, (rate_ayz + prev_ayz) / 2

        flags = 0
        if abs(rz_est) < p.rz_threshold:
            # Axz and Ayz are ill-defined near the horizon: trust the previous estimate instead.
            r_gyro = self._rest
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
            r_gyro = (rx_gyro, ry_gyro, rz_gyro)

        self._fuse(r_gyro, acc)
        return flags | disturbed(acc)

    def _step_without_gyro(self, acc, dt: float) -> int:
        # An untrusted gyro: Rgyro = Rest(n-1), as the seed does when the gyro cannot be used;
        # the rate memory keeps the last trusted rate.
        self._fuse(self._rest, acc)
        return disturbed(acc)

    def _fuse(self, r_gyro, acc) -> None:
        """Rest(n) from Rgyro and Racc (None: not trusted) with the seed's weighted mean."""
        p = self.params
        if acc is None:
            # No accelerometer this step: the gyro alone, the limit of an infinite weight.
            self._rest = normalize(r_gyro)
            return
        rx_acc, ry_acc, rz_acc = normalize(acc)  # the seed insists: Racc normalised
        w = p.w_gyro
        est = ((rx_acc + w * r_gyro[0]) / (1 + w),
               (ry_acc + w * r_gyro[1]) / (1 + w),
               (rz_acc + w * r_gyro[2]) / (1 + w))
        if math.hypot(*est) == 0.0:
            est = r_gyro  # Racc exactly opposite w·Rgyro (w = 1): the mean has no direction
        self._rest = normalize(est)
