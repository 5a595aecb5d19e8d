"""The simulator: consecutive batches of RAW records from the simulated board, with their TRUTH."""

import queue
import threading

import numpy as np

from imubus_contract import codec, frames, messages

from .board import Board, BoardParams, readings
from .motion import Motion

DEFAULT_RATE_HZ = 200.0
# Samples are computed in blocks of this much time (s), up to BLOCK_MAX samples: one vectorised call costs
# about 0.5 ms and then 1 µs a sample, so a 1 kHz stream published a sample at a time would otherwise spend
# most of its CPU here (12 µs a sample in blocks of 0.1 s, 3.8 µs in blocks of 0.5 s). The cap bounds the
# pause a block makes in a fast stream (about 4 ms).
BLOCK_S = 0.5
BLOCK_MAX = 2000
# Computed in a thread of their own (compute_ahead), blocks are longer: one still delays the samples
# published while it is computed (the GIL, the CPU), and long blocks leave fewer of them (at 1 kHz, 4 to
# 8 in every 4000 instead of 2 to 3 in every 500).
AHEAD_S = 4.0
AHEAD_MAX = 32_000
_RAW_SIZE, _TRUTH_SIZE = messages.RAW.itemsize, messages.TRUTH.itemsize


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
        self._block = max(1, min(round(self.rate_hz * BLOCK_S), BLOCK_MAX))
        self._ahead = self._compute(0)
        self._ahead_bytes: tuple | None = None  # the records of _ahead as bytes, once next_payloads() wants them
        self._next = 0  # index in _ahead of the first sample not returned yet
        self._blocks: queue.Queue | None = None  # blocks computed by compute_ahead(), in order
        self._taken = False  # next_batch() took a block computed ahead since the last idle()

    def next_batch(self, n: int, t_host_ns: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next n samples as (RAW, TRUTH) record arrays; t_host_ns is a scalar or one per sample.

        They are slices of the samples computed ahead, each returned once: writable, and the caller's.
        """
        a, b = self._take(n)
        raw, truth = self._ahead[0][a:b], self._ahead[1][a:b]
        raw["t_host_ns"] = truth["t_host_ns"] = t_host_ns
        return raw, truth

    def next_payloads(self, n: int, t_host_ns: int) -> tuple[bytearray, bytearray]:
        """next_batch() as a RAW and a TRUTH payload, their host time t_host_ns: cut from the samples computed
        ahead as bytes, as slicing, stamping and encoding record arrays costs more than a sample at 1 kHz."""
        a, b = self._take(n)
        if self._ahead_bytes is None:
            self._ahead_bytes = tuple(memoryview(part.tobytes()) for part in self._ahead)
        raw, truth = self._ahead_bytes
        return (codec.stamped(messages.Kind.RAW, raw[a * _RAW_SIZE:b * _RAW_SIZE], t_host_ns),
                codec.stamped(messages.Kind.TRUTH, truth[a * _TRUTH_SIZE:b * _TRUTH_SIZE], t_host_ns))

    def _take(self, n: int) -> tuple[int, int]:
        """Where in _ahead the next n samples are, computing (or waiting for) more first if needed."""
        if self._next + n > len(self._ahead[0]):
            parts = [tuple(part[self._next:] for part in self._ahead)]
            while sum(len(p[0]) for p in parts) < n or len(parts) == 1:
                parts.append(self._compute(self._block) if self._blocks is None else self._next_block())
            if not len(parts[0][0]):
                parts.pop(0)  # the usual case, a batch that divides the block: no copy
            self._ahead = parts[0] if len(parts) == 1 else tuple(np.concatenate(f) for f in zip(*parts))
            self._ahead_bytes = None
            self._next = 0
        self._next += n
        return self._next - n, self._next

    def compute_ahead(self, stop: threading.Event) -> threading.Thread:
        """Compute the blocks next_batch() takes in a thread of its own, one block ahead, until stop is set:
        a stream published a sample at a time then does not pause for a block. The next block is computed
        once the caller says it is idle() after taking one (with a short GIL switch interval,
        service.SWITCH_INTERVAL_S, its next sample waits little for it). Call it before the first
        next_batch(); returns the thread."""
        self._block = max(1, min(round(self.rate_hz * AHEAD_S), AHEAD_MAX))
        self._blocks, self._wanted = queue.Queue(), threading.Event()
        self._wanted.set()  # the first block
        thread = threading.Thread(target=self._produce, args=(stop,), name="sim-ahead", daemon=True)
        thread.start()
        return thread

    def idle(self) -> None:
        """The caller has sent what next_batch() returned: if that took a computed block, compute the next now."""
        if self._taken:
            self._taken = False
            self._wanted.set()

    def _produce(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self._wanted.wait(0.1):
                continue
            self._wanted.clear()
            try:
                self._blocks.put(self._compute(self._block))
            except Exception as e:  # next_batch() raises it
                self._blocks.put(e)

    def _next_block(self) -> tuple[np.ndarray, np.ndarray]:
        """The block computed ahead (waiting for it if it is not ready: then it is asked for at once)."""
        if self._blocks.empty():
            self._wanted.set()
        block = self._blocks.get()
        self._taken = True
        if isinstance(block, Exception):
            raise RuntimeError(f"the simulator's samples could not be computed: {block}") from block
        return block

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
