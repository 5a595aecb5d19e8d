"""Gyro zero-rate (VzeroRate) measurement: wait for a still window, then average each gyro channel."""

from dataclasses import dataclass

import numpy as np

from .convert import Conversion
from .profiles import Profile

CHANNELS = ("XZ", "YZ")  # the seed's 2-axis gyro channels
_EPS = 1e-9  # relative slack so that a window of exactly window_s counts as full


@dataclass(frozen=True)
class Stillness:
    """What counts as still, and how long to wait for it (sensor time, s)."""

    window_s: float = 1.0  # length of one measurement window
    timeout_s: float = 30.0  # give up after this much sensor time without a still window
    # Each gyro channel's std must be below this, deg/s: about 1.2 counts of the 10-bit Acc_Gyro board,
    # above its quantisation and noise at rest, far below any deliberate motion.
    gyro_std_dps: float = 2.0
    acc_tol_g: float = 0.1  # every |acc| must be within 1 g ± this, g

    def __post_init__(self):
        for name in ("window_s", "gyro_std_dps", "acc_tol_g", "timeout_s"):
            value = getattr(self, name)
            if not value > 0 or (name != "timeout_s" and not np.isfinite(value)):  # timeout may be inf
                raise ValueError(f"{name} must be a positive number, got {value}")


@dataclass(frozen=True)
class WindowStats:
    """Statistics of one window of samples."""

    n: int  # samples
    t_start_s: float  # sensor time of the first sample, s
    t_end_s: float  # sensor time of the last sample, s
    zero: tuple[float, ...]  # mean raw reading of each gyro channel (V analog, counts digital)
    gyro_std_dps: tuple[float, ...]  # std of each gyro channel, deg/s
    acc_norm_min_g: float  # smallest |acc|, g
    acc_norm_max_g: float  # largest |acc|, g

    @property
    def zero_v(self) -> tuple[float, ...]:
        """The mean raw readings (an older name of zero)."""
        return self.zero

    @property
    def duration_s(self) -> float:
        """Time the window covers, s: n sample periods."""
        return (self.t_end_s - self.t_start_s) * self.n / max(self.n - 1, 1)


@dataclass(frozen=True)
class Verdict:
    """Whether one window was still; if not, which tests failed and by how much."""

    still: bool
    stats: WindowStats
    reasons: tuple[str, ...] = ()  # one line per failed test, e.g. 'gyro XZ std 12.3 deg/s > 1.0'

    @property
    def reason(self) -> str:
        """The failed tests joined into one line ('' when still)."""
        return "; ".join(self.reasons)


def channel_labels(profile: Profile) -> tuple[str, ...]:
    """What each gyro channel measures: XZ, YZ (the seed's 2-axis gyro) or its signed body axis."""
    return CHANNELS if profile.gyro_kind == "seed_2axis" else tuple(profile.gyro_axes)


def as_conversion(source: Profile | Conversion) -> Conversion:
    """The conversion to measure with: a profile alone, or a profile with a calibration."""
    return source if isinstance(source, Conversion) else Conversion(source)


def window_end(t_s: np.ndarray, window_s: float) -> int | None:
    """Index of the last sample of the first full window starting at t_s[0], or None if none yet.

    n samples cover n sample periods, so a window is full once (t[j] - t[0]) * (j+1)/j >= window_s.
    """
    t = np.asarray(t_s, dtype=float)
    if len(t) < 2:
        return None
    j = np.arange(1, len(t))
    full = (t[1:] - t[0]) * (j + 1) / j >= window_s * (1 - _EPS)
    return int(np.argmax(full)) + 1 if full.any() else None


