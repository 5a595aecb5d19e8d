"""The improved seed filter: the seed's weighted mean, its Racc robust to linear acceleration by construction.

The seed's Rest(n) = normalize(alpha·Racc + (1 - alpha)·Rgyro), with starlino_dcm's exact gyro step
and starlino_tau's time constant (alpha = 1 - exp(-dt/tau_acc)). What changes is Racc, the gravity
reference, and what the weights follow.

Racc. A linear acceleration a integrates to a change of velocity, which stays bounded (a hand or a
robot does not keep speeding up): its mean over T seconds is Δv/T and fades, while gravity's does
not. So Racc is the accelerometer averaged where gravity stands still, in the frame the gyro keeps
fixed to the earth (the means are turned with the gyro like Rest), twice: a mean over tau_mean of a
mean over tau_mean. With the weighted mean that makes three equal poles, so a linear acceleration
at f Hz reaches Rest attenuated by about 1/(2πf·tau)³, where the seed's raw reading passes it at
1/(1 + wGyro) and one mean at 1/(2πf·tau)²; what is left of a translation is about
Δv / (g·tau), whatever the acceleration's size.

The weights. Every reading enters the means with the same weight. Down-weighting readings that
look disturbed (|acc| off 1 g, jerk: starlino_adaptive) breaks the cancellation the mean relies on
(an acceleration and its braking only cancel if both count, and the two look different), and
stretching the time constant during motion leaves the gyro's errors uncorrected exactly when they
grow: on recordings it was not tuned on, both made the filter several times worse than VQF. What
adapts instead is the gyro-bias learning, which linear acceleration would otherwise teach wrong:
  - in motion the bias integrates the reading's direction against Rest, a Mahony-style integral
    d(bias)/dt = -k·(Racc_raw × Rest) / (tau_acc·tau_bias), with k = 1 / (1 + L²/motion_level²),
    L the rms of the reading's departure from the earth-frame mean (the linear acceleration, seen
    where gravity does not move). The reading, not the correction, because the reading has no lag:
    the three poles remember 3·tau_acc seconds, over which a turning sensor's axes move, and a
    correction learnt in the wrong axes does not converge. Errors larger than bias_max·tau_acc
    are transients (a start far off, a shock) and are not counted;
  - at rest (gyro and accelerometer steady for rest_time) the gyro reads its bias directly, which
    it learns with the time constant tau_bias_rest.
Only directions perpendicular to gravity are observable in motion; bias_z learns the Z axis too.
A sensor that accelerates all the time and is never at rest keeps the bias it had: the error then
grows as the bias times 3·tau_acc (0.5 deg/s costs about 1.5°), where VQF and inertial, which
model how the bias turns the almost-inertial frame, keep learning it.
"""

from dataclasses import dataclass

from .base import param, register
from .starlino_bias import BiasParams, StarlinoBias
from .starlino_dcm import BIAS_FROM_ERROR


@dataclass(frozen=True)
class PlusParams(BiasParams):
    """Parameters of starlino_plus: starlino_bias's, the means, the bias learning's gate and the rest detector."""

    # 1 s: three poles of 1 s leave a translation's Δv/(g·tau) and cost a bias's b·3 s until it is learnt;
    # one second is a hand move's back-and-forth, and what a consumer gyro's scale error keeps small.
    tau_mean: float = param(1.0, unit="s", ge=0.0,
                            help="window of each of the two earth-frame accelerometer means that give Racc (0: the "
                                 "raw reading)")
    # On by default: a 3-axis gyro's Z bias turns Rest whenever the sensor is tilted. A board without a
    # Z gyro (GYRO_Z_ABSENT) switches gyro_z_absent on, which keeps it off.
    bias_z: bool = param(True, help="also learn the Z gyro's bias (observable only while the sensor is tilted)")
    gyro_z_absent: bool = param(False,
                                help="the gyro has no Z axis (a GYRO_Z_ABSENT stream): gz is taken as 0 and no Z "
                                     "bias is learnt")
    # 0.5 m/s² (0.05 g): the accelerometer's noise and a hand's tremor are well below it, a deliberate
    # move well above; the bias is learnt at half speed there.
    motion_level: float = param(0.5, unit="m/s²", gt=0.0,
                                help="rms linear acceleration (the reading's departure from the earth-frame mean) "
                                     "that halves the bias learning")
    motion_window: float = param(1.0, unit="s", gt=0.0, help="time constant of that rms")
    rest_gyro_dps: float = param(2.0, unit="deg/s", gt=0.0,
                                 help="at rest the rate stays within this of its rest_tau mean")
    rest_acc: float = param(0.5, unit="m/s²", gt=0.0,
                            help="at rest the accelerometer stays within this of its rest_tau mean")
    rest_time: float = param(1.5, unit="s", gt=0.0,
                             help="that long within both before the gyro reading counts as the bias")
    rest_tau: float = param(0.5, unit="s", gt=0.0, help="averaging time of the rest detector (a few tremor periods)")
    tau_bias_rest: float = param(2.0, unit="s", gt=0.0, help="time constant of the bias learnt at rest")


@register
class StarlinoPlus(StarlinoBias):
    """The seed's weighted mean with Racc from two earth-frame means and the bias learnt where it can be."""

    name = "starlino_plus"
    Params = PlusParams
    FEATURES = {"learn_bias": BIAS_FROM_ERROR, "mean_stages": 2.0, "rest": 1.0}

    def pack(self):
        p = super().pack()
        if self.params.tau_mean == 0.0:
            p["mean_stages"] = 0.0  # no mean: Racc is the raw reading
        return p
