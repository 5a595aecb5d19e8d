"""The per-sample conversion of counts to SI units, compiled: at a sample per message a chain of numpy
calls on one row costs far more than its arithmetic (Conversion.calibrate_batch of one sample: 69 µs
with numpy, 16 µs with a loop over the counts, 11 µs with the records filled and checked here too and
the constant arguments made once)."""

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def calibrate_rows(raw, channels, vref, full_scale, zero, per_unit, invert, limit, stops, sensor_flag, to_si,
                   si_offset, add_flags, bias, calibration_id, out):
    """Fill the CALIBRATED records out (n) from the RAW records raw (n); the number of non-finite samples.

    Each channel j reads invert * (count * vref / full_scale - zero) / per_unit (the seed's order of
    operations; vref and full_scale are 1 on a digital board); a reading beyond limit[j] or a count at an
    end stop (stops: lowest, highest) sets sensor_flag[j]; then acc, gyro = readings @ to_si + si_offset,
    less bias (3,) rad/s from the gyro. seq and times are copied; flags are raw's | add_flags | saturation.
    """
    m = channels.shape[0]
    reading = np.empty(m)
    si = np.empty(6)
    non_finite = 0
    for i in range(raw.shape[0]):
        r, o = raw[i], out[i]
        f = r.flags | add_flags
        for j in range(m):
            c = r.counts[channels[j]]
            x = invert[j] * ((c * vref / full_scale - zero[j]) / per_unit[j])
            reading[j] = x
            if abs(x) > limit[j] or c <= stops[0] or c >= stops[1]:
                f |= sensor_flag[j]
        for k in range(6):
            s = 0.0
            for j in range(m):
                s += reading[j] * to_si[j, k]
            si[k] = s + si_offset[k]  # adding the offset also turns a -0.0 (a negated zero) into 0.0
        finite = True
        for k in range(3):
            o.acc[k] = si[k]
            o.gyro[k] = si[3 + k] - bias[k]
            finite = finite and np.isfinite(o.acc[k]) and np.isfinite(o.gyro[k])
        o.seq, o.t_sensor_ns, o.t_host_ns = r.seq, r.t_sensor_ns, r.t_host_ns
        o.flags = f
        o.calibration_id = calibration_id
        non_finite += not finite
    return non_finite
