"""The seed's weight as a time constant: the same behaviour at any sample rate.

With a fixed wGyro the accelerometer pulls Rest by 1/(1 + wGyro) of the gap every sample, so the
pull per second grows with the rate (wGyro = 10 is a 35 ms time constant at 286 Hz, 10 ms at
1 kHz). Here the gap closes as exp(-t/tau): per step the accelerometer's share is
alpha = 1 - exp(-dt/tau), i.e. wGyro = (1 - alpha)/alpha = 1/expm1(dt/tau) (about tau/dt), at
any rate; the gyro step is starlino_dcm's.
"""

from dataclasses import dataclass

from .base import Params, param, register
from .starlino_dcm import StarlinoDcm


@dataclass(frozen=True)
class TauParams(Params):
    """Parameters of the seed's filter with its weight as a time constant."""

    # 1 s: the tilt error a gyro bias b leaves is about b·tau (0.2 deg/s -> 0.2 deg), and a linear
    # acceleration lasting well under a second (a hand move, a step, a bump) is averaged out.
    tau_acc: float = param(1.0, unit="s", gt=0.0, help="time constant with which the accelerometer corrects the tilt")


@register
class StarlinoTau(StarlinoDcm):
    """starlino_dcm with wGyro = 1/expm1(dt/tau_acc): the accelerometer's pull fixed in seconds."""

    name = "starlino_tau"
    Params = TauParams
