"""Reducing a stream to a display rate: min/max envelopes of the plotted fields, real samples for the poses.

A viewer draws a few dozen frames a second; sending it every sample of a 1 kHz IMU only makes it fall
behind. Samples are grouped into buckets of 1/rate seconds of sensor time. Each bucket becomes at
most two rows, its first and its last sample (so poses, flags and times stay real samples), with
every plotted field replaced by the bucket's extremes: the row at the start carries whichever of the
minimum and maximum came first, the row at the end the other. A plot of the result has the envelope
of the full-rate signal (a one-sample spike still shows), each extreme displaced by less than one
bucket in time.
"""

import numpy as np

# The fields drawn as curves, by kind; everything else (q, rest, up, seq, flags, ...) is taken as sampled.
PLOTTED = {
    "raw": ("counts",),
    "calibrated": ("acc", "gyro"),
    "attitude": ("roll", "pitch", "axz", "ayz"),
    "truth": (),
}


def drawable(kind: str, batch: np.ndarray) -> np.ndarray:
    """Rows a viewer can draw: a finite, non-zero quaternion (and truth's up vector finite); all rows of other kinds."""
    if kind not in ("attitude", "truth"):
        return np.ones(len(batch), bool)
    good = np.all(np.isfinite(batch["q"]), axis=1) & (np.linalg.norm(batch["q"], axis=1) > 0)
    if kind == "truth":
        good &= np.all(np.isfinite(batch["up"]), axis=1)
    return good


def buckets(t_sensor_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """The bucket number of each sensor time (ns) at rate_hz buckets per second."""
    return np.floor_divide(np.asarray(t_sensor_ns, np.int64), int(round(1e9 / rate_hz)))


def split_complete(batch: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows of the buckets that are complete, rows of the last bucket, which later samples may still join)."""
    if not len(batch) or not rate_hz:
        return batch, batch[:0]
    b = buckets(batch["t_sensor_ns"], rate_hz)
    # The last run of equal bucket numbers is the open one (a clock that jumps back starts a new run).
    changes = np.flatnonzero(b[1:] != b[:-1])
    start = int(changes[-1]) + 1 if len(changes) else 0
    return batch[:start], batch[start:]


def envelope(batch: np.ndarray, kind: str, rate_hz: float) -> np.ndarray:
    """At most two rows per 1/rate_hz bucket of sensor time (see the module's docstring); rate 0 keeps every row."""
    if not rate_hz or len(batch) < 2:
        return batch
    b = buckets(batch["t_sensor_ns"], rate_hz)
    starts = np.concatenate(([0], np.flatnonzero(b[1:] != b[:-1]) + 1))
    ends = np.concatenate((starts[1:], [len(batch)])) - 1
    rows = np.unique(np.concatenate((starts, ends)))  # a one-sample bucket gives one row
    out = batch[rows].copy()
    first = np.searchsorted(rows, starts)  # where each bucket's first and last rows sit in out
    last = np.searchsorted(rows, ends)
    flags = np.bitwise_or.reduceat(batch["flags"], starts)
    out["flags"][first] |= flags  # a flag seen anywhere in the bucket is kept
    out["flags"][last] |= flags
    for name in PLOTTED[kind]:
        values = batch[name].reshape(len(batch), -1)
        lo_val, hi_val, lo_first = _extremes(values, starts)
        a = np.where(lo_first, lo_val, hi_val)
        z = np.where(lo_first, hi_val, lo_val)
        col = out[name].reshape(len(out), -1)
        col[first] = a
        col[last] = z
        out[name] = col.reshape(out[name].shape)
    return out


def _extremes(values: np.ndarray, starts: np.ndarray):
    """Per bucket and column: the minimum, the maximum, and whether the minimum came first."""
    n, k = values.shape
    bucket = np.repeat(np.arange(len(starts)), np.diff(np.concatenate((starts, [n]))))
    lo = np.minimum.reduceat(values, starts, axis=0)
    hi = np.maximum.reduceat(values, starts, axis=0)
    idx = np.arange(n)[:, None]
    # The first index of each bucket's extreme: the smallest index whose value equals it.
    lo_at = np.full((len(starts), k), n)
    hi_at = np.full((len(starts), k), n)
    np.minimum.at(lo_at, bucket, np.where(values == lo[bucket], idx, n))
    np.minimum.at(hi_at, bucket, np.where(values == hi[bucket], idx, n))
    return lo, hi, lo_at <= hi_at
