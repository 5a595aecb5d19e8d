"""VQF (Laidig & Seel 2023) in its 6D form, through the `vqf` package's C++ implementation."""

import math
from dataclasses import dataclass

import numpy as np
import vqf
from imubus_contract import frames
from imubus_contract.compiled import entry

from . import driver
from .base import Params, param, register
from .geometry import kernel, norm3
from .library import LibraryFilter

TINY_ACC = 1e-6  # m/s²; a smaller reading keeps its direction at this length (VQF squares components)
# updateBatch and the checks around it cost about as much as this many samples stepped one by one: a
# shorter run of trusted steps (a live batch of one, say) goes sample by sample, with the same outputs.
BATCH_MIN = 16


@dataclass(frozen=True)
class VqfParams(Params):
    """The VQF settings worth changing for a 6D filter (the others keep the library's defaults)."""

    tau_acc: float = param(3.0, unit="s", gt=0.0,
                           help="time constant of the accelerometer low-pass in the near-inertial frame (VQF's "
                                "tauAcc)")
    motion_bias: bool = param(True, help="estimate the gyro bias during motion (VQF's motionBiasEstEnabled)")
    rest_bias: bool = param(True, help="detect rest and estimate the gyro bias there (VQF's restBiasEstEnabled)")
    rate: float = param(0.0, unit="Hz", ge=0.0,
                        help="the nominal sample rate VQF is built for; 0: 1 / the first interval")


@register
class Vqf(LibraryFilter):
    """VQF 6D: gyro strapdown integration corrected by the accelerometer low-passed in an almost-inertial frame.

    VQF assumes a constant sample time: it is built for `rate` (or the first interval) and each
    sample's rate is scaled by dt / Ts, so the integrated rotation is exact when the interval
    jitters. Its quat6D is sensor-to-earth (w, x, y, z, z up) like ours, yaw integrated. Bias
    estimate: VQF's, HAS_BIAS.
    """

    name = "vqf"
    Params = VqfParams
    has_bias = True

    def reset(self) -> None:
        super().reset()
        self._vqf = None
        self._ts = 0.0
        self._pending = None  # the initialising reading, fed once the sample time is known
        self._gyr, self._acc = np.zeros(3), np.zeros(3)  # what the library takes: filled, not made, each sample
        self._prepare = entry(_prepare, self._in, 1.0, self._gyr, self._acc)

    def _initialise(self, acc) -> None:
        a = _acc(acc)
        if self._vqf is None:
            self._pending = a
            u = a / np.linalg.norm(a)
            self._row[0:4], self._row[4:7] = frames.quat_from_up(u), u
        else:
            # A restart (time jump): the attitude starts again, the bias is still the sensor's.
            bias = self._vqf.getBiasEstimate()[0]
            self._vqf.resetState()
            self._vqf.setBiasEstimate(bias, -1.0)
            self._vqf.updateAcc(a)
            self._outputs(self._vqf.getQuat6D(), self._vqf.getBiasEstimate()[0], self._row)

    def _create(self, dt: float) -> None:
        p = self.params
        self._ts = 1.0 / p.rate if p.rate > 0 else dt
        self._vqf = vqf.VQF(self._ts, tauAcc=p.tau_acc, motionBiasEstEnabled=p.motion_bias,
                            restBiasEstEnabled=p.rest_bias)
        self._vqf.updateAcc(self._pending)
        self._pending = None

    def _step(self, dt, use_gyro, use_acc):
        if self._vqf is None:
            self._create(dt)
        g, a = self._gyr, self._acc
        self._prepare(self._in, dt / self._ts, g, a)
        if use_gyro and use_acc:
            self._vqf.update(g, a)  # updateGyr then updateAcc, in one call: the usual sample
        elif use_gyro:
            self._vqf.updateGyr(g)
        elif use_acc:
            self._vqf.updateAcc(a)
        return self._vqf.getQuat6D(), self._vqf.getBiasEstimate()[0]

    def _steps(self, inp, action, dt, flags, rows, lo, hi) -> None:
        """updateBatch over every run of at least BATCH_MIN fully trusted steps, one sample at a time elsewhere."""
        fast = ((action[lo:hi] == driver.STEP) & (inp["acc_ok"][lo:hi] != 0) & (inp["gyro_ok"][lo:hi] != 0)).tolist()
        i = lo
        while i < hi:
            j = i
            while j < hi and fast[j - lo]:
                j += 1
            if j - i >= BATCH_MIN and self._vqf is not None:
                state = self._vqf.state
                if self._batch(inp[i:j], dt[i:j], rows[i:j]):
                    i = j
                    continue
                self._vqf.state = state  # the library went wrong in the run: sample by sample, as update() would
            elif j == i or self._vqf is None:
                j = i + 1  # (the first step creates the library, which needs the first interval)
            super()._steps(inp, action, dt, flags, rows, i, j)
            i = j

    def _batch(self, inp, dt, rows) -> bool:
        """updateBatch over a run of trusted steps; False (rows unusable) if any output is not a unit vector."""
        acc = inp["acc"]
        norm = np.hypot(np.hypot(acc[:, 0], acc[:, 1]), acc[:, 2])  # a squared 1e-300 would underflow
        tiny = norm < TINY_ACC
        if tiny.any():
            acc[tiny] *= (TINY_ACC / norm[tiny])[:, None]
        out = self._vqf.updateBatch(np.ascontiguousarray(inp["gyro"] * (dt / self._ts)[:, None]),
                                    np.ascontiguousarray(acc))
        # Element by element (no reductions), so a sample's outputs do not depend on the run it is in.
        w, x, y, z = out["quat6D"].T
        n = np.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / n, x / n, y / n, z / n
        ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
        m = np.sqrt(ux * ux + uy * uy + uz * uz)
        q, up = np.column_stack([w, x, y, z]), np.column_stack([ux / m, uy / m, uz / m])
        if not np.all(np.abs(np.sqrt(np.sum(up * up, axis=1)) - 1.0) < 1e-9):
            return False
        rows[:, 0:4], rows[:, 4:7], rows[:, 7:10] = q, up, out["bias"]
        self._row[:] = rows[-1]
        return True


@kernel
def _prepare(inp, scale, gyr, acc):
    """What VQF takes from sample inp[0]: the rate times scale (dt / Ts), the reading lengthened to TINY_ACC if
    shorter."""
    r = inp[0]
    norm = norm3(r.acc[0], r.acc[1], r.acc[2])
    k = TINY_ACC / norm if norm < TINY_ACC else 1.0
    for i in range(3):
        gyr[i] = r.gyro[i] * scale
        acc[i] = r.acc[i] * k


def _acc(acc) -> np.ndarray:
    a = np.array(acc, dtype=float)
    norm = math.hypot(a[0], a[1], a[2])
    return a * (TINY_ACC / norm) if norm < TINY_ACC else a