def assess(t_s: np.ndarray, counts: np.ndarray, source: Profile | Conversion, still: Stillness) -> Verdict:
    """Apply the stillness tests to one window of raw counts (n, 6) at sensor times t_s (n,)."""
    conversion = as_conversion(source)
    gyro_raw = conversion.gyro_raw(counts)
    std_dps = gyro_raw.std(axis=0) / np.abs(np.array(conversion.profile.gyro_per_dps))
    norms = np.linalg.norm(conversion.acc_g(counts), axis=1)
    stats = WindowStats(
        n=len(t_s), t_start_s=float(t_s[0]), t_end_s=float(t_s[-1]),
        zero=tuple(float(v) for v in gyro_raw.mean(axis=0)),
        gyro_std_dps=tuple(float(s) for s in std_dps),
        acc_norm_min_g=float(norms.min()), acc_norm_max_g=float(norms.max()))
    reasons = [f"gyro {ch} std {s:.3g} deg/s > {still.gyro_std_dps:g}"
               for ch, s in zip(channel_labels(conversion.profile), std_dps) if not s < still.gyro_std_dps]
    worst = max((stats.acc_norm_min_g, stats.acc_norm_max_g), key=lambda g: abs(g - 1))
    if not abs(worst - 1) <= still.acc_tol_g:
        reasons.append(f"|acc| {worst:.3f} g outside 1 ± {still.acc_tol_g:g} g")
    return Verdict(still=not reasons, stats=stats, reasons=tuple(reasons))


class ZeroRateMeter:
    """Feed raw counts with sensor time; measures each gyro channel's zero level from the first still window.

    state is 'measuring' until a window passes the stillness tests ('calibrated', result holds
    that window's verdict) or timeout_s of sensor time pass without one ('timed_out').
    Windows do not overlap: a moving window is discarded and the next one tried.
    """

    def __init__(self, source: Profile | Conversion, still: Stillness = Stillness()):
        self.conversion = as_conversion(source)
        self.still = still
        self.state = "measuring"
        self.result: Verdict | None = None
        self.last: Verdict | None = None  # the latest window assessed
        self._t = np.empty(0)  # the window being filled
        self._counts = np.empty((0, 6), dtype=np.int64)
        self._t_last: float | None = None
        self._elapsed_s = 0.0  # sensor time seen so far, counting only forward steps

    @property
    def zero(self) -> tuple[float, ...] | None:
        """Measured zero level of each gyro channel (profile.gyro_slots order, raw units), once calibrated."""
        return self.result.stats.zero if self.result else None

    @property
    def zero_v(self) -> tuple[float, ...] | None:
        """The measured zero levels (an older name of zero)."""
        return self.zero

    @property
    def elapsed_s(self) -> float:
        """Sensor time spent measuring so far, s."""
        return self._elapsed_s

    def timeout_message(self) -> str:
        """Why the measurement gave up (meaningful once timed out)."""
        last = f" (last window: {self.last.reason})" if self.last else ""
        return (f"no still window of {self.still.window_s:g} s in {self.still.timeout_s:g} s "
                f"of sensor time{last}")

    def feed(self, t_s: np.ndarray, counts: np.ndarray) -> list[Verdict]:
        """Add samples (sensor time s (n,), counts (n, 6)); returns the verdicts of windows closed."""
        if self.state != "measuring" or len(t_s) == 0:
            return []
        t_new = np.asarray(t_s, dtype=float)
        steps = np.diff(t_new, prepend=t_new[0] if self._t_last is None else self._t_last)
        self._elapsed_s += float(np.clip(steps, 0, None).sum())
        self._t_last = float(t_new[-1])
        t = np.concatenate([self._t, t_new])
        c = np.concatenate([self._counts, np.asarray(counts, dtype=np.int64).reshape(-1, 6)])
        # A step back in sensor time (device reset) restarts the window there.
        back = np.flatnonzero(steps <= 0)
        if back.size:
            cut = len(self._t) + back[-1]
            t, c = t[cut:], c[cut:]
        deadline_t = t[-1] - (self._elapsed_s - self.still.timeout_s)  # sensor time of the timeout
        verdicts = []
        while (j := window_end(t, self.still.window_s)) is not None and t[j] <= deadline_t + 1e-9:
            verdict = assess(t[:j + 1], c[:j + 1], self.conversion, self.still)
            verdicts.append(verdict)
            self.last = verdict
            t, c = t[j + 1:], c[j + 1:]
            if verdict.still:
                self.state, self.result = "calibrated", verdict
                t, c = t[:0], c[:0]
                break
        if self.state == "measuring" and self._elapsed_s >= self.still.timeout_s:
            self.state = "timed_out"
        self._t, self._counts = t, c
        return verdicts
