"""Rest: the one test of whether the device is still, for the zero rate, the wizards and the bias.

A window of sensor time is at rest when
- no gyro channel varies: its std is below gyro_std_dps (a std, so an unknown zero level does
  not matter);
- the accelerometer's direction does not turn: the turn over the window, from the least-squares
  trend of each axis, is below max_turn_deg (a steady rotation keeps every std and |acc| flat:
  only the direction of gravity shows it);
- the accelerometer does not shake: each axis' std about that trend is below acc_std_g;
- every |acc| is within 1 g ± acc_norm_tol_g (no linear acceleration).
Each failed test gives a reason with its figure; the window's one-line reason also names the
motion they show: rotating if the gyro varies, else shaking if the accelerometer does, else
rotating if its direction turns, else accelerating (|acc| is off). Still windows in a row whose
mean directions agree form a still run: one position of the device.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .stillness_kernel import window_figures

_EPS = 1e-9  # relative slack so that a window of exactly window_s counts as full
_MOTION_OF = (("gyro", "rotating"), ("acc", "shaking"), ("turn", "rotating"), ("norm", "accelerating"))


@dataclass(frozen=True)
class StillLimits:
    """What counts as at rest over one window (s, deg/s, g, deg)."""

    window_s: float = 1.0  # length of one window of sensor time
    # Per-channel std below this, deg/s: about 1.2 counts of the 10-bit Acc_Gyro board's gyro,
    # above its quantisation and noise at rest, far below any deliberate motion.
    gyro_std_dps: float = 2.0
    # Per-axis std about the trend below this, g: about 3 counts of the Acc_Gyro board, well above
    # its noise and quantisation at rest, below the wobble of a device held by hand.
    acc_std_g: float = 0.02
    acc_norm_tol_g: float = 0.1  # every |acc| within 1 g ± this
    # The acc direction turns less than this over the window, deg: a rotation it lets through is
    # below max_turn_deg / window_s (0.5 deg/s by default), while the turn the Acc_Gyro board's
    # 1-count noise shows at rest over 1 s at 100 Hz is about 0.13 deg (rms). Still windows also
    # belong to one run only while their mean directions differ less than this.
    max_turn_deg: float = 0.5

    def __post_init__(self):
        for name in ("window_s", "gyro_std_dps", "acc_std_g", "acc_norm_tol_g", "max_turn_deg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class Window:
    """One window of samples (sensor times s, acceleration g, gyro rates deg/s) and its rest test."""

    t: np.ndarray  # (n,)
    acc_g: np.ndarray  # (n, 3)
    gyro_dps: np.ndarray  # (n, channels)
    gyro_std_dps: tuple[float, ...]  # std of each gyro channel, deg/s
    acc_std_g: tuple[float, float, float]  # std of each acc axis about its trend, g
    acc_norm_g: tuple[float, float]  # smallest and largest |acc|, g
    turn_deg: float  # how far the acc direction turned over the window, deg
    duration_s: float  # the time the window covers, s: n sample periods
    limits: StillLimits
    names: tuple[str, ...]  # of the gyro channels

    @cached_property
    def _failed(self) -> tuple[tuple[str, str, tuple], ...]:
        """(test, message format, its values) of each failed test: formatted only when a reason is read (the
        live bias tracker reads whether a window is still ten times a window, its reason once a report)."""
        lim, (norm_min, norm_max) = self.limits, self.acc_norm_g
        failed = [("gyro", "gyro {} std {:.3g} deg/s > {:g}", (name, s, lim.gyro_std_dps))
                  for name, s in zip(self.names, self.gyro_std_dps) if not s < lim.gyro_std_dps]
        if not self.turn_deg < lim.max_turn_deg:
            failed.append(("turn", "acc direction turned {:.1f} deg in {:.1f} s, limit {:g}",
                           (self.turn_deg, self.duration_s, lim.max_turn_deg)))
        failed += [("acc", "acc {} std {:.3g} g > {:g}", (axis, s, lim.acc_std_g))
                   for axis, s in zip("xyz", self.acc_std_g) if not s < lim.acc_std_g]
        worst = max((norm_min, norm_max), key=lambda g: abs(g - 1))
        if not abs(worst - 1) <= lim.acc_norm_tol_g:
            failed.append(("norm", "|acc| {:.3f} g outside 1 ± {:g} g", (worst, lim.acc_norm_tol_g)))
        return tuple(failed)

    @property
    def reasons(self) -> tuple[str, ...]:
        """The failed tests, e.g. 'gyro XZ std 12.3 deg/s > 2'."""
        return tuple(message.format(*values) for _, message, values in self._failed)

    @property
    def motion(self) -> str:
        """What the failed tests show: 'rotating', 'shaking' or 'accelerating' ('' when still). The first failed
        test in this order names it: a rotation the gyro shows spreads the accelerometer too, and a shaking
        accelerometer makes its own turn figure noisy."""
        tests = {test for test, _, _ in self._failed}
        return next((m for test, m in _MOTION_OF if test in tests), "")

    @property
    def still(self) -> bool:
        """Whether every test passed."""
        return not self._failed

    @property
    def reason(self) -> str:
        """Why the window is not at rest, one line naming the motion ('' when still)."""
        if self.still:
            return ""
        return f"{'; '.join(self.reasons)}: the device is {self.motion}"

    @property
    def n(self) -> int:
        """Samples in the window."""
        return len(self.t)

    @property
    def t_start_s(self) -> float:
        """Sensor time of the first sample, s."""
        return float(self.t[0])

    @property
    def mean_g(self) -> np.ndarray:
        """Mean acceleration (3,), g."""
        return self.acc_g.mean(axis=0)

    @property
    def direction(self) -> np.ndarray:
        """Unit direction of the mean acceleration (3,)."""
        m = self.mean_g
        return m / max(float(np.linalg.norm(m)), 1e-12)


def assess(t, acc_g, gyro_dps, limits: StillLimits, names=None) -> Window:
    """One window's rest test (t s (n,), acc g (n, 3), gyro deg/s (n, k)); names label the gyro channels."""
    # float64, not copied: the bias tracker passes columns of its window's rows (copies were 28 us of 110).
    t, acc_g, gyro_dps = (np.asarray(x, dtype=float) for x in (t, acc_g, gyro_dps))
    if not len(t) or acc_g.shape != (len(t), 3) or gyro_dps.ndim != 2 or len(gyro_dps) != len(t):
        raise ValueError(f"a rest test needs n > 0 times, (n, 3) acc and (n, k) gyro readings, got {t.shape}, "
                         f"{acc_g.shape} and {gyro_dps.shape}")
    names = tuple(names or (str(i) for i in range(gyro_dps.shape[1])))
    gyro_std, acc_std = np.empty(gyro_dps.shape[1]), np.empty(3)
    norm_min, norm_max, turn, duration = window_figures(t, acc_g, gyro_dps, gyro_std, acc_std)
    return Window(t=t, acc_g=acc_g, gyro_dps=gyro_dps, gyro_std_dps=tuple(gyro_std.tolist()),
                  acc_std_g=tuple(acc_std.tolist()), acc_norm_g=(norm_min, norm_max), turn_deg=turn,
                  duration_s=duration, limits=limits, names=names)


