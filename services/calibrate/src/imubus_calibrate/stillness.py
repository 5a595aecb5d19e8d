"""Stillness of a sample stream: consecutive windows of sensor time, each still or not, with its mean.

A window is still when every accelerometer axis and every gyro channel varies little (standard
deviations, so unknown zero levels do not matter) and |mean acc| is near 1 g. Still windows in a
row whose mean directions agree form a still run: one position of the device.
"""

from dataclasses import dataclass

import numpy as np

_EPS = 1e-9  # relative slack so that a window of exactly window_s counts as full


@dataclass(frozen=True)
class StillLimits:
    """What counts as still (g, deg/s, s)."""

    window_s: float = 1.0  # length of one window of sensor time
    # Per-axis std below this, g: about 3 counts of the 10-bit Acc_Gyro board, well above its
    # noise and quantisation at rest, below the wobble of a device held by hand.
    acc_std_g: float = 0.02
    # Per-channel std below this, deg/s: about 1.2 counts of the Acc_Gyro board's gyro.
    gyro_std_dps: float = 2.0
    norm_tol_g: float = 0.3  # |mean acc| within 1 g ± this (wide: the scale is not calibrated yet)
    max_turn_deg: float = 0.5  # still windows belong to one run if their directions differ less than this

    def __post_init__(self):
        for name in ("window_s", "acc_std_g", "gyro_std_dps", "norm_tol_g", "max_turn_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")


@dataclass(frozen=True)
class Window:
    """One window of samples: sensor times (s), acceleration (g) and gyro rates (deg/s)."""

    t: np.ndarray  # (n,)
    acc_g: np.ndarray  # (n, 3)
    gyro_dps: np.ndarray  # (n, channels)
    still: bool
    reasons: tuple[str, ...] = ()  # why it is not still, e.g. 'gyro 0 std 12.3 deg/s > 2'

    @property
    def n(self) -> int:
        """Samples in the window."""
        return len(self.t)

    @property
    def duration_s(self) -> float:
        """Time the window covers, s: n sample periods."""
        return float(self.t[-1] - self.t[0]) * self.n / max(self.n - 1, 1)

    @property
    def mean_g(self) -> np.ndarray:
        """Mean acceleration (3,), g."""
        return self.acc_g.mean(axis=0)

    @property
    def direction(self) -> np.ndarray:
        """Unit direction of the mean acceleration (3,)."""
        m = self.mean_g
        return m / max(float(np.linalg.norm(m)), 1e-12)

    @property
    def reason(self) -> str:
        """The failed tests joined into one line ('' when still)."""
        return "; ".join(self.reasons)


def assess(t, acc_g, gyro_dps, limits: StillLimits, names=None) -> Window:
    """One window's verdict; names labels the gyro channels in reasons (default their index)."""
    acc_g, gyro_dps = np.asarray(acc_g, dtype=float), np.asarray(gyro_dps, dtype=float)
    names = names or [str(i) for i in range(gyro_dps.shape[1])]
    reasons = []
    acc_std = acc_g.std(axis=0)
    for axis, s in zip("xyz", acc_std):
        if not s < limits.acc_std_g:
            reasons.append(f"acc {axis} std {s:.3g} g > {limits.acc_std_g:g}")
    for name, s in zip(names, gyro_dps.std(axis=0)):
        if not s < limits.gyro_std_dps:
            reasons.append(f"gyro {name} std {s:.3g} deg/s > {limits.gyro_std_dps:g}")
    norm = float(np.linalg.norm(acc_g.mean(axis=0)))
    if not abs(norm - 1) <= limits.norm_tol_g:
        reasons.append(f"|acc| {norm:.3f} g outside 1 ± {limits.norm_tol_g:g} g")
    return Window(t=np.asarray(t, dtype=float), acc_g=acc_g, gyro_dps=gyro_dps, still=not reasons,
                  reasons=tuple(reasons))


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
        while (j := _window_end(t, self.limits.window_s)) is not None:
            out.append(assess(t[:j + 1], acc[:j + 1], gyro[:j + 1], self.limits, self.names))
            t, acc, gyro = t[j + 1:], acc[j + 1:], gyro[j + 1:]
        self._t, self._acc, self._gyro = t, acc, gyro
        return out


def _window_end(t: np.ndarray, window_s: float) -> int | None:
    """Index of the last sample of the first full window starting at t[0] (n samples span n periods)."""
    if len(t) < 2:
        return None
    j = np.arange(1, len(t))
    full = (t[1:] - t[0]) * (j + 1) / j >= window_s * (1 - _EPS)
    return int(np.argmax(full)) + 1 if full.any() else None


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
