"""The seed's filter turned by all three gyro rates at once (its DCM direction): no |Rz| blind spot.

The seed moves the angles Axz and Ayz separately and rebuilds Rgyro from them, which breaks
down near |RzEst| = 0 (it skips the gyro there) and ignores the coupling between the axes.
Here Rgyro is Rest(n-1) turned exactly by the body rotation over the step: an earth-fixed
direction seen from the sensor obeys d(up)/dt = -ω × up, so over dt it turns by the rotation
vector -ω·dt (Rodrigues' formula). The weighted mean with the accelerometer is the seed's.

The family built on this class (starlino_tau, _adaptive, _bias, _plus) changes only the hooks
_rate, _turned, _acc_trust, _acc_reading, _acc_weight and _corrected; run_batch runs the same steps compiled
(seed_kernels.run).
"""

import math
from dataclasses import dataclass

import numpy as np
from imubus_contract import frames

from . import seed_kernels
from .base import REASONS, UP, Filter, Params, normalize, param, register


def rotate(v, t):
    """v turned by the rotation vector t (rad): v + a·(t × v) + b·t × (t × v), Rodrigues."""
    theta2 = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
    theta = math.sqrt(theta2)
    if theta < seed_kernels.SMALL_ANGLE:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0  # sin θ/θ and (1 - cos θ)/θ², by their series
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    c = cross(t, v)
    d = cross(t, c)
    return (v[0] + a * c[0] + b * d[0], v[1] + a * c[1] + b * d[1], v[2] + a * c[2] + b * d[2])


def cross(a, b):
    """a × b for 3-tuples."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@dataclass(frozen=True)
class DcmParams(Params):
    """Parameters of the seed's filter with the rotation-vector gyro step."""

    w_gyro: float = param(10.0, ge=0.0, help="weight of the gyro estimate against the accelerometer (seed: 5..20)")


@register
class StarlinoDcm(Filter):
    """Rest(n) = normalize((Racc + w·Rgyro) / (1 + w)), Rgyro = Rest(n-1) turned by -ω·dt."""

    name = "starlino_dcm"
    Params = DcmParams

    def reset(self) -> None:
        super().reset()
        self._rest = UP

    @property
    def up(self):
        return self._rest

    def _initialise(self, gyro, acc) -> None:
        self._rest = normalize(acc)

    def _step(self, gyro, acc, dt: float) -> int:
        return self._advance(self._rate(gyro), acc, dt)

    def _step_without_gyro(self, acc, dt: float) -> int:
        return self._advance(None, acc, dt)

    def _advance(self, omega, acc, dt: float) -> int:
        """Rgyro from the body rate omega (None: unknown, Rgyro = Rest(n-1)), then the weighted mean."""
        r_gyro = self._rest
        if omega is not None:
            turn = (-omega[0] * dt, -omega[1] * dt, -omega[2] * dt)
            r_gyro = normalize(rotate(self._rest, turn))
            self._turned(turn)
        if acc is None:
            self._rest = r_gyro  # the gyro alone: the limit of an infinite weight
            return 0
        trust = self._acc_trust(acc, dt)
        racc = normalize(self._acc_reading(acc, dt))
        if trust == 0.0:
            self._rest = r_gyro  # the reading is judged not to be gravity: the gyro alone
            return 0
        alpha = self._acc_weight(dt, trust)
        # The seed's (Racc + w·Rgyro) / (1 + w), written with alpha = 1/(1 + w).
        est = tuple(alpha * racc[k] + (1.0 - alpha) * r_gyro[k] for k in range(3))
        if math.hypot(*est) == 0.0:
            est = r_gyro  # Racc exactly opposite Rgyro at alpha = 1/2: the mean has no direction
        self._rest = normalize(est)
        if omega is not None:
            self._corrected(r_gyro, self._rest, dt)
        return 0

    # -- hooks of the family ------------------------------------------------------------------------
    def _rate(self, gyro):
        """The body rate used to turn Rest, rad/s."""
        return gyro

    def _turned(self, turn) -> None:
        """Earth-fixed directions seen from the sensor turned by the rotation vector turn (rad) this step."""

    def _acc_trust(self, acc, dt: float) -> float:
        """How far to trust this accelerometer reading: 1 fully, 0 not at all."""
        return 1.0

    def _acc_reading(self, acc, dt: float):
        """The accelerometer vector whose direction is Racc."""
        return acc

    def _acc_weight(self, dt: float, trust: float) -> float:
        """The accelerometer's share alpha = 1/(1 + wGyro) of the weighted mean this step."""
        return 1.0 / (1.0 + self.params.w_gyro)

    def _corrected(self, r_gyro, rest, dt: float) -> None:
        """The accelerometer moved Rgyro to Rest this step (dt s long)."""

    # -- compiled batch path ------------------------------------------------------------------------
    def _kernel_options(self) -> dict:
        """The features and their parameters, for seed_kernels.config."""
        return {"max_dt": self.params.max_dt, "w_gyro": self.params.w_gyro}

    def _state(self) -> np.ndarray:
        """The filter's state as the kernel's state array."""
        s = np.zeros(seed_kernels.STATE_SIZE)
        s[seed_kernels.S_INIT] = self.initialised
        s[seed_kernels.S_UP:seed_kernels.S_UP + 3] = self._rest
        return s

    def _load_state(self, s: np.ndarray) -> None:
        """Take the state back from the kernel's state array."""
        self.initialised = bool(s[seed_kernels.S_INIT])
        self._rest = tuple(s[seed_kernels.S_UP:seed_kernels.S_UP + 3].tolist())

    def run_batch(self, gyro, acc, dt, acc_trusted, gyro_trusted) -> dict:
        """update() over n samples at compiled speed; dt[i] is the time since the previous sample, s.

        dt[0] counts from the last sample accepted before this batch; the time of a rejected
        sample is carried over to the next one, so every step sees the time since the last
        accepted sample, as update() does. Returns up (n, 3), q (n, 4), flags (n,) u4, bias (n, 3) or None.
        """
        dt = np.ascontiguousarray(dt, dtype=np.float64).reshape(-1)
        n = len(dt)
        gyro = np.ascontiguousarray(gyro, dtype=np.float64).reshape(n, 3)
        acc = np.ascontiguousarray(acc, dtype=np.float64).reshape(n, 3)
        acc_trusted = np.ascontiguousarray(acc_trusted, dtype=np.bool_).reshape(n)
        gyro_trusted = np.ascontiguousarray(gyro_trusted, dtype=np.bool_).reshape(n)
        up, bias = np.empty((n, 3)), np.empty((n, 3))
        flags = np.empty(n, dtype=np.uint32)
        counts = np.zeros(len(REASONS), dtype=np.int64)
        s = self._state()
        seed_kernels.run(seed_kernels.config(**self._kernel_options()), s, gyro, acc, dt, acc_trusted,
                         gyro_trusted, up, bias, flags, counts)
        self._load_state(s)
        for reason, count in zip(REASONS, counts.tolist()):
            self.rejected[reason] += count
        has_bias = self.bias is not None
        return {"up": up, "q": frames.quat_from_up(up).reshape(n, 4), "flags": flags,
                "bias": bias if has_bias else None}
