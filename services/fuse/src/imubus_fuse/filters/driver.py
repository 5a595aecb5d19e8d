"""The one driver every filter runs through: the input guard, the numeric safety net and the batch loop.

A sample goes in as a SAMPLE record and comes out as an OUTPUT record; admit() decides what the
filter does with it (reject it, wait for a trusted accelerometer, initialise, step), the same for
every filter. A kernel filter's state and parameters are typed records (numpy structured dtypes:
named fields, the parameters in SI); its module supplies three compiled functions,

    init(s, p, gyro, acc)                               attitude from one reading, other state kept
    step(s, p, gyro, acc, has_gyro, has_acc, dt) -> int  one guarded step; its own flags
    output(s, o)                                        o.up, o.q, o.bias from the state

and a cached wrapper that inlines loop() over them:

    @kernel
    def _loop(s, flat, fresh, p, inp, out, counts):
        driver.loop(_init, _step, _output, s, flat, fresh, p, inp, out, counts, HAS_BIAS_OR_0)

update() and run_samples() (run_batch()'s) both call that wrapper, so the live and the offline results are the same
code. loop is inlined rather than given the functions as arguments at run time because numba
caches a function that receives functions as values under a new key in every process (each start
would compile again), while an inlined loop is compiled into the filter's own, cacheable wrapper.

A second wrapper takes the live service's records, CALIBRATED in and ATTITUDE out, in one call
(fuse_records()): at one sample a message, each call from Python costs more than a step.

    @kernel
    def _records(s, flat, fresh, p, src, inp, res, out, counts, t_last, before):
        return driver.records(_init, _step, _output, s, flat, fresh, p, src, inp, res, out, counts,
                              HAS_BIAS_OR_0, t_last, before)

numba's cache does not see edits to this file from the filters' caches (it keys them on the content
of the file that defines the cached function): after changing it, remove the __pycache__ directories
of the filters.
"""

import math
from typing import ClassVar

import numba
import numpy as np
from imubus_contract import codec
from imubus_contract.codec import HEADER_SIZE
from imubus_contract.compiled import entry
from imubus_contract.messages import (ACC_IGNORED, ACC_SATURATED, ATTITUDE, CALIBRATED, GAP, GYRO_SATURATED,
                                      GYRO_SKIPPED, GYRO_Z_ABSENT, HAS_BIAS, INPUT_REJECTED, RESTART,
                                      ZERO_RATE_UNCALIBRATED)

from .base import IDENTITY, NOT_FUSED, REASONS, SAMPLE, UP, Batch, Filter, ParamError
from .geometry import kernel, norm3

MAX_ACC = 1000.0  # m/s²; a larger reading is a broken sample, not a motion (about 100 g)
MAX_GYRO = 100.0  # rad/s; about 5700 deg/s, far beyond any gyro's range

# One sample out; every field float64 so that update() reads it as one flat array.
OUTPUT = np.dtype([("up", "<f8", 3), ("q", "<f8", 4), ("bias", "<f8", 3), ("flags", "<f8")])

# Input flags that still describe the attitude computed from the sample, so they are passed on.
PASSED_ON = np.uint32(GAP | RESTART | ZERO_RATE_UNCALIBRATED | ACC_SATURATED | GYRO_SATURATED | GYRO_Z_ABSENT)

# What the guard decides for a sample.
REJECT, WAIT, INIT, STEP = 0, 1, 2, 3  # WAIT: not initialised and no trusted accelerometer yet
_GYRO_NONFINITE, _GYRO_ABSURD = REASONS.index("gyro_nonfinite"), REASONS.index("gyro_absurd")
_ACC_NONFINITE, _ACC_ZERO = REASONS.index("acc_nonfinite"), REASONS.index("acc_zero")
_ACC_ABSURD = REASONS.index("acc_absurd")
_TIME, _TIME_JUMP = REASONS.index("time_not_increasing"), REASONS.index("time_jump")
_NUMERIC = REASONS.index("numeric")


def as_records(batch, dtype):
    """In compiled code: records as given, or those of a checked payload (bytes, bytearray) of that dtype."""


@numba.extending.overload(as_records, jit_options={"error_model": "numpy"})
def _as_records(batch, dtype):
    if isinstance(batch, numba.types.Array):
        return lambda batch, dtype: batch
    # Viewed here: a record array made in Python for each message costs more than a filter step.
    return lambda batch, dtype: np.frombuffer(batch, np.uint8)[HEADER_SIZE:].view(dtype)


