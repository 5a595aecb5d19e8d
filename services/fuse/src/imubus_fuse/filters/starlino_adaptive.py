"""The accelerometer trusted by how much it looks like gravity alone: over- and under-weight handled.

The seed notes that a fixed weight is a compromise: the accelerometer also reads linear
acceleration. Two signs of it, both in g so they mean the same at any rate and on any board:
- the magnitude: | |acc|/g - 1 | (gravity alone reads 1 g);
- the jerk not explained by rotation: the accelerometer's mean over the last tau_change
  seconds is turned with the gyro like Rest, and |acc - mean| / tau_change (g/s) is how fast
  the specific force changes beyond what turning the sensor does to gravity.
The trust k = 1 / (1 + (off/norm_scale)² + (jerk/jerk_scale)²) stretches the time constant to
tau_acc / k smoothly; beyond norm_reject or jerk_reject the reading is not used at all.
On top of starlino_tau.
"""

from dataclasses import dataclass

from .base import param, register
from .starlino_tau import StarlinoTau, TauParams


@dataclass(frozen=True)
class AdaptiveParams(TauParams):
    """Parameters of the accelerometer's adaptive trust."""

    # 0.1 g off halves the trust: gravity alone is within a few hundredths of a g of 1 g after
    # calibration, so 0.1 g is a motion, not a calibration error.
    norm_scale_g: float = param(0.1, unit="g", gt=0.0,
                                help="|acc| this far from 1 g halves the accelerometer's trust")
    # Half a g off 1 g: the reading's direction can be wrong by up to 30°; better not used.
    norm_reject_g: float = param(0.5, unit="g", gt=0.0, help="|acc| further than this from 1 g is not used")
    tau_change: float = param(0.1, unit="s", gt=0.0,
                              help="window of the accelerometer mean the jerk is measured against")
    # 1 g/s: turning alone explains the change, so the noise floor is the sensor's noise over
    # tau_change (0.005 g / 0.1 s = 0.05 g/s); a hand move's jerk is several g/s.
    jerk_scale_g_per_s: float = param(1.0, unit="g/s", gt=0.0,
                                      help="a jerk (beyond rotation) this large halves the trust")
    jerk_reject_g_per_s: float = param(10.0, unit="g/s", gt=0.0, help="a larger jerk (an impact, a tap) is not used")


@register
class StarlinoAdaptive(StarlinoTau):
    """starlino_tau whose time constant stretches with |acc| off 1 g and with the jerk beyond rotation."""

    name = "starlino_adaptive"
    Params = AdaptiveParams
    FEATURES = {"adaptive": 1.0}
