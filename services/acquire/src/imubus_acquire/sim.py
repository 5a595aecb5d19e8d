"""The simulator: consecutive batches of RAW records from the simulated board, with their TRUTH."""

import numpy as np

from imubus_contract import frames, messages

from .board import Board, BoardParams, readings
from .motion import Motion

DEFAULT_RATE_HZ = 200.0
# Samples are computed this far ahead (s), up to AHEAD_MAX samples: one vectorised call costs about 1 ms
# and then 1.7 µs a sample, so a 1 kHz stream published a sample at a time would otherwise spend most of
# its CPU here (12 µs a sample 0.1 s ahead, 3.8 µs 0.5 s ahead). The cap bounds the pause a block
# makes in a fast stream (about 4 ms).
AHEAD_S = 0.5
AHEAD_MAX = 2000


class Simulator:
    """Samples a scripted motion (motion.SCRIPTS) through the board at rate_hz; one seed fixes motion and noise."""

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, seed: int = 0, params: BoardParams = BoardParams(),
                 noise: bool = True, motion: str = "default"):
        if not np.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"sample rate must be a positive number of Hz, got {rate_hz!r}")
        motion_seq, noise_seq = np.random.SeedSequence(seed).spawn(2)
        self.rate_hz = float(rate_hz)
        self.motion = Motion(int(motion_seq.generate_state(1)[0]), motion)
        self.board = Board(params, np.random.default_rng(noise_seq) if noise else None)
        self.seq = 0  # the sequence number of the first sample not computed yet
        self._block = max(1, min(round(self.rate_hz * AHEAD_S), AHEAD_MAX))
        self._ahead = self._compute(0)
        self._next = 0  # index in _ahead of the first sample not returned yet

    def next_batch(self, n: int, t_host_ns: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next n samples as (RAW, TRUTH) record arrays; t_host_ns is a scalar or one per sample.

        They are slices of the samples computed ahead, each returned once: writable, and the caller's.
        """
        if self._next + n > len(self._ahead[0]):
            rest = tuple(part[self._next:] for part in self._ahead)
            more = self._compute(max(n - len(rest[0]), self._block))
            self._ahead = tuple(np.concatenate([old, new]) for old, new in zip(rest, more))
            self._next = 0
        a, b = self._next, self._next + n
        self._next = b
        raw, truth = self._ahead[0][a:b], self._ahead[1][a:b]
        raw["t_host_ns"] = truth["t_host_ns"] = t_host_ns
        return raw, truth

    def _compute(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The next n samples not computed yet, without host times (the noise does not depend on n)."""
        seq = np.arange(self.seq, self.seq + n, dtype=np.uint64)
        self.seq += n
        t = seq / self.rate_hz
        truth_motion = self.motion.at(t)
        counts, flags = self.board.counts(*readings(truth_motion.q, truth_motion.omega, truth_motion.acc), t)

        raw = messages.empty(messages.Kind.RAW, n)
        truth = messages.empty(messages.Kind.TRUTH, n)
        for batch in (raw, truth):
            batch["seq"] = seq
            batch["t_sensor_ns"] = np.rint(seq * 1e9 / self.rate_hz)
        raw["flags"] = flags
        raw["counts"] = counts
        truth["q"] = truth_motion.q
        truth["up"] = frames.up_from_quat(truth_motion.q)
        return raw, truth