# -- the guard ---------------------------------------------------------------------------------------
@kernel
def _reason(r, initialised, dt, max_dt):
    """Index into REASONS of why sample r cannot be used, or -1; an untrusted reading is not checked."""
    if r.gyro_ok != 0.0:
        gx, gy, gz = r.gyro[0], r.gyro[1], r.gyro[2]
        if not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)):
            return _GYRO_NONFINITE
        if norm3(gx, gy, gz) > MAX_GYRO:
            return _GYRO_ABSURD
    if r.acc_ok != 0.0:
        ax, ay, az = r.acc[0], r.acc[1], r.acc[2]
        if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
            return _ACC_NONFINITE
        norm = norm3(ax, ay, az)
        if norm == 0.0:
            return _ACC_ZERO
        if norm > MAX_ACC:
            return _ACC_ABSURD
    if initialised and not (dt > 0.0) and not (dt < -max_dt):
        return _TIME  # also catches a NaN dt; a jump back beyond max_dt re-initialises instead
    return -1


@kernel
def admit(r, initialised, carry, max_dt, has_bias, counts):
    """The guard's decision on sample r: (action, dt since the last accepted sample, flags); counts it.

    carry is the time of the rejected samples just before this one (s). A time jump beyond max_dt
    either way re-initialises: integrating the gyro over it would be meaningless.
    """
    dt = r.dt + carry
    flags = HAS_BIAS if has_bias else 0
    reason = _reason(r, initialised, dt, max_dt)
    if reason >= 0:
        counts[reason] += 1
        return REJECT, dt, flags | INPUT_REJECTED
    if r.acc_ok == 0.0:
        flags |= ACC_IGNORED
    if r.gyro_ok == 0.0:
        flags |= GYRO_SKIPPED
    if initialised and (dt > max_dt or dt < -max_dt):
        counts[_TIME_JUMP] += 1
        initialised = False
        flags |= GAP
    if initialised:
        return STEP, dt, flags
    return (INIT if r.acc_ok != 0.0 else WAIT), dt, flags | GYRO_SKIPPED


@kernel
def decide_one(inp, initialised, max_dt, has_bias, counts):
    """admit() on the one sample of inp, from Python: (action, dt since the last accepted sample, flags)."""
    return admit(inp[0], initialised, 0.0, max_dt, has_bias, counts)


@kernel
def decide(inp, initialised, max_dt, has_bias, counts, action, dt, flags):
    """admit() over a batch, for filters stepped outside compiled code; returns whether they end initialised."""
    carry = 0.0
    for i in range(len(inp)):
        a, d, f = admit(inp[i], initialised, carry, max_dt, has_bias, counts)
        action[i], dt[i], flags[i] = a, d, f
        carry = d if a == REJECT else 0.0
        if a != REJECT:
            initialised = a >= INIT
    return initialised


@kernel
def is_unit(v):
    """Finite and of norm 1 within 1e-9: what the safety net lets through."""
    n = norm3(v[0], v[1], v[2])
    return math.isfinite(n) and abs(n - 1.0) < 1e-9


@kernel
def _finite(x):
    for k in range(len(x)):
        if not math.isfinite(x[k]):
            return False
    return True


# -- the compiled loop -------------------------------------------------------------------------------
@numba.njit(inline="always", error_model="numpy")
def loop(init, step, output, s, flat, fresh, p, inp, out, counts, has_bias):
    """update() for every sample of inp in order, outputs into out: the guard, the step, the safety net.

    s is the state (one record; flat the same memory as float64, fresh the state of a new filter,
    flat too), p the parameters (one record, SI). After a step that leaves up not a unit vector or
    any state not finite, the filter restarts from fresh at the last good up, as if the accelerometer
    read it (counted numeric, flagged INPUT_REJECTED): a broken state is never published.
    """
    if len(inp) == 0:
        return
    st, pr = s[0], p[0]
    gyro = np.zeros(3)  # what the step is given: the reading, or no rate for an untrusted gyro
    output(st, out[0])
    good = out[0].up.copy()  # the last published up
    carry = 0.0
    for i in range(len(inp)):
        r, o = inp[i], out[i]
        action, dt, flags = admit(r, st.initialised != 0.0, carry, pr.max_dt, has_bias, counts)
        carry = dt if action == REJECT else 0.0
        if action == STEP:
            has_gyro, has_acc = r.gyro_ok != 0.0, r.acc_ok != 0.0
            if has_gyro:
                gyro[:] = r.gyro
            else:
                gyro[:] = 0.0
            flags |= step(st, pr, gyro, r.acc, has_gyro, has_acc, dt)
            output(st, o)
            if not (is_unit(o.up) and _finite(flat)):
                counts[_NUMERIC] += 1
                flat[:] = fresh
                gyro[:] = 0.0
                init(st, pr, gyro, good)
                st.initialised = 1.0
                flags |= INPUT_REJECTED
                output(st, o)
        else:
            if action == INIT:
                if r.gyro_ok != 0.0:
                    gyro[:] = r.gyro
                else:
                    gyro[:] = 0.0
                init(st, pr, gyro, r.acc)
                st.initialised = 1.0
            elif action == WAIT:
                st.initialised = 0.0  # after a time jump: not initialised until a trusted reading
            output(st, o)
        good[:] = o.up
        o.flags = flags


