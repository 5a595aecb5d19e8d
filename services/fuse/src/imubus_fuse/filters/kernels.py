"""Compiled pieces shared by the filters' batch paths: the input guard over arrays, quaternion maths.

run_batch(gyro, acc, dt, acc_trusted, gyro_trusted) takes dt[i] as the time (s) since the previous
sample of the stream (dt[0]: since the last accepted sample before the batch); the guard adds up
the dt of rejected samples, so each accepted sample sees the time since the last accepted one,
exactly what update() is given.
"""

import math

import numba
import numpy as np
from imubus_contract.messages import ACC_IGNORED, GAP, GYRO_SKIPPED, HAS_BIAS, INPUT_REJECTED

from .base import MAX_ACC, MAX_GYRO, REASONS, Filter

# What the guard decided for a sample.
REJECT, WAIT, INIT, STEP = 0, 1, 2, 3  # WAIT: not initialised and no trusted accelerometer yet
_R = {name: k for k, name in enumerate(REASONS)}
_GYRO_NONFINITE, _ACC_NONFINITE, _ACC_ZERO = _R["gyro_nonfinite"], _R["acc_nonfinite"], _R["acc_zero"]
_ACC_ABSURD, _GYRO_ABSURD, _TIME = _R["acc_absurd"], _R["gyro_absurd"], _R["time_not_increasing"]


@numba.njit(cache=True)
def _reason(gyro, acc, use_gyro, use_acc, initialised, dt, max_dt):
    """Index into REASONS of why the sample is unusable, or -1 (the order of Filter._check)."""
    if use_gyro:
        gx, gy, gz = gyro[0], gyro[1], gyro[2]
        if not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)):
            return _GYRO_NONFINITE
        if math.hypot(math.hypot(gx, gy), gz) > MAX_GYRO:
            return _GYRO_ABSURD
    if use_acc:
        ax, ay, az = acc[0], acc[1], acc[2]
        if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
            return _ACC_NONFINITE
        norm = math.hypot(math.hypot(ax, ay), az)
        if norm == 0.0:
            return _ACC_ZERO
        if norm > MAX_ACC:
            return _ACC_ABSURD
    if initialised and not (dt > 0.0) and not (dt < -max_dt):
        return _TIME
    return -1


@numba.njit(cache=True)
def guard(gyro, acc, dt, acc_ok, gyro_ok, initialised, max_dt, action, dt_eff, reason, jump):
    """Filter.update's decisions for every sample, in order; returns whether the filter ends initialised."""
    carry = 0.0
    for i in range(len(dt)):
        d = dt[i] + carry
        dt_eff[i] = d
        jump[i] = False
        r = _reason(gyro[i], acc[i], gyro_ok[i], acc_ok[i], initialised, d, max_dt)
        reason[i] = r
        if r >= 0:
            action[i] = REJECT
            carry = d
            continue
        carry = 0.0
        if initialised and (d > max_dt or d < -max_dt):
            jump[i] = True
            initialised = False
        if not initialised:
            if acc_ok[i]:
                action[i] = INIT
                initialised = True
            else:
                action[i] = WAIT
        else:
            action[i] = STEP
    return initialised


