"""Following one input stream's seq: samples missing before each sample, and where the stream restarted."""

import array
import functools
from dataclasses import dataclass

import numpy as np

from .messages import GAP, RESTART


@dataclass(frozen=True)
class Seen:
    """What one batch showed: masks (n,) of the samples after a hole and of restarts, and the counts."""

    after_hole: np.ndarray
    restart: np.ndarray
    missing: int  # samples missing before this batch's samples
    restarts: int  # restarts in this batch (a stream's very first sample is its start, not one)
    in_order: bool = False  # every sample follows the one before it by one: nothing to flag


@functools.lru_cache(maxsize=64)
def in_order(n: int) -> Seen:
    """What a batch of n samples that just goes on shows: one shared, read-only answer per size (the usual
    batch, thousands of times a second)."""
    nothing = np.zeros(n, bool)
    nothing.flags.writeable = False
    return Seen(nothing, nothing, 0, 0, True)


class SeqWatch:
    """Feed each batch of one stream; tells which samples follow a hole in seq and which begin a restart.

    A restart is a sample flagged RESTART, or a seq that does not move forward (a source restarted
    without saying so): not a loss. A seq that skips forward is a loss of that many samples, upstream
    or on the way.
    """

    def __init__(self):
        # (whether a sample was seen, the seq of the last one): a buffer a stage's compiled code can follow the
        # stream on itself (see follows()). An array.array, not numpy's: Python reads its items without making a
        # numpy scalar, which made follows() about 15 us dearer woken every 5 ms, as a 200 Hz stage is.
        self.state = array.array("Q", (0, 0))

    @property
    def last(self) -> int | None:
        """The seq of the last sample seen (None: none yet)."""
        state = self.state
        return state[1] if state[0] else None

    @last.setter
    def last(self, seq: int) -> None:
        self.state[0], self.state[1] = 1, seq

    def observe(self, seq: np.ndarray, flags: np.ndarray) -> Seen:
        """What one batch's seq (u8) and flags (u4) show."""
        n = len(seq)
        if not n:
            return in_order(0)
        if self._follows_on(seq, flags):  # the usual batch: checked in a few scalar steps
            self.last = int(seq[-1])
            return in_order(n)
        # As u8, as follows() compares Python ints: a seq not above the one before is a restart, also the largest
        # seq followed by 0 (in int64 that would be a step of one).
        seq = np.asarray(seq).astype(np.uint64)
        prev = np.empty_like(seq)
        prev[1:] = seq[:-1]
        prev[0] = 0 if self.last is None else self.last
        forward = seq > prev
        step = np.where(forward, seq - prev, 0)
        if self.last is None:  # a stream's first sample goes on from nothing
            forward[0], step[0] = True, 1
        restart = ((np.asarray(flags) & RESTART) != 0) | ~forward
        after_hole = ~restart & (step > 1)
        seen = Seen(after_hole, restart, sum(int(k) - 1 for k in step[after_hole]),
                    int(np.count_nonzero(restart[1:] if self.last is None else restart)))
        self.last = int(seq[-1])
        return seen

    def _follows_on(self, seq: np.ndarray, flags: np.ndarray) -> bool:
        """Whether seq goes on by one from the last sample seen, one by one, with no RESTART flag."""
        n = len(seq)
        if self.last is None or int(seq[-1]) - self.last != n:
            return False
        if n == 1:
            return not int(flags[0]) & RESTART
        return bool((np.diff(seq.astype(np.int64)) == 1).all()) and not np.bitwise_or.reduce(flags) & RESTART

    def follows(self, seq: int, flags: int) -> bool:
        """Whether one sample (its seq and flags) goes on by one from the last seen, without RESTART: then it
        is seen, with nothing to flag. A sample that does not is left for follow() (a sample a message: the
        usual case in a few steps). Compiled code does the same on self.state: a seq above the last one by
        one, compared as u8, so that the largest seq is not followed by 0."""
        state = self.state
        if flags & RESTART or not state[0] or seq != state[1] + 1:
            return False
        state[1] = seq
        return True

    def follow(self, batch: np.ndarray) -> Seen:
        """observe() a decoded batch and flag what it showed (GAP after a hole, RESTART where seq went
        back unannounced), so that this stage and the later ones act on it."""
        if len(batch) == 1 and self.follows(int(batch["seq"][0]), int(batch["flags"][0])):
            return _ONE_IN_ORDER
        seen = self.observe(batch["seq"], batch["flags"])
        if seen.in_order:
            return seen
        batch["flags"][seen.after_hole] |= GAP
        batch["flags"][seen.restart] |= RESTART
        return seen


_ONE_IN_ORDER = in_order(1)