# -- records in, records out -------------------------------------------------------------------------
@numba.njit(inline="always")
def take(r, gyro, acc, dt, flags):
    """SAMPLE record r from one sample's readings (rad/s, m/s²), dt (s) and flags: a saturated reading is not
    trusted."""
    for k in range(3):
        r.gyro[k], r.acc[k] = gyro[k], acc[k]
    r.dt = dt
    r.acc_ok = 1.0 if (flags & ACC_SATURATED) == 0 else 0.0
    r.gyro_ok = 1.0 if (flags & GYRO_SATURATED) == 0 else 0.0


@numba.njit(inline="always")
def give(o, c, up, q, bias, flags):
    """ATTITUDE record o from a filter's outputs (its flags) and the sample's record c: seq, times and the
    flags in PASSED_ON copied, the bias where HAS_BIAS is set, roll and pitch as frames.roll_pitch_from_up."""
    rx, ry, rz = up[0], up[1], up[2]
    o.seq, o.t_sensor_ns, o.t_host_ns = c.seq, c.t_sensor_ns, c.t_host_ns
    o.flags = flags | (c.flags & PASSED_ON)
    has = (flags & HAS_BIAS) != 0
    for k in range(4):
        o.q[k] = q[k]
    for k in range(3):
        o.rest[k] = up[k]
        o.bias[k] = bias[k] if has else 0.0
    o.axz, o.ayz = math.atan2(rx, rz), math.atan2(ry, rz)
    o.axr = math.acos(min(max(rx, -1.0), 1.0))
    o.ayr = math.acos(min(max(ry, -1.0), 1.0))
    o.azr = math.acos(min(max(rz, -1.0), 1.0))
    o.roll, o.pitch = math.atan2(ry, rz), math.atan2(-rx, math.hypot(ry, rz))


@kernel
def admit_payload(src, inp, t_last, before, initialised, max_dt, has_bias, counts):
    """decide_one() on a payload of one CALIBRATED sample, read into inp[0] (t_last: the time before it, ns): (action,
    dt, flags, its time). A sample with a start (RESTART, a calibration id other than before) is left to the caller:
    (NOT_FUSED, 0, 0, t_last). A library filter's live path: one call before the library steps."""
    c = as_records(src, CALIBRATED)[0]
    if c.flags & RESTART or c.calibration_id != before:
        return NOT_FUSED, 0.0, 0, t_last
    take(inp[0], c.gyro, c.acc, (c.t_sensor_ns - t_last) * 1e-9, c.flags)
    action, dt, flags = admit(inp[0], initialised, 0.0, max_dt, has_bias, counts)
    return action, dt, flags, c.t_sensor_ns


@kernel
def give_payload(out, src, row, flags):
    """give() for a payload of one sample: ATTITUDE out from a filter's outputs row (q, up, bias) and flags, and
    the CALIBRATED payload src (a library filter's live path: one call for the record)."""
    give(as_records(out, ATTITUDE)[0], as_records(src, CALIBRATED)[0], row[4:7], row[0:4], row[7:10], flags)


