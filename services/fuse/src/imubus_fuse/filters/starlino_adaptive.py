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

import math
from dataclasses import dataclass

from . import seed_kernels
from .base import param, register
from .starlino_dcm import rotate
from .starlino_tau import StarlinoTau, TauParams

G = seed_kernels.STANDARD_GRAVITY


@dataclass(frozen=True)
class AdaptiveParams(TauParams):
    """Parameters of the accelerometer's adaptive trust."""

    # 0.1 g off halves the trust: gravity alone is within a few hundredths of a g of 1 g after
    # calibration, so 0.1 g is a motion, not a calibration error.
    norm_scale: float = param(0.1, gt=0.0, help="g; |acc| this far from 1 g halves the accelerometer's trust")
    # Half a g off 1 g: the reading's direction can be wrong by up to 30°; better not used.
    norm_reject: float = param(0.5, gt=0.0, help="g; |acc| further than this from 1 g is not used")
    tau_change: float = param(0.1, gt=0.0, help="s; window of the accelerometer mean the jerk is measured against")
    # 1 g/s: turning alone explains the change, so the noise floor is the sensor's noise over
    # tau_change (0.005 g / 0.1 s = 0.05 g/s); a hand move's jerk is several g/s.
    jerk_scale: float = param(1.0, gt=0.0, help="g/s; a jerk (beyond rotation) this large halves the trust")
    jerk_reject: float = param(10.0, gt=0.0, help="g/s; a larger jerk (an impact, a tap) is not used")


@register
class StarlinoAdaptive(StarlinoTau):
    """starlino_tau whose time constant stretches with |acc| off 1 g and with the jerk beyond rotation."""

    name = "starlino_adaptive"
    Params = AdaptiveParams

    def reset(self) -> None:
        super().reset()
        self._mean_acc = (0.0, 0.0, 1.0)  # g, sensor frame: the accelerometer over the last tau_change

    def _initialise(self, gyro, acc) -> None:
        super()._initialise(gyro, acc)
        self._mean_acc = (acc[0] / G, acc[1] / G, acc[2] / G)

    def _turned(self, turn) -> None:
        super()._turned(turn)
        self._mean_acc = rotate(self._mean_acc, turn)

    def _acc_trust(self, acc, dt: float) -> float:
        p = self.params
        a = (acc[0] / G, acc[1] / G, acc[2] / G)
        off = abs(math.hypot(*a) - 1.0)
        m = self._mean_acc
        jerk = math.hypot(a[0] - m[0], a[1] - m[1], a[2] - m[2]) / p.tau_change
        alpha = -math.expm1(-dt / p.tau_change)
        self._mean_acc = tuple(m[k] + alpha * (a[k] - m[k]) for k in range(3))
        if off > p.norm_reject or jerk > p.jerk_reject:
            return 0.0
        return 1.0 / (1.0 + (off / p.norm_scale) ** 2 + (jerk / p.jerk_scale) ** 2)

    def _kernel_options(self) -> dict:
        p = self.params
        return {**super()._kernel_options(), "adaptive": True, "norm_scale": p.norm_scale,
                "norm_reject": p.norm_reject, "tau_change": p.tau_change, "jerk_scale": p.jerk_scale,
                "jerk_reject": p.jerk_reject}

    def _state(self):
        s = super()._state()
        s[seed_kernels.S_MEAN_ACC:seed_kernels.S_MEAN_ACC + 3] = self._mean_acc
        return s

    def _load_state(self, s) -> None:
        super()._load_state(s)
        self._mean_acc = tuple(s[seed_kernels.S_MEAN_ACC:seed_kernels.S_MEAN_ACC + 3].tolist())
