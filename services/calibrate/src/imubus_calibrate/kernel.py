"""The per-sample conversion of counts to SI units, compiled: at a sample per message a chain of numpy
calls on one row costs far more than its arithmetic (Conversion.calibrate_batch of one sample: 69 µs
with numpy, 16 µs with this loop)."""

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def convert_rows(counts, channels, vref, full_scale, zero, per_unit, invert, limit, stops, sensor_flag, to_si,
                 si_offset, flags, si):
    """Fill si (n, 6: acc m/s², gyro rad/s) from counts (n, slots) and OR the saturation flags into flags (n,).

    Each channel j reads invert * (count * vref / full_scale - zero) / per_unit (the seed's order of
    operations; vref and full_scale are 1 on a digital board); a reading beyond limit[j] or a count at an
    end stop (stops: lowest, highest) sets sensor_flag[j]; then si = readings @ to_si + si_offset.
    """
    m = channels.shape[0]
    reading = np.empty(m)
    for i in range(counts.shape[0]):
        f = flags[i]
        for j in range(m):
            c = counts[i, channels[j]]
            r = invert[j] * ((c * vref / full_scale - zero[j]) / per_unit[j])
            reading[j] = r
            if abs(r) > limit[j] or c <= stops[0] or c >= stops[1]:
                f |= sensor_flag[j]
        flags[i] = f
        for k in range(6):
            s = 0.0
            for j in range(m):
                s += reading[j] * to_si[j, k]
            si[i, k] = s + si_offset[k]  # adding the offset also turns a -0.0 (a negated zero) into 0.0