@numba.njit(inline="always", error_model="numpy")
def records(init, step, output, s, flat, fresh, p, src, inp, res, out, counts, has_bias, t_last, before):
    """loop() from CALIBRATED records src to ATTITUDE records out (arrays, or payloads: as_records()); (index of
    the last accepted sample or -1, its time). inp and res are scratch SAMPLE and OUTPUT records as long as src;
    t_last is the time (ns) before the first sample. The caller splits a batch where the filter restarts; given
    the calibration id of the samples before (before >= 0), a batch where it would (a RESTART flag, another id)
    is left untouched and (NOT_FUSED, t_last) returned."""
    src, out = as_records(src, CALIBRATED), as_records(out, ATTITUDE)
    if before >= 0:
        for i in range(len(src)):
            if src[i].flags & RESTART or src[i].calibration_id != before:
                return NOT_FUSED, t_last
    t = t_last
    for i in range(len(src)):
        c = src[i]
        take(inp[i], c.gyro, c.acc, (c.t_sensor_ns - t) * 1e-9, c.flags)
        t = c.t_sensor_ns
    loop(init, step, output, s, flat, fresh, p, inp, res, counts, has_bias)
    last, t = -1, t_last
    for i in range(len(src)):
        flags = np.uint32(res[i].flags)
        if not flags & INPUT_REJECTED:
            last, t = i, src[i].t_sensor_ns
        give(out[i], src[i], res[i].up, res[i].q, res[i].bias, flags)
    return last, t


def state_dtype(*fields) -> np.dtype:
    """A kernel state record: 'initialised' first, then the fields (name, shape; () a scalar), all float64."""
    return np.dtype([("initialised", "<f8")] + [(name, "<f8", shape) for name, shape in fields])


def pack(params, dtype: np.dtype | None = None, defaults: dict | None = None) -> np.ndarray:
    """A parameters record (one element) from a Params dataclass: every field under its SI name, in SI.

    dtype (default: one float64 field per parameter) may hold more fields than params has; they take
    their values from defaults. A field params has and dtype lacks is an error, not a silent loss.
    """
    values = params.si()
    if dtype is None:
        dtype = np.dtype([(name, "<f8") for name in values])
    values = {**(defaults or {}), **values}
    missing = [name for name in values if name not in dtype.names]
    unset = [name for name in dtype.names if name not in values]
    if missing or unset:
        raise ParamError(f"{type(params).__name__} does not fit the kernel's parameters: "
                         f"{', '.join(missing)} not in the record, {', '.join(unset)} not set")
    rec = np.zeros(1, dtype=dtype)
    for name in dtype.names:
        rec[name] = values[name]
    return rec


def as_dict(record) -> dict:
    """A state or parameters record as {field: float or list}, for printing and saving."""
    rec = np.asarray(record).reshape(-1)[0]
    return {name: rec[name].tolist() for name in rec.dtype.names}


