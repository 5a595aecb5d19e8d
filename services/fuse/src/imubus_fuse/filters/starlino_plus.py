"""The improved seed filter: every improvement of the family, and Racc averaged in the earth frame.

starlino_dcm's exact gyro step, starlino_tau's time constant, starlino_adaptive's trust and
starlino_bias's bias learning, plus one more step. A linear acceleration integrates to a change
of velocity, which stays bounded (a hand or a robot does not keep speeding up), so its mean over
T seconds is Δv/T and fades, while gravity's does not. Racc is therefore taken from the
accelerometer's mean over the last tau_mean seconds, kept in the earth frame (the mean is turned
with the gyro like Rest) and not weighted, so that back-and-forth motions cancel in it. The
correction then low-passes the direction twice (tau_mean, then tau_acc: two equal poles for the
defaults), which attenuates a linear acceleration at f Hz by about 1/(2πf·tau)² instead of
1/(2πf·tau). The adaptive trust still judges each raw reading and slows the correction while
the sensor is being shaken.
"""

import math
from dataclasses import dataclass

from . import seed_kernels
from .base import param, register
from .starlino_adaptive import AdaptiveParams, StarlinoAdaptive
from .starlino_bias import BiasParams, StarlinoBias
from .starlino_dcm import rotate

G = seed_kernels.STANDARD_GRAVITY


@dataclass(frozen=True)
class PlusParams(BiasParams, AdaptiveParams):
    """Parameters of starlino_plus: those of starlino_adaptive and starlino_bias, and the mean's window."""

    # tau_acc: a second covers a hand move's back-and-forth, yet a bias of 0.2 deg/s costs
    # only about 0.2·(tau_acc + tau_mean) = 0.4 deg before the bias learning removes it.
    # tau_mean = tau_acc: two equal poles, the fastest response that does not overshoot.
    tau_mean: float = param(1.0, ge=0.0, help="s; window of the earth-frame accelerometer mean that gives Racc (0: the raw reading)")


@register
class StarlinoPlus(StarlinoBias, StarlinoAdaptive):
    """starlino_dcm + _tau + _adaptive + _bias, with Racc from the accelerometer's earth-frame mean."""

    name = "starlino_plus"
    Params = PlusParams

    def reset(self) -> None:
        super().reset()
        self._earth_acc = (0.0, 0.0, 1.0)  # g, sensor frame: the accelerometer over the last tau_mean

    def _initialise(self, gyro, acc) -> None:
        super()._initialise(gyro, acc)
        self._earth_acc = (acc[0] / G, acc[1] / G, acc[2] / G)

    def _turned(self, turn) -> None:
        super()._turned(turn)
        self._earth_acc = rotate(self._earth_acc, turn)

    def _acc_reading(self, acc, dt: float):
        tau = self.params.tau_mean
        if tau == 0.0:
            return acc
        alpha = -math.expm1(-dt / tau)
        m = self._earth_acc
        self._earth_acc = tuple(m[k] + alpha * (acc[k] / G - m[k]) for k in range(3))
        # An exactly cancelled mean has no direction: fall back on the reading itself.
        return self._earth_acc if math.hypot(*self._earth_acc) > 0.0 else acc

    def _kernel_options(self) -> dict:
        return {**super()._kernel_options(), "tau_mean": self.params.tau_mean}

    def _state(self):
        s = super()._state()
        s[seed_kernels.S_EARTH_ACC:seed_kernels.S_EARTH_ACC + 3] = self._earth_acc
        return s

    def _load_state(self, s) -> None:
        super()._load_state(s)
        self._earth_acc = tuple(s[seed_kernels.S_EARTH_ACC:seed_kernels.S_EARTH_ACC + 3].tolist())