def covers(t_first, t_last, n, window_s: float):
    """Whether n >= 2 samples from t_first to t_last (s) fill window_s: n samples span n periods."""
    return (t_last - t_first) * n / (n - 1) >= window_s * (1 - _EPS)


def window_end(t_s, window_s: float) -> int | None:
    """Index of the last sample of the first full window starting at t_s[0], or None if none yet."""
    t = np.asarray(t_s, dtype=float)
    if len(t) < 2:
        return None
    j = np.arange(1, len(t))
    full = covers(t[0], t[1:], j + 1, window_s)
    return int(np.argmax(full)) + 1 if full.any() else None


class WindowSplitter:
    """Cuts a stream into consecutive, non-overlapping windows of limits.window_s of sensor time."""

    def __init__(self, limits: StillLimits = StillLimits(), names=None):
        self.limits = limits
        self.names = names
        self.reset()

    def reset(self) -> None:
        """Forget the samples of the window being filled."""
        self._t = np.empty(0)
        self._acc = np.empty((0, 3))
        self._gyro = None

    def feed(self, t_s, acc_g, gyro_dps) -> list[Window]:
        """Add samples (t s (n,), acc g (n, 3), gyro deg/s (n, k)); returns the windows closed."""
        t_new = np.asarray(t_s, dtype=float).reshape(-1)
        if len(t_new) == 0:
            return []
        gyro_new = np.asarray(gyro_dps, dtype=float).reshape(len(t_new), -1)
        if self._gyro is None or self._gyro.shape[1] != gyro_new.shape[1]:
            self._gyro = np.empty((0, gyro_new.shape[1]))
        t = np.concatenate([self._t, t_new])
        acc = np.concatenate([self._acc, np.asarray(acc_g, dtype=float).reshape(-1, 3)])
        gyro = np.concatenate([self._gyro, gyro_new])
        # Sensor time going back (a device restart) begins a new window there.
        back = np.flatnonzero(np.diff(t) <= 0)
        if back.size:
            cut = back[-1] + 1
            t, acc, gyro = t[cut:], acc[cut:], gyro[cut:]
        out = []
        while (j := window_end(t, self.limits.window_s)) is not None:
            out.append(assess(t[:j + 1], acc[:j + 1], gyro[:j + 1], self.limits, self.names))
            t, acc, gyro = t[j + 1:], acc[j + 1:], gyro[j + 1:]
        self._t, self._acc, self._gyro = t, acc, gyro
        return out


