"""The simulator: consecutive batches of RAW records from the simulated board, with their TRUTH."""

import numpy as np

from imubus_contract import frames, messages

from .board import Board, BoardParams, readings
from .motion import Motion

DEFAULT_RATE_HZ = 200.0
# Samples are computed this far ahead (s): one vectorised call costs about as much as one sample,
# so a 1 kHz stream published a sample at a time would otherwise spend most of its CPU here.
AHEAD_S = 0.1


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
        self._ahead = self._compute(0)

    def next_batch(self, n: int, t_host_ns: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next n samples as (RAW, TRUTH) record arrays; t_host_ns is a scalar or one per sample."""
        if len(self._ahead[0]) < n:
            more = self._compute(max(n - len(self._ahead[0]), round(self.rate_hz * AHEAD_S)))
            self._ahead = tuple(np.concatenate([old, new]) for old, new in zip(self._ahead, more))
        raw, truth = (messages.copy(part[:n]) for part in self._ahead)
        self._ahead = tuple(part[n:] for part in self._ahead)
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