class Guarded:
    """The guard's decisions for one batch, and the bookkeeping that goes with them."""

    def __init__(self, filt, gyro, acc, dt, acc_trusted, gyro_trusted):
        n = len(dt)
        self.gyro = np.ascontiguousarray(gyro, dtype=np.float64).reshape(n, 3)
        self.acc = np.ascontiguousarray(acc, dtype=np.float64).reshape(n, 3)
        self.dt = np.ascontiguousarray(dt, dtype=np.float64)
        self.acc_ok = _bools(acc_trusted, n)
        self.gyro_ok = _bools(gyro_trusted, n)
        self.action = np.empty(n, dtype=np.int8)
        self.dt_eff = np.empty(n)
        self.reason = np.empty(n, dtype=np.int8)
        self.jump = np.empty(n, dtype=np.bool_)
        filt.initialised = bool(guard(self.gyro, self.acc, self.dt, self.acc_ok, self.gyro_ok, filt.initialised,
                                      float(filt.params.max_dt), self.action, self.dt_eff, self.reason, self.jump))
        counts = np.bincount(self.reason[self.reason >= 0], minlength=len(REASONS))
        for k, name in enumerate(REASONS):
            filt.rejected[name] += int(counts[k])
        filt.rejected["time_jump"] += int(self.jump.sum())

    def flags(self, filt, step_flags, numeric: int = 0) -> np.ndarray:
        """update()'s flags for every sample, from the guard's decisions and the steps' own flags."""
        filt.rejected["numeric"] += int(numeric)
        base = np.uint32(HAS_BIAS if filt.bias is not None else 0)
        rejected = self.action == REJECT
        flags = np.full(len(self.action), base, dtype=np.uint32)
        flags |= np.where(~self.acc_ok, np.uint32(ACC_IGNORED), np.uint32(0))
        flags |= np.where(~self.gyro_ok | (self.action == WAIT) | (self.action == INIT),
                          np.uint32(GYRO_SKIPPED), np.uint32(0))
        flags |= np.where(self.jump, np.uint32(GAP), np.uint32(0))
        flags |= np.where(self.action == STEP, step_flags.astype(np.uint32), np.uint32(0))
        flags[rejected] = base | np.uint32(INPUT_REJECTED)
        return flags


def _bools(values, n):
    if values is None:
        return np.ones(n, dtype=np.bool_)
    return np.ascontiguousarray(values, dtype=np.bool_).reshape(n)


# -- quaternion maths (w, x, y, z; sensor to earth) ------------------------------------------------------
@numba.njit(cache=True)
def quat_from_up(ux, uy, uz, q):
    """q (4,) = the yaw-zero sensor-to-earth rotation taking up onto earth z (as frames.quat_from_up)."""
    roll = math.atan2(uy, uz)
    pitch = math.atan2(-ux, math.hypot(uy, uz))
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    q[0], q[1], q[2], q[3] = cr * cp, sr * cp, cr * sp, -sr * sp


@numba.njit(cache=True)
def up_from_quat(q, up):
    """up (3,) = R(q)ᵀ·[0, 0, 1], normalised (as frames.up_from_quat)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
    n = math.hypot(math.hypot(ux, uy), uz)
    up[0], up[1], up[2] = ux / n, uy / n, uz / n


@numba.njit(cache=True)
def rotate_body(q, wx, wy, wz, dt):
    """q ← q ⊗ exp(ω·dt/2): the sensor turned by the body rate ω (rad/s) for dt s; renormalised."""
    angle = math.hypot(math.hypot(wx, wy), wz) * dt
    if angle < 1e-12:
        dw, dx, dy, dz = 1.0, wx * dt / 2, wy * dt / 2, wz * dt / 2
    else:
        s = math.sin(angle / 2) * dt / angle
        dw, dx, dy, dz = math.cos(angle / 2), wx * s, wy * s, wz * s
    w, x, y, z = q[0], q[1], q[2], q[3]
    nw = w * dw - x * dx - y * dy - z * dz
    nx = w * dx + x * dw + y * dz - z * dy
    ny = w * dy - x * dz + y * dw + z * dx
    nz = w * dz + x * dy - y * dx + z * dw
    normalise4(nw, nx, ny, nz, q)


@numba.njit(cache=True)
def normalise4(w, x, y, z, q):
    """q (4,) = (w, x, y, z) / norm."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n


@numba.njit(cache=True)
def is_unit(v):
    """Finite and of norm 1 within 1e-9 (the base class's safety check)."""
    s = 0.0
    for k in range(len(v)):
        s += v[k] * v[k]
    n = math.sqrt(s)
    return math.isfinite(n) and abs(n - 1.0) < 1e-9


