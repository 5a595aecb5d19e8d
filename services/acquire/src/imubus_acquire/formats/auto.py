"""The `auto` format: tries every decoder on the first bytes, keeps the one that explains them best."""

import time
from collections.abc import Callable

from .acc_gyro import AccGyroDecoder
from .base import Decoder, Frame
from .csv_counts import DEFAULT_COLUMNS, CsvDecoder
from .frame import FrameDecoder
from .mavlink import MavlinkDecoder

PROBE_BYTES = 512
PROBE_S = 1.0
MIN_FRAMES = 3  # a format needs this many valid frames in the probe to be chosen
MAX_PROBE_BYTES = 16 * 1024  # never hold more than this while undecided (a power of 2 times PROBE_BYTES)
NO_TIME_COLUMNS = "ax,ay,az,gx,gy,gz"  # six int16s without a time column


class AutoDecoder(Decoder):
    """Holds the first bytes until a format is recognised, then replays them into that decoder.

    It decides once the first `probe_bytes` (or, on a slow stream, `probe_s` seconds of input)
    hold at least MIN_FRAMES valid frames of some format; the winner explains the most bytes with
    valid frames (ties go to the earlier format in the order frame, mavlink, acc_gyro, csv, so
    acc_gyro wins over csv when five or six 0..1023 fields fit both). `chosen` and `reason` say
    what it picked and why. reset() keeps the choice: a reconnect is the same device.
    """

    name = "auto"

    def __init__(self, columns: str | None = None, seq_modulo: int | None = None, message: str | None = None,
                 probe_bytes: int = PROBE_BYTES, probe_s: float = PROBE_S,
                 clock: Callable[[], float] = time.monotonic):
        super().__init__()
        self.chosen: str | None = None
        self.reason = "undecided: no input yet"
        self.probe_bytes = probe_bytes
        self.probe_s = probe_s
        self._clock = clock
        self._candidates: list[tuple[str, Callable[[], Decoder]]] = [
            ("frame", FrameDecoder),
            ("mavlink", lambda: MavlinkDecoder(message=message)),
            ("acc_gyro", AccGyroDecoder),
        ]
        if columns is not None:
            CsvDecoder(columns, seq_modulo)  # a bad map is an error now, not a silent miss in the probe
            self._candidates.append(("csv", lambda: CsvDecoder(columns, seq_modulo)))
        else:
            # Without a column map, take the common ones: with micros() last, or six counts only.
            self._candidates.append(("csv", lambda: CsvDecoder(DEFAULT_COLUMNS, seq_modulo)))
            self._candidates.append(("csv", lambda: CsvDecoder(NO_TIME_COLUMNS, seq_modulo)))
        self._buf = bytearray()
        self._started: float | None = None
        self._next_probe = probe_bytes
        self._dropped = 0  # bytes given up on while undecided
        self._inner: Decoder | None = None

    @property
    def decoder(self) -> Decoder | None:
        """The chosen format's decoder (None while undecided)."""
        return self._inner

    @property
    def time_wrap_us(self) -> int | None:
        return None if self._inner is None else self._inner.time_wrap_us

    @property
    def seq_modulo(self) -> int | None:
        return None if self._inner is None else self._inner.seq_modulo

    def __getattr__(self, attr):
        # Format-specific attributes (mavlink's last_message, csv's columns) once chosen.
        inner = self.__dict__.get("_inner")
        if inner is None:
            raise AttributeError(attr)
        return getattr(inner, attr)

    def feed(self, data: bytes) -> list[Frame]:
        if self._inner is not None:
            out = self._inner.feed(data)
            self._sync()
            return out
        if not data:
            return []
        if self._started is None:
            self._started = self._clock()
        self._buf += data
        out: list[Frame] = []
        # Probe at 512, 1024, 2048 ... bytes, so a long undecided stretch costs little per byte.
        while self._inner is None and len(self._buf) >= self._next_probe:
            out = self._probe(self._next_probe)
            if self._inner is None:
                if self._next_probe >= MAX_PROBE_BYTES:
                    self._forget(MAX_PROBE_BYTES // 2)
                self._next_probe = min(2 * self._next_probe, MAX_PROBE_BYTES)
        if self._inner is None and self._clock() - self._started >= self.probe_s:
            # A slow device: decide on what a second brought (and look again a second later).
            self._started = self._clock()
            out = self._probe(len(self._buf))
        return out

    def reset(self) -> None:
        if self._inner is not None:
            self._inner.reset()
            self._sync()
            return
        # Undecided: what was held is given up (counted), the probe starts afresh.
        if self._buf:
            self._dropped += len(self._buf)
            self.errors["garbage_bytes"] += len(self._buf)
        self._buf.clear()
        self._started = None
        self._next_probe = self.probe_bytes

    def _forget(self, size: int) -> None:
        """Drop the oldest bytes while undecided: nothing recognisable is in them."""
        del self._buf[:size]
        self._dropped += size
        self.errors["garbage_bytes"] += size
        self.reason = f"undecided: no format fits the first {self._dropped + len(self._buf)} bytes"

    def _probe(self, size: int) -> list[Frame]:
        """Score every candidate on the first `size` bytes; on a winner, replay all bytes into it."""
        window = bytes(self._buf[:size])
        results = []
        for order, (name, factory) in enumerate(self._candidates):
            trial = factory()
            trial.feed(window)
            results.append((trial.frame_bytes if trial.frames else 0, -order, name, trial, factory))
        results.sort(key=lambda r: r[:2], reverse=True)
        best, runner_up = results[0], results[1]
        trial = best[3]
        if trial.frames < MIN_FRAMES:
            self.reason = (f"undecided: best so far {best[2]} with {trial.frames} frame(s) in "
                           f"{size} bytes (needs {MIN_FRAMES})")
            return []
        self.chosen = best[2]
        self.reason = (f"{best[2]}: {trial.frames} valid {_what(trial)} covering {best[0]} of the first {size} "
                       f"bytes{_errors(trial)}; next best {runner_up[2]}: {runner_up[3].frames} frame(s), "
                       f"{runner_up[0]} bytes")
        if runner_up[0] == best[0]:
            self.reason += f" (a tie: {best[2]} is preferred)"
        if self._dropped:
            self.reason += f"; {self._dropped} earlier bytes dropped unrecognised"
        self._inner = best[4]()
        out = self._inner.feed(bytes(self._buf))
        self._buf = bytearray()
        self._sync()
        return out

    def _sync(self) -> None:
        """Mirror the chosen decoder's counters (plus what was dropped before the choice)."""
        self.errors.clear()
        self.errors.update(self._inner.errors)
        if self._dropped:
            self.errors["garbage_bytes"] += self._dropped
        self.frames = self._inner.frames


def _what(trial: Decoder) -> str:
    """How a format's valid frames are described in `reason`."""
    if isinstance(trial, FrameDecoder):
        return "frames (sync and CRC)"
    if isinstance(trial, MavlinkDecoder):
        return f"IMU messages ({trial.last_message}) among {trial.packets} MAVLink packets"
    if isinstance(trial, AccGyroDecoder):
        return "lines of 5 or 6 integers with 0..1023 ADC counts"
    return f"lines of {len(trial.columns)} integers ({','.join(trial.columns)})"


def _errors(trial: Decoder) -> str:
    """The trial's error counts as text, or nothing."""
    errors = {k: v for k, v in trial.errors.items() if v}
    if not errors:
        return ", no errors"
    return ", errors " + ", ".join(f"{k} {v}" for k, v in sorted(errors.items()))