@dataclass(frozen=True)
class StillRun:
    """Consecutive still windows with one direction: a position of the device."""

    windows: tuple[Window, ...]

    @property
    def n(self) -> int:
        """Samples in the run."""
        return sum(w.n for w in self.windows)

    @property
    def duration_s(self) -> float:
        """Time the run covers, s."""
        return sum(w.duration_s for w in self.windows)

    @property
    def mean_g(self) -> np.ndarray:
        """Mean acceleration over every sample of the run (3,), g."""
        return np.concatenate([w.acc_g for w in self.windows]).mean(axis=0)

    @property
    def std_g(self) -> np.ndarray:
        """Per-axis standard deviation over the run (3,), g."""
        return np.concatenate([w.acc_g for w in self.windows]).std(axis=0)

    @property
    def direction(self) -> np.ndarray:
        """Unit direction of the mean acceleration (3,)."""
        m = self.mean_g
        return m / max(float(np.linalg.norm(m)), 1e-12)

    @property
    def t_start_s(self) -> float:
        """Sensor time of the first sample, s."""
        return float(self.windows[0].t[0])

    @property
    def t_end_s(self) -> float:
        """Sensor time of the last sample, s."""
        return float(self.windows[-1].t[-1])


def turn_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two directions, degrees."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))


def still_runs(windows: list[Window], limits: StillLimits = StillLimits()) -> list[StillRun]:
    """Group still windows into runs: a moving window or a turn of more than max_turn_deg ends a run."""
    runs, current = [], []
    for w in windows:
        if not w.still:
            if current:
                runs.append(StillRun(tuple(current)))
            current = []
            continue
        if current and turn_deg(current[0].direction, w.direction) > limits.max_turn_deg:
            runs.append(StillRun(tuple(current)))
            current = []
        current.append(w)
    if current:
        runs.append(StillRun(tuple(current)))
    return runs


def segment(t_s, acc_g, gyro_dps, limits: StillLimits = StillLimits()) -> list[StillRun]:
    """The still runs of a whole recording (t s (n,), acc g (n, 3), gyro deg/s (n, k))."""
    return still_runs(WindowSplitter(limits).feed(t_s, acc_g, gyro_dps), limits)