class KernelFilter(Filter):
    """A filter whose state is a typed record moved by compiled code, through the driver's loop.

    Subclasses set STATE (state_dtype(...)), _loop and optionally _records (their cached wrappers of
    loop and records, see the module docstring) and has_bias, and may override fresh() (the state of a new
    filter; zeros by default) and pack() (the parameters record; by default one SI field per
    parameter). The outputs of a fresh state must be up (0, 0, 1) and the identity quaternion.
    """

    STATE: ClassVar[np.dtype] = state_dtype()
    _loop: ClassVar = None
    _records: ClassVar = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        names = cls.STATE.names
        if names[0] != "initialised" or any(cls.STATE[n].base != np.float64 for n in names):
            raise TypeError(f"{cls.__name__}.STATE must come from driver.state_dtype (initialised first, "
                            "all float64)")
        if cls._records is None:  # no records wrapper: the Runner fuses through run_samples() instead
            cls.fuse_records, cls.fuse_message = None, Filter.fuse_message

    def reset(self) -> None:
        super().reset()
        self._p = self.pack()
        fresh = np.zeros(1, dtype=self.STATE)
        self.fresh(fresh[0])
        self._fresh = fresh.view(np.float64)
        self._s = fresh.copy()
        self._flat = self._s.view(np.float64)
        self._in = np.zeros(1, dtype=SAMPLE)
        self._in_flat = self._in.view(np.float64)
        self._out = np.zeros(1, dtype=OUTPUT)
        self._out_flat = self._out.view(np.float64)
        self._kept = (UP, IDENTITY, ((0.0, 0.0, 0.0) if self.has_bias else None))  # up, quaternion, bias
        self._stale = False  # _kept is older than the last sample's outputs in _out
        self._live = None  # _records' compiled entry for a live message (fuse_records), for the records above
        # Load the compiled loop now (no samples: nothing changes), not when the first sample arrives.
        type(self)._loop(self._s, self._flat, self._fresh, self._p, self._in[:0], self._out[:0], self._counts)

    def fresh(self, s) -> None:
        """Set the fields of a new filter's state s (a zeroed record) that are not zero."""

    def pack(self) -> np.ndarray:
        """The parameters record the kernel reads."""
        return pack(self.params)

    @property
    def initialised(self) -> bool:
        return bool(self._s[0]["initialised"])

    @property
    def up(self):
        return self._outputs()[0]

    @property
    def quaternion(self):
        return self._outputs()[1]

    @property
    def bias(self):
        return self._outputs()[2]

    @property
    def state(self) -> np.ndarray:
        """A copy of the state record (named fields, SI); load_state() takes it back."""
        return self._s.copy()

    def load_state(self, state: np.ndarray) -> None:
        """Continue from a state record saved from a filter of the same algorithm and parameters."""
        state = np.asarray(state)
        if state.dtype != self.STATE or state.size != 1:
            raise ValueError(f"{self.name} takes one record of its own state dtype, not {state.dtype}")
        self._s[...] = state.reshape(1)
        # The outputs of the state as it is: one sample that is neither stepped nor counted (rejected
        # for its time when initialised, waiting for a trusted reading otherwise).
        probe = np.zeros(1, dtype=SAMPLE)
        probe["dt"] = np.nan
        out = np.empty(1, dtype=OUTPUT)
        type(self)._loop(self._s, self._flat, self._fresh, self._p, probe, out, self._counts.copy())
        self._keep(out[0])

    def update(self, gyro, acc, dt: float, acc_trusted: bool = True, gyro_trusted: bool = True) -> int:
        # run_samples on one sample without building arrays: the cost of one live sample.
        self._in_flat[:] = (gyro[0], gyro[1], gyro[2], acc[0], acc[1], acc[2], dt, acc_trusted, gyro_trusted)
        type(self)._loop(self._s, self._flat, self._fresh, self._p, self._in, self._out, self._counts)
        self._keep()
        return int(self._out_flat[10])

    def run_samples(self, inp) -> Batch:
        out = np.empty(len(inp), dtype=OUTPUT)
        type(self)._loop(self._s, self._flat, self._fresh, self._p, inp, out, self._counts)
        if len(out):
            self._keep(out[-1])
        return Batch(up=out["up"], q=out["q"], bias=out["bias"] if self.has_bias else None,
                     flags=out["flags"].astype(np.uint32))

    def fuse_records(self, src, out, t_last: int, before: int = -1) -> tuple[int, int]:
        """Fuse CALIBRATED records src into ATTITUDE records out (as long; either as records or as a checked
        payload), t_last the time before src[0] (ns); (index of the last accepted sample or -1, its time or
        t_last). Given the calibration id before src (before >= 0), records that hold a start are left to the
        caller: (NOT_FUSED, t_last)."""
        n = codec.count(src)
        # One sample, as live at 1 kHz: the filter's own scratch records, no allocation.
        inp, res = (self._in, self._out) if n == 1 else (np.empty(n, dtype=SAMPLE), np.empty(n, dtype=OUTPUT))
        args = (self._s, self._flat, self._fresh, self._p, src, inp, res, out, self._counts, t_last, before)
        if type(src) is bytes and type(out) is bytearray:  # a live message: the types entry() is for
            if self._live is None:
                self._live = entry(type(self)._records, *args)
            last, t = self._live(*args)
        else:
            last, t = type(self)._records(*args)
        if n and last != NOT_FUSED:
            self._keep(None if n == 1 else res[-1])
        return last, t

    fuse_message = fuse_records  # Filter.fuse_message(): records() leaves a message with a start untouched

    def _keep(self, o=None) -> None:
        """The outputs of the last sample (an OUTPUT record; default: update()'s, in _out) become the filter's up,
        quaternion and bias: read from _out when asked (a live message does not ask)."""
        if o is not None:
            self._out[0] = o
        self._stale = True

    def _outputs(self) -> tuple:
        """(up, quaternion, bias) of the last sample."""
        if self._stale:
            v = self._out_flat.tolist()  # one call: a record's fields one by one cost more than a batch's step
            self._kept = ((v[0], v[1], v[2]), (v[3], v[4], v[5], v[6]), (v[7], v[8], v[9]) if self.has_bias else None)
            self._stale = False
        return self._kept
