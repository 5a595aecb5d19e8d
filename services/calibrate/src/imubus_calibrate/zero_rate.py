"""Gyro zero-rate (VzeroRate) measurement: wait for a window at rest (stillness.assess), then average each channel."""

from dataclasses import dataclass

import numpy as np

from .convert import Conversion
from .profiles import Profile
from .stillness import StillLimits, Window, WindowSplitter, assess

CHANNELS = ("XZ", "YZ")  # the seed's 2-axis gyro channels
TIMEOUT_S = 30.0  # give up after this much sensor time without a window at rest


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
    turn_deg: float  # how far the acc direction turned over the window, deg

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
    """Whether one window was at rest; if not, which tests failed and the motion they show."""

    still: bool
    stats: WindowStats
    reasons: tuple[str, ...] = ()  # one per failed test, e.g. 'gyro XZ std 12.3 deg/s > 1.0'
    reason: str = ""  # one line naming the motion, e.g. '...: the device is rotating' ('' when still)


def channel_labels(profile: Profile) -> tuple[str, ...]:
    """What each gyro channel measures: XZ, YZ (the seed's 2-axis gyro) or its signed body axis."""
    return CHANNELS if profile.gyro_kind == "seed_2axis" else tuple(profile.gyro_axes)


def as_conversion(source: Profile | Conversion) -> Conversion:
    """The conversion to measure with: a profile alone, or a profile with a calibration."""
    return source if isinstance(source, Conversion) else Conversion(source)


def rest_inputs(counts: np.ndarray, conversion: Conversion) -> tuple[np.ndarray, np.ndarray]:
    """What the rest test sees of counts (n, 6): acc (n, 3) g, and each gyro reading in deg/s with its zero left in.

    The zero is what is being measured, so the gyro is the raw reading over |sensitivity|: its
    std is the rate's, and its mean times |sensitivity| is the zero level.
    """
    return conversion.acc_g(counts), conversion.gyro_raw(counts) / _per_dps(conversion)


def _per_dps(conversion: Conversion) -> np.ndarray:
    return np.abs(np.array(conversion.profile.gyro_per_dps))


def verdict_of(window: Window, conversion: Conversion) -> Verdict:
    """The zero-rate verdict of a window of rest_inputs: the rest test and the mean raw level of each channel."""
    zero = window.gyro_dps.mean(axis=0) * _per_dps(conversion)
    stats = WindowStats(n=window.n, t_start_s=float(window.t[0]), t_end_s=float(window.t[-1]),
                        zero=tuple(float(v) for v in zero), gyro_std_dps=window.gyro_std_dps,
                        acc_norm_min_g=window.acc_norm_g[0], acc_norm_max_g=window.acc_norm_g[1],
                        turn_deg=window.turn_deg)
    return Verdict(still=window.still, stats=stats, reasons=window.reasons, reason=window.reason)


def measure(t_s: np.ndarray, counts: np.ndarray, source: Profile | Conversion, limits: StillLimits) -> Verdict:
    """The zero-rate verdict of one window of raw counts (n, 6) at sensor times t_s (n,)."""
    conversion = as_conversion(source)
    acc_g, gyro = rest_inputs(counts, conversion)
    return verdict_of(assess(t_s, acc_g, gyro, limits, channel_labels(conversion.profile)), conversion)


class ZeroRateMeter:
    """Feed raw counts with sensor time; measures each gyro channel's zero level from the first window at rest.

    state is 'measuring' until a window passes the rest test ('calibrated', result holds that
    window's verdict) or timeout_s of sensor time pass without one ('timed_out').
    Windows do not overlap: a moving window is discarded and the next one tried.
    """

    def __init__(self, source: Profile | Conversion, limits: StillLimits = StillLimits(),
                 timeout_s: float = TIMEOUT_S):
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be a positive number, got {timeout_s!r}")
        self.conversion = as_conversion(source)
        self.limits = limits
        self.timeout_s = timeout_s
        self.state = "measuring"
        self.result: Verdict | None = None
        self.last: Verdict | None = None  # the latest window assessed
        self._splitter = WindowSplitter(limits, names=channel_labels(self.conversion.profile))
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
        return (f"no still window of {self.limits.window_s:g} s in {self.timeout_s:g} s "
                f"of sensor time{last}")

    def feed(self, t_s: np.ndarray, counts: np.ndarray) -> list[Verdict]:
        """Add samples (sensor time s (n,), counts (n, 6)); returns the verdicts of windows closed."""
        if self.state != "measuring" or len(t_s) == 0:
            return []
        t = np.asarray(t_s, dtype=float)
        steps = np.diff(t, prepend=t[0] if self._t_last is None else self._t_last)
        elapsed = self._elapsed_s + np.cumsum(np.clip(steps, 0, None))
        self._elapsed_s, self._t_last = float(elapsed[-1]), float(t[-1])
        # Samples after the timeout are not looked at: the measurement has ended there.
        n = int(np.searchsorted(elapsed, self.timeout_s + 1e-9, side="right"))
        acc_g, gyro = rest_inputs(np.asarray(counts).reshape(-1, 6)[:n], self.conversion)
        verdicts = []
        for window in self._splitter.feed(t[:n], acc_g, gyro):
            verdict = verdict_of(window, self.conversion)
            verdicts.append(verdict)
            self.last = verdict
            if verdict.still:
                self.state, self.result = "calibrated", verdict
                break
        if self.state == "measuring" and self._elapsed_s >= self.timeout_s:
            self.state = "timed_out"
        return verdicts
