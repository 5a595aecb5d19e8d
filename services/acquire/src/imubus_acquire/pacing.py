"""Pacing: an absolute schedule of ticks (s, monotonic clock), and a replay's clock over a recording's time."""

import math

import numpy as np

JITTER_S = 0.010  # lateness up to this is ordinary scheduling jitter, not falling behind


class Schedule:
    """Tick k is due at start + (k + 1)·period_s, whatever happened to earlier ticks."""

    def __init__(self, period_s: float, start: float, jitter_s: float = JITTER_S):
        if not math.isfinite(period_s) or period_s <= 0:
            raise ValueError(f"period must be a positive number of seconds, got {period_s!r}")
        self.period_s = period_s
        self.start = start
        self.ticks = 0
        self.behind_episodes = 0
        self.late_s = 0.0  # lateness of the last tick
        self.max_late_s = 0.0
        self._behind_after = max(period_s, jitter_s)  # late by more than a tick and than the jitter
        self._behind = False

    @property
    def due(self) -> float:
        """When the next tick is due."""
        return self.start + (self.ticks + 1) * self.period_s

    def tick(self, now: float) -> bool:
        """Record the next tick as done at `now`; True when this tick starts a behind-schedule episode."""
        self.late_s = late = now - self.due
        self.ticks += 1
        self.max_late_s = max(self.max_late_s, late)
        starts = late > self._behind_after and not self._behind
        self._behind = late > self._behind_after
        self.behind_episodes += starts
        return starts


class ReplayClock:
    """One lap of a replay on the replay's clocks: when each recorded sample is due, and its new t_host_ns.

    Recorded time t (ns: a recording's t_host_ns, a bag's header stamp) is due at
    start_s + (t - t0_ns) / speed on the monotonic clock and gets t_host_ns =
    start_wall_ns + (t - t0_ns) / speed, where t0_ns is the lap's first recorded sample. speed is
    math.inf for --speed max: everything is due at once and stamped when it is published.
    """

    def __init__(self, speed: float, t0_ns: int, start_s: float, start_wall_ns: int):
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed!r}")
        self.speed = speed
        self.t0_ns = int(t0_ns)
        self.start_s = start_s
        self.start_wall_ns = int(start_wall_ns)

    @property
    def paced(self) -> bool:
        """Whether samples wait for their time (every speed but max)."""
        return math.isfinite(self.speed)

    def due(self, t_ns: int) -> float:
        """Monotonic time (s) at which the sample recorded at t_ns is due."""
        return self.start_s + (int(t_ns) - self.t0_ns) / 1e9 / self.speed if self.paced else self.start_s

    def restamp(self, t_ns: np.ndarray, now_wall_ns: int) -> np.ndarray:
        """New t_host_ns (int64) of samples recorded at t_ns; for max, the publish time now_wall_ns."""
        t = np.asarray(t_ns, dtype=np.int64)
        if not self.paced:
            return np.full(len(t), now_wall_ns, dtype=np.int64)
        return self.start_wall_ns + np.rint((t - self.t0_ns) / self.speed).astype(np.int64)

    def next_lap(self, last_ns: int, samples: int) -> tuple[float, int]:
        """(start_s, start_wall_ns) of the lap after one whose last sample was recorded at last_ns.

        One mean sample interval after the last sample, so looping keeps the recorded rate; for max,
        the start does not matter (everything is due at once, stamped when published).
        """
        if not self.paced:
            return self.start_s, self.start_wall_ns
        span = (int(last_ns) - self.t0_ns) * samples / (samples - 1) if samples > 1 else 0
        return self.start_s + span / 1e9 / self.speed, self.start_wall_ns + round(span / self.speed)


class HostTimes:
    """Keeps one stream's new t_host_ns going forward: a batch starts at least 1 ns after the previous one ends.

    Consumers pass t_host_ns on unchanged, so the replay can tell how far each has got by the
    t_host_ns they publish: that needs times that never repeat from one batch to the next.
    """

    def __init__(self):
        self.last: int | None = None

    def stamp(self, t_host_ns: np.ndarray) -> np.ndarray:
        """The batch's times, moved forward where needed (never back), and non-decreasing within it."""
        t = np.asarray(t_host_ns, dtype=np.int64)
        if self.last is not None:
            t = np.maximum(t, self.last + 1)
        t = np.maximum.accumulate(t)
        if len(t):
            self.last = int(t[-1])
        return t
