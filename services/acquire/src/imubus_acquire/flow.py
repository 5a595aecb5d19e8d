"""Flow control of a replay: a window of published batches not yet through the slowest final consumer (pure).

The replay cannot be told "slow down" over Zenoh, but every stage copies t_host_ns unchanged, and
the replay gives each batch a t_host_ns later than the one before. So when a consumer publishes
a batch whose last sample has t_host_ns T, every batch of ours that ended at or before T is
through it. The replay publishes its next batch only while fewer than `window` batches are not
yet through every consumer it waits for. fuse drops the oldest batch of a full queue (its
--queue-batches, 256 by default): a window smaller than that queue is never lost there.

Consumers are keys (imu/<device>/attitude/<algorithm>, imu/<device>/calibrated). A key is waited
for once it publishes, or once its service announces it (expect()), which holds the replay
before the key's first output: a filter compiling its code must not lose the start. A key that
is behind and makes no progress for timeout_s is given up (expire()), and waited for again when
it publishes.
"""

import bisect
from dataclasses import dataclass


@dataclass
class Consumer:
    """How far one consumer has got: batches through it, counted from the replay's first."""

    done: int
    since: float  # monotonic s: when it last made progress, or last fell behind
    reported: bool  # it has published during this replay (else it was announced and is awaited)


class FlowGate:
    """Counts batches in flight to each consumer; open() while the slowest has fewer than window."""

    def __init__(self, window: int, timeout_s: float):
        if window < 1:
            raise ValueError(f"the flow-control window needs at least one batch, not {window}")
        if not timeout_s > 0:
            raise ValueError(f"the consumer timeout must be positive, got {timeout_s!r}")
        self.window = window
        self.timeout_s = timeout_s
        self.sent = 0  # batches published
        self.consumers: dict[str, Consumer] = {}
        self._ends: list[int] = []  # t_host_ns of the last sample of each batch still tracked, increasing
        self._first = 0  # number of the batch _ends[0] belongs to

    def send(self, t_end_ns: int, now: float) -> None:
        """A batch whose last sample has t_host_ns t_end_ns was published (t_end_ns above every earlier one)."""
        if self._ends and t_end_ns <= self._ends[-1]:
            raise ValueError(f"batch end {t_end_ns} does not come after the previous {self._ends[-1]}")
        for c in self.consumers.values():
            if c.done == self.sent:
                c.since = now  # it was caught up: its wait starts now, not when it last moved
        self._ends.append(int(t_end_ns))
        self.sent += 1
        self._prune()

    def done(self, key: str, t_end_ns: int, now: float) -> None:
        """Consumer `key` published results up to t_host_ns t_end_ns."""
        through = self._first + bisect.bisect_right(self._ends, int(t_end_ns))
        c = self.consumers.get(key)
        if c is None:
            self.consumers[key] = Consumer(through, now, True)
        elif through > c.done or not c.reported:
            c.done, c.since, c.reported = max(through, c.done), now, True

    def expect(self, key: str, now: float) -> None:
        """Wait for `key` from now on, before its first output (its service says it will publish)."""
        if key not in self.consumers:
            self.consumers[key] = Consumer(self.sent, now, False)

    def forget(self, key: str) -> None:
        """Stop waiting for `key` (its service is gone)."""
        self.consumers.pop(key, None)

    def in_flight(self) -> int:
        """Batches published and not yet through the slowest consumer (0 without consumers)."""
        return self.sent - min((c.done for c in self.consumers.values()), default=self.sent)

    def open(self) -> bool:
        """Whether the next batch may be published."""
        return self.in_flight() < self.window

    def laggards(self) -> list[str]:
        """The consumers the gate is waiting for (the slowest)."""
        if not self.consumers:
            return []
        slowest = min(c.done for c in self.consumers.values())
        return sorted(k for k, c in self.consumers.items() if c.done == slowest)

    def expire(self, now: float) -> list[str]:
        """Give up the consumers behind that made no progress for timeout_s; their keys."""
        gone = [k for k, c in self.consumers.items() if c.done < self.sent and now - c.since > self.timeout_s]
        for k in gone:
            del self.consumers[k]
        return gone

    def _prune(self) -> None:
        """Forget the ends of batches every consumer is through (keeping the last window, for late joiners)."""
        keep_from = min((c.done for c in self.consumers.values()), default=self.sent)
        drop = min(keep_from, self.sent - self.window) - self._first
        if drop > 4 * self.window:  # in steps, not per batch
            del self._ends[:drop]
            self._first += drop
