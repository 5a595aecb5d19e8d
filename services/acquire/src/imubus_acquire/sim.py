"""The simulator: consecutive batches of RAW records from the simulated board, with their TRUTH."""

import numpy as np

from imubus_contract import frames, messages

from .board import Board, BoardParams, readings
from .motion import Motion

DEFAULT_RATE_HZ = 200.0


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
        self.seq = 0  # the next sample's sequence number

    def next_batch(self, n: int, t_host_ns: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next n samples as (RAW, TRUTH) record arrays; t_host_ns is a scalar or one per sample."""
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
            batch["t_host_ns"] = t_host_ns
        raw["flags"] = flags
        raw["counts"] = counts
        truth["q"] = truth_motion.q
        truth["up"] = frames.up_from_quat(truth_motion.q)
        return raw, truth
