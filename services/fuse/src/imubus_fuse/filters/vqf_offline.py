"""VQF's offline mode (vqf.offlineVQF): its forward and backward passes and a zero-phase low-pass, 6D."""

from dataclasses import dataclass

import numpy as np
import vqf

from .base import Params, param, register
from .smoothing import OfflineFilter


@dataclass(frozen=True)
class VqfOfflineParams(Params):
    """The VQF settings worth changing for a 6D filter (the others keep the library's defaults)."""

    tau_acc: float = param(3.0, unit="s", gt=0.0, help="time constant of the accelerometer low-pass in the "
                                                       "near-inertial frame (VQF's tauAcc)")
    motion_bias: bool = param(True, help="estimate the gyro bias during motion (VQF's motionBiasEstEnabled)")
    rest_bias: bool = param(True, help="detect rest and estimate the gyro bias there (VQF's restBiasEstEnabled)")


@register
class VqfOffline(OfflineFilter):
    """Offline only: VQF's own offline estimate, the reference for imubus's smoother.

    offlineVQF assumes one sample time: it is given the median interval, and each sample's rate is
    scaled by dt / Ts, so the integrated rotation is exact when the interval jitters. A reading
    that is not to be used reaches it as zeros (VQF skips a zero accelerometer reading).
    """

    name = "vqf_offline"
    Params = VqfOfflineParams

    def segment(self, gyro, acc, dt, acc_ok, gyro_ok):
        p = self.params
        ts = float(np.median(dt[1:])) if len(dt) > 1 else 0.01
        scaled = gyro * (np.concatenate([[0.0], dt[1:]]) / ts)[:, None]
        settings = dict(tauAcc=p.tau_acc, motionBiasEstEnabled=p.motion_bias, restBiasEstEnabled=p.rest_bias)
        out = vqf.offlineVQF(np.ascontiguousarray(scaled), np.ascontiguousarray(acc), None, ts, settings)
        w, x, y, z = out["quat6D"].T
        n = np.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / n, x / n, y / n, z / n
        up = np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        return np.column_stack([w, x, y, z]), up, out["bias"]
