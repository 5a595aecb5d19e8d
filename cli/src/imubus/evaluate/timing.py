"""The time offset between an IMU and its reference, from the gyro and the reference's own angular rate.

A filter cannot remove a delay between the IMU's clock and the reference's: during a rotation of
ω rad/s an offset of δ seconds costs about ω·δ of inclination error however good the filter is.
The gyro and the reference measure the same body rate, so the offset is where the two agree best:
the shift of the reference's rate (from consecutive truth quaternions) that maximises its
correlation with the gyro, found on the sample grid and refined between samples.
"""

from dataclasses import dataclass

import numpy as np
from imubus_contract import frames

from .loaders import Recording, interval_rates

MAX_OFFSET_S = 0.25  # the offsets searched: ± this
MIN_RATE = 0.2  # rad/s; rows where the reference turns slower than this say little about timing


@dataclass
class Offset:
    """How much later the IMU sees the motion than its reference."""

    seconds: float  # IMU(t) matches the reference at t - seconds (negative: the IMU is early)
    samples: float  # the same in sample periods
    correlation: float  # of the gyro with the reference's rate at that offset, 0..1

    def as_dict(self) -> dict:
        return {"seconds": self.seconds, "ms": 1e3 * self.seconds, "samples": self.samples,
                "correlation": self.correlation}


def _reference_rate(rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """(times, rates): the reference's body rate over each interval between finite truth samples, at its middle."""
    ok = rec.has_truth
    t, q = rec.t[ok], rec.q_true[ok]
    return (t[:-1] + t[1:]) / 2, interval_rates(t, q)


def _correlation(rec: Recording, t_ref, w_ref, shift_s: float) -> float:
    """corr(gyro(t), reference(t - shift)) over the rows where the reference turns."""
    ref = np.column_stack([np.interp(rec.t - shift_s, t_ref, w_ref[:, k], left=np.nan, right=np.nan)
                           for k in range(3)])
    use = np.all(np.isfinite(ref), axis=1) & (np.linalg.norm(ref, axis=1) > MIN_RATE)
    if np.count_nonzero(use) < 100:
        return np.nan
    g, r = rec.gyro[use], ref[use]
    return float(np.sum(g * r) / np.sqrt(np.sum(g * g) * np.sum(r * r)))


def estimate(rec: Recording, max_s: float = MAX_OFFSET_S) -> Offset | None:
    """The offset of rec's IMU against its truth, to a tenth of a sample; None without enough rotation."""
    if rec.samples < 200 or np.count_nonzero(rec.has_truth) < 200:
        return None
    t_ref, w_ref = _reference_rate(rec)
    period = float(np.median(np.diff(rec.t)))
    steps = np.arange(-round(max_s / period), round(max_s / period) + 1) * period
    coarse = np.array([_correlation(rec, t_ref, w_ref, s) for s in steps])
    if not np.any(np.isfinite(coarse)):
        return None
    best = steps[int(np.nanargmax(coarse))]
    fine = best + np.linspace(-1.0, 1.0, 41) * period
    values = np.array([_correlation(rec, t_ref, w_ref, s) for s in fine])
    k = int(np.nanargmax(values))
    if 0 < k < len(fine) - 1 and np.all(np.isfinite(values[k - 1:k + 2])):
        # The peak of the parabola through the best three.
        a, b, c = values[k - 1:k + 2]
        denom = a - 2 * b + c
        shift = fine[k] + (0.5 * (a - c) / denom if denom < 0 else 0.0) * (fine[1] - fine[0])
    else:
        shift = fine[k]
    return Offset(seconds=float(shift), samples=float(shift / period), correlation=float(values[k]))


def shifted_up(rec: Recording, seconds: float) -> np.ndarray:
    """(n, 3) the true up at t - seconds (what the IMU saw at t), interpolated; NaN where the truth is missing."""
    up = np.full((rec.samples, 3), np.nan)
    ok = rec.has_truth
    up[ok] = frames.up_from_quat(rec.q_true[ok])
    target = rec.t - seconds
    j = np.clip(np.searchsorted(rec.t, target, side="right") - 1, 0, rec.samples - 2)
    frac = ((target - rec.t[j]) / (rec.t[j + 1] - rec.t[j]))[:, None]
    out = (1 - frac) * up[j] + frac * up[j + 1]  # NaN if either neighbour is missing
    outside = (target < rec.t[0]) | (target > rec.t[-1])
    out[outside] = np.nan
    with np.errstate(invalid="ignore"):
        return out / np.linalg.norm(out, axis=1, keepdims=True)
