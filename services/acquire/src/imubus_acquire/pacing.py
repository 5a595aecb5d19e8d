"""An absolute schedule of ticks (s, monotonic clock): no drift, catch-up after delays, counted."""

import math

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
