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


from dataclasses import dataclass

from .base import param, register
from .starlino_adaptive import AdaptiveParams
from .starlino_bias import BiasParams, StarlinoBias


@dataclass(frozen=True)
class PlusParams(BiasParams, AdaptiveParams):
    """Parameters of starlino_plus: those of starlino_adaptive and starlino_bias, and the mean's window."""

    # tau_acc: a second covers a hand move's back-and-forth, yet a bias of 0.2 deg/s costs
    # only about 0.2·(tau_acc + tau_mean) = 0.4 deg before the bias learning removes it.
    # tau_mean = tau_acc: two equal poles, the fastest response that does not overshoot.
    tau_mean: float = param(1.0, unit="s", ge=0.0,
                            help="window of the earth-frame accelerometer mean that gives Racc (0: the raw reading)")


@register
class StarlinoPlus(StarlinoBias):
    """starlino_dcm + _tau + _adaptive + _bias, with Racc from the accelerometer's earth-frame mean."""

    name = "starlino_plus"
    Params = PlusParams
    FEATURES = {"adaptive": 1.0, "learn_bias": 1.0, "mean_stages": 1.0}

    def pack(self):
        p = super().pack()
        if self.params.tau_mean == 0.0:
            p["mean_stages"] = 0.0  # no mean: Racc is the raw reading
        return p
