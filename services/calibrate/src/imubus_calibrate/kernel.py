"""The per-sample conversion of counts to SI units, compiled: at a sample per message a chain of numpy
calls on one row costs far more than its arithmetic (Conversion.calibrate_batch of one sample: 69 µs
with numpy, 16 µs with a loop over the counts, 11 µs with the records filled and checked here too and
the constant arguments made once, as one record: each argument of a compiled call is checked on every
call)."""

import numba
import numpy as np
from imubus_contract.codec import HEADER_SIZE
from imubus_contract.messages import CALIBRATED, RAW, RESTART

from .bias_kernel import track

NOT_TRACKED = -1  # calibrate_payload(): non-finite samples, the bias left for the caller to track

MAX_CHANNELS = 6  # a RAW record's counts

# The conversion's constants, one record (see calibrate_rows); channel j < m of each field.
PARAMS = np.dtype([
    ("m", "<i8"), ("channels", "<i8", MAX_CHANNELS), ("vref", "<f8"), ("full_scale", "<f8"),
    ("zero", "<f8", MAX_CHANNELS), ("per_unit", "<f8", MAX_CHANNELS), ("invert", "<f8", MAX_CHANNELS),
    ("limit", "<f8", MAX_CHANNELS), ("sensor_flag", "<i8", MAX_CHANNELS), ("stops", "<f8", 2),
    ("to_si", "<f8", (MAX_CHANNELS, 6)), ("si_offset", "<f8", 6), ("calibration_id", "<u4"),
])


@numba.njit(cache=True, error_model="numpy")
def calibrate_rows(params, add_flags, bias, raw, out):
    """Fill the CALIBRATED records out (n) from the RAW records raw (n); the number of non-finite samples.

    With c = params[0] (PARAMS), channel j < c.m reads invert * (count * vref / full_scale - zero) /
    per_unit (the seed's order of operations; vref and full_scale are 1 on a digital board) of count
    counts[channels[j]]; a reading beyond limit[j] or a count at an end stop (stops: lowest, highest)
    sets sensor_flag[j]; then acc, gyro = readings @ to_si + si_offset, less bias (3,) rad/s from the
    gyro. seq and times are copied; flags are raw's | add_flags | saturation.
    """
    c = params[0]
    m = c.m
    reading = np.empty(MAX_CHANNELS)
    si = np.empty(6)
    non_finite = 0
    for i in range(raw.shape[0]):
        r, o = raw[i], out[i]
        f = np.int64(r.flags) | add_flags
        for j in range(m):
            count = r.counts[c.channels[j]]
            x = c.invert[j] * ((count * c.vref / c.full_scale - c.zero[j]) / c.per_unit[j])
            reading[j] = x
            if abs(x) > c.limit[j] or count <= c.stops[0] or count >= c.stops[1]:
                f |= c.sensor_flag[j]
        for k in range(6):
            s = 0.0
            for j in range(m):
                s += reading[j] * c.to_si[j, k]
            si[k] = s + c.si_offset[k]  # adding the offset also turns a -0.0 (a negated zero) into 0.0
        finite = True
        for k in range(3):
            o.acc[k] = si[k]
            o.gyro[k] = si[3 + k] - bias[k]
            finite = finite and np.isfinite(o.acc[k]) and np.isfinite(o.gyro[k])
        o.seq, o.t_sensor_ns, o.t_host_ns = r.seq, r.t_sensor_ns, r.t_host_ns
        o.flags = f
        o.calibration_id = c.calibration_id
        non_finite += not finite
    return non_finite


@numba.njit(cache=True, error_model="numpy")
def calibrate_payload(params, add_flags, raw_payload, payload, state, track_params, win, pend, seq):
    """calibrate_rows() without a bias of a checked RAW payload's records (bytes) into a CALIBRATED payload (a
    bytearray) of as many, then bias_kernel.track() over them, their gyro corrected in place: a live message's
    work in one call. (non-finite samples, then track()'s (i, why), whether the one sample followed the stream
    (SeqWatch.follows() on its state seq), the tracker's state); with non-finite samples nothing is tracked (why
    NOT_TRACKED): the caller drops them first. The records are viewed here, as an array made in Python for each
    message costs more than the conversion (a structured view made and freed per message: 25 to 30 us a sample
    in a live stage), and so is the seq, for less than the two calls that would read and test it."""
    raw = np.frombuffer(raw_payload, np.uint8)[HEADER_SIZE:].view(RAW)
    out = np.frombuffer(payload, np.uint8)[HEADER_SIZE:].view(CALIBRATED)
    non_finite = calibrate_rows(params, add_flags, np.zeros(3), raw, out)
    followed = False
    if out.shape[0] == 1:
        r = out[0]
        followed = seq[0] != 0 and r.seq > seq[1] and r.seq - seq[1] == 1 and not r.flags & RESTART
        if followed:
            seq[1] = r.seq
    if non_finite:
        return non_finite, 0, NOT_TRACKED, followed, state[0].state
    gyro = out["gyro"]
    i, why = track(state, track_params, win, pend, out["t_sensor_ns"], 1e9, gyro, out["acc"], gyro, 0)
    return 0, i, why, followed, state[0].state
