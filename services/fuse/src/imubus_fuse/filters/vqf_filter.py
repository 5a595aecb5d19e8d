"""VQF (Laidig & Seel 2023) in its 6D form, through the `vqf` package's C++ implementation."""

import math
from dataclasses import dataclass

import numpy as np
import vqf
from imubus_contract import frames
from imubus_contract.messages import INPUT_REJECTED

from .base import UP, Filter, Params, param, register
from .kernels import INIT, STEP, Guarded, forward_fill, unit_quat_and_up

TINY_ACC = 1e-6  # m/s²; a smaller reading keeps its direction at this length (VQF squares components)


@dataclass(frozen=True)
class VqfParams(Params):
    """The VQF settings worth changing for a 6D filter (the others keep the library's defaults)."""

    tau_acc: float = param(3.0, gt=0.0, help="s; time constant of the accelerometer low-pass in the "
                                             "near-inertial frame (VQF's tauAcc)")
    motion_bias: bool = param(True, help="estimate the gyro bias during motion (VQF's motionBiasEstEnabled)")
    rest_bias: bool = param(True, help="detect rest and estimate the gyro bias there (VQF's restBiasEstEnabled)")
    rate: float = param(0.0, ge=0.0, help="Hz; the nominal sample rate VQF is built for; 0: 1 / the first interval")


@register
class Vqf(Filter):
    """VQF 6D: gyro strapdown integration corrected by the accelerometer low-passed in an almost-inertial frame.

    VQF assumes a constant sample time: it is built for `rate` (or the first interval) and each
    sample's rate is scaled by dt / Ts, so the integrated rotation is exact when the interval
    jitters. Its quat6D is sensor-to-earth (w, x, y, z, z up) like ours, yaw integrated. Bias
    estimate: VQF's, HAS_BIAS.
    """

    name = "vqf"
    Params = VqfParams
    native_quaternion = True

    def reset(self) -> None:
        super().reset()
        self._vqf = None
        self._ts = 0.0
        self._pending = None  # the initialising reading, fed once the sample time is known
        self._q, self._up, self._bias = (1.0, 0.0, 0.0, 0.0), UP, (0.0, 0.0, 0.0)

    @property
    def up(self):
        return self._up

    @property
    def quaternion(self):
        return self._q

    @property
    def bias(self):
        return self._bias

    def _initialise(self, gyro, acc) -> None:
        a = _acc(acc)
        if self._vqf is None:
            self._pending = a
            u = a / np.linalg.norm(a)
            self._up = tuple(u.tolist())
            self._q = tuple(frames.quat_from_up(u).tolist())
        else:
            # A restart (time jump): the attitude starts again, the bias is still the sensor's.
            bias = self._vqf.getBiasEstimate()[0]
            self._vqf.resetState()
            self._vqf.setBiasEstimate(bias, -1.0)
            self._vqf.updateAcc(a)
            self._publish()

    def _create(self, dt: float) -> None:
        p = self.params
        self._ts = 1.0 / p.rate if p.rate > 0 else dt
        self._vqf = vqf.VQF(self._ts, tauAcc=p.tau_acc, motionBiasEstEnabled=p.motion_bias,
                            restBiasEstEnabled=p.rest_bias)
        self._vqf.updateAcc(self._pending)
        self._pending = None

    def _publish(self) -> None:
        self._q, self._up = unit_quat_and_up(self._vqf.getQuat6D())
        self._bias = tuple(self._vqf.getBiasEstimate()[0].tolist())

    def _step(self, gyro, acc, dt: float) -> int:
        return self._move(np.array(gyro, dtype=float), acc, dt)

    def _step_without_gyro(self, acc, dt: float) -> int:
        return self._move(None, acc, dt)

    def _move(self, gyro, acc, dt) -> int:
        if self._vqf is None:
            self._create(dt)
        if gyro is not None:
            self._vqf.updateGyr(gyro * (dt / self._ts))
        if acc is not None:
            self._vqf.updateAcc(_acc(acc))
        self._publish()
        return 0

    def run_batch(self, gyro, acc, dt, acc_trusted=None, gyro_trusted=None) -> dict:
        """updateBatch over every run of fully trusted steps, update() semantics elsewhere."""
        g = Guarded(self, gyro, acc, dt, acc_trusted, gyro_trusted)
        n = len(g.dt)
        first = np.array(self._q + self._up + self._bias)
        rows = np.empty((n, 10))
        step_flags = np.zeros(n, dtype=np.uint32)
        moves = g.action >= INIT
        fast = (g.action == STEP) & g.acc_ok & g.gyro_ok
        idx = np.flatnonzero(moves)
        numeric = k = 0
        while k < len(idx):
            if fast[idx[k]] and self._vqf is not None:
                end = k
                while end + 1 < len(idx) and fast[idx[end + 1]]:
                    end += 1
                run = idx[k:end + 1]
                state = self._vqf.state
                if not self._batch(g, run, rows):
                    # The library went wrong somewhere in the run: redo it sample by sample, as update() would.
                    self._vqf.state = state
                    for i in run:
                        numeric += self._one(g, i, rows, step_flags)
                k = end + 1
            else:
                numeric += self._one(g, idx[k], rows, step_flags)
                k += 1
        rows = forward_fill(moves, rows, first)
        return {"q": rows[:, 0:4], "up": rows[:, 4:7], "bias": rows[:, 7:10],
                "flags": g.flags(self, step_flags, numeric)}

    def _one(self, g, i, rows, step_flags) -> int:
        """Sample i as update() handles it, safety net included; 1 if the net caught it."""
        caught = 0
        if g.action[i] == INIT:
            self._initialise(None, g.acc[i])
        else:
            before = self._up
            self._move(g.gyro[i] if g.gyro_ok[i] else None, g.acc[i] if g.acc_ok[i] else None, g.dt_eff[i])
            if not _is_unit(self._up):
                rejected, initialised = self.rejected, self.initialised
                self.reset()
                self.rejected, self.initialised = rejected, initialised
                self._initialise(None, before)
                step_flags[i] |= INPUT_REJECTED
                caught = 1
        rows[i] = self._q + self._up + self._bias
        return caught

    def _batch(self, g, run, rows) -> bool:
        """updateBatch over the samples run; False (rows unusable) if any output is not a unit vector."""
        scale = (g.dt_eff[run] / self._ts)[:, None]
        acc = g.acc[run]
        norm = np.linalg.norm(acc, axis=1)
        tiny = norm < TINY_ACC
        if tiny.any():
            acc = acc.copy()
            acc[tiny] *= (TINY_ACC / norm[tiny])[:, None]
        out = self._vqf.updateBatch(np.ascontiguousarray(g.gyro[run] * scale), np.ascontiguousarray(acc))
        q = out["quat6D"]
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        w, x, y, z = q.T
        up = np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        if not np.all(np.abs(np.linalg.norm(up, axis=1) - 1.0) < 1e-9):
            return False
        rows[run, 0:4], rows[run, 4:7], rows[run, 7:10] = q, up, out["bias"]
        self._publish()
        return True


def _is_unit(v) -> bool:
    n = math.hypot(*v)
    return math.isfinite(n) and abs(n - 1.0) < 1e-9


def _acc(acc) -> np.ndarray:
    a = np.array(acc, dtype=float)
    norm = math.hypot(a[0], a[1], a[2])
    return a * (TINY_ACC / norm) if norm < TINY_ACC else a
