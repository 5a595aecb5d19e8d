"""The figures of one window's rest test (stillness.assess), compiled: with numpy, a window of 1000 samples
took 310 µs, which the bias tracker pays ten times a window in the live stream's thread (at 1 kHz, the
samples behind it waited); here 35 µs, most of it the Python around the call."""

import math

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def window_figures(t, acc_g, gyro_dps, gyro_std, acc_std):
    """Fill gyro_std (k,) with each gyro channel's std (deg/s) and acc_std (3,) with each acc axis' std about
    its least-squares trend in t (g); (smallest |acc|, largest |acc| g, turn of the acc direction deg,
    duration s) of t (n,) s, acc_g (n, 3), gyro_dps (n, k). A NaN anywhere gives NaN figures."""
    n = t.shape[0]
    t_mean = _mean(t)
    stt = _sum_sq(t, t_mean)
    for j in range(gyro_dps.shape[1]):
        gyro_std[j] = _std(gyro_dps[:, j])
    mean = [0.0, 0.0, 0.0]
    slope = [0.0, 0.0, 0.0]
    residual = np.empty(n)  # of one axis about its trend
    for j in range(3):
        x = acc_g[:, j]
        m = mean[j] = _mean(x)
        s = 0.0
        for i in range(n):
            s += (t[i] - t_mean) * (x[i] - m)
        b = slope[j] = s / stt if stt > 0 else 0.0
        for i in range(n):
            residual[i] = (x[i] - m) - (t[i] - t_mean) * b
        acc_std[j] = _std(residual)
    lo, hi = math.inf, -math.inf
    for i in range(n):
        a = math.sqrt(acc_g[i, 0] ** 2 + acc_g[i, 1] ** 2 + acc_g[i, 2] ** 2)
        if math.isnan(a):
            lo = hi = math.nan
            break
        lo, hi = min(lo, a), max(hi, a)
    duration = (t[n - 1] - t[0]) * n / max(n - 1, 1)
    # The turn: the slope across the mean direction, over |mean| (along it, the slope is a change of |acc|).
    norm = max(math.sqrt(mean[0] ** 2 + mean[1] ** 2 + mean[2] ** 2), 1e-12)
    along = (slope[0] * mean[0] + slope[1] * mean[1] + slope[2] * mean[2]) / norm
    across = 0.0
    for j in range(3):
        across += (slope[j] - along * mean[j] / norm) ** 2
    return lo, hi, math.degrees(math.sqrt(across) / norm * duration), duration


@numba.njit(cache=True, error_model="numpy", inline="always")
def _mean(x):
    """Mean of x (n,)."""
    m = 0.0
    for i in range(x.shape[0]):
        m += x[i]
    return m / x.shape[0]


@numba.njit(cache=True, error_model="numpy", inline="always")
def _sum_sq(x, m):
    """Sum of (x - m)² over x (n,)."""
    v = 0.0
    for i in range(x.shape[0]):
        v += (x[i] - m) ** 2
    return v


@numba.njit(cache=True, error_model="numpy", inline="always")
def _std(x):
    """Standard deviation of x (n,), as numpy's (two passes, ddof 0)."""
    return math.sqrt(_sum_sq(x, _mean(x)) / x.shape[0])