class CompiledFilter(Filter):
    """A filter whose whole state is one float array moved by compiled kernels (live and batch alike).

    Subclasses provide, as numba functions: _k_fresh(s, p) (the state of a new filter), _k_init(s, p,
    acc) (attitude from one accelerometer reading, other state kept), _k_step(s, p, gyro, acc,
    has_gyro, has_acc, dt) -> flags, _k_out(s, up, q, bias), and _k_run(...) (the batch loop);
    _params() packs the Params into the float array p the kernels read.
    """

    native_quaternion = True
    HAS_BIAS = False
    STATE_SIZE = 0

    def reset(self) -> None:
        super().reset()
        self._p = self._params()
        self._s = np.zeros(self.STATE_SIZE)
        self._up, self._q, self._b = np.zeros(3), np.zeros(4), np.zeros(3)
        type(self)._k_fresh(self._s, self._p)
        self._publish()

    def _params(self) -> np.ndarray:
        raise NotImplementedError

    def _publish(self) -> None:
        type(self)._k_out(self._s, self._up, self._q, self._b)
        self._up_t = tuple(self._up.tolist())
        self._q_t = tuple(self._q.tolist())
        self._b_t = tuple(self._b.tolist()) if self.HAS_BIAS else None

    @property
    def up(self):
        return self._up_t

    @property
    def quaternion(self):
        return self._q_t

    @property
    def bias(self):
        return self._b_t

    def _initialise(self, gyro, acc) -> None:
        type(self)._k_init(self._s, self._p, np.array(acc, dtype=np.float64))
        self._publish()

    def _step(self, gyro, acc, dt: float) -> int:
        return self._kernel_step(gyro, acc, True, dt)

    def _step_without_gyro(self, acc, dt: float) -> int:
        return self._kernel_step(_ZERO3, acc, False, dt)

    def _kernel_step(self, gyro, acc, has_gyro, dt) -> int:
        has_acc = acc is not None
        flags = type(self)._k_step(self._s, self._p, np.array(gyro, dtype=np.float64),
                                 np.array(acc if has_acc else _ZERO3, dtype=np.float64), has_gyro, has_acc, float(dt))
        self._publish()
        return int(flags)

    def run_batch(self, gyro, acc, dt, acc_trusted=None, gyro_trusted=None) -> dict:
        """The whole batch through the compiled loop; equal to update() sample by sample."""
        g = Guarded(self, gyro, acc, dt, acc_trusted, gyro_trusted)
        n = len(g.dt)
        up, q, bias = np.empty((n, 3)), np.empty((n, 4)), np.empty((n, 3))
        step_flags = np.zeros(n, dtype=np.uint32)
        numeric = type(self)._k_run(self._s, self._p, g.action, g.gyro, g.acc, g.dt_eff, g.acc_ok, g.gyro_ok,
                                  up, q, bias, step_flags)
        self._publish()
        return {"up": up, "q": q, "flags": g.flags(self, step_flags, numeric),
                "bias": bias if self.HAS_BIAS else None}


_ZERO3 = (0.0, 0.0, 0.0)


def unit_quat_and_up(q) -> tuple[tuple, tuple]:
    """A library's quaternion (any precision) renormalised in double, and its up, R(q)ᵀ·[0, 0, 1]."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
    m = math.hypot(ux, uy, uz)
    return (w, x, y, z), (ux / m, uy / m, uz / m)


def forward_fill(moves: np.ndarray, rows: np.ndarray, first) -> np.ndarray:
    """rows (n, k) where moves is True; every other row repeats the last moved one (before any: first)."""
    n = len(moves)
    last = np.maximum.accumulate(np.where(moves, np.arange(n), -1))
    out = np.empty_like(rows)
    out[last >= 0] = rows[last[last >= 0]]
    out[last < 0] = first
    return out
