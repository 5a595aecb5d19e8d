"""Gyro-bias learning: the correction the accelerometer keeps making is integrated into a bias.

Each step the accelerometer turns Rgyro onto Rest by the small rotation Rest × Rgyro (rad).
A gyro bias makes that correction persistent and one-signed, so its integral, divided by the
time constant tau_bias, estimates the bias (a Mahony-style integral term), which is then
subtracted from the rates before they turn Rest. With the accelerometer's time constant
tau_acc the loop is a second-order system with damping 0.5·sqrt(tau_bias/tau_acc): tau_bias of
at least 4·tau_acc keeps it from overshooting, and the bias then settles in about tau_bias.
Only directions perpendicular to gravity are observable; the bias along the current "up" is
left alone, and only X and Y are learned unless bias_z is set. The estimate is clamped to
bias_max_dps, and a correction faster than that bias (a start far off, a disturbance) is not
counted: counted up to the bound, a start 90° off wound the bias 1.2 deg/s off, which took
minutes to unlearn. On top of starlino_tau.
"""

from dataclasses import dataclass

from .base import param, register
from .starlino_dcm import BIAS_FROM_CORRECTION
from .starlino_tau import StarlinoTau, TauParams


@dataclass(frozen=True)
class BiasParams(TauParams):
    """Parameters of the gyro-bias learning."""

    # 20 s = 20·tau_acc: well damped (0.5·sqrt(20) = 2.2), and slow enough that a linear
    # acceleration of a second or two moves the bias by only a small fraction of its effect.
    tau_bias: float = param(20.0, unit="s", gt=0.0, help="time constant of the gyro-bias estimate")
    # Well above the residual of a start-up zero-rate measurement (a fraction of a deg/s) and the
    # offset of an uncalibrated MEMS gyro (a few deg/s), yet a bound on what a long disturbance can wind up.
    bias_max_dps: float = param(5.0, unit="deg/s", ge=0.0, help="the bias estimate is clamped to ± this on each axis")
    # Off by default: a Z bias moves "up" only while the sensor is tilted, and on a board without
    # a Z gyro (the seed's, GYRO_Z_ABSENT) a real turn about Z would be learned as one.
    bias_z: bool = param(False, help="also learn the Z gyro's bias (observable only while the sensor is tilted)")


@register
class StarlinoBias(StarlinoTau):
    """starlino_tau that learns the gyro bias from its own accelerometer corrections."""

    name = "starlino_bias"
    Params = BiasParams
    FEATURES = {"learn_bias": BIAS_FROM_CORRECTION}
    has_bias = True
