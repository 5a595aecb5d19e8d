"""The `csv` format: integer counts in comma-separated lines, with a configurable column map."""

from operator import itemgetter

from .base import Encoder, Frame
from .lines import INT32_MAX, INT32_MIN, U32, LineDecoder, int_fields

DEFAULT_COLUMNS = "ax,ay,az,gx,gy,gz,t_us"  # an MPU-6050 printing its int16s and micros()
CHANNELS = ("ax", "ay", "az", "gx", "gy", "gz")  # counts slots 0..5
COLUMN_NAMES = (*CHANNELS, "t_us", "seq", "skip")


def parse_columns(columns: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """A column map ("ax,ay,az,..." or a list of names) checked; raises ValueError with the reason."""
    names = tuple(c.strip() for c in (columns.split(",") if isinstance(columns, str) else columns))
    unknown = [c for c in names if c not in COLUMN_NAMES]
    if unknown:
        raise ValueError(f"unknown column name(s) {', '.join(map(repr, unknown))}: use {', '.join(COLUMN_NAMES)}")
    repeated = sorted({c for c in names if c != "skip" and names.count(c) > 1})
    if repeated:
        raise ValueError(f"column(s) {', '.join(repeated)} given more than once")
    if not any(c in CHANNELS for c in names):
        raise ValueError(f"the column map needs at least one of {', '.join(CHANNELS)}")
    return names


class CsvDecoder(LineDecoder):
    """Lines of integers mapped by `columns` onto counts slots 0..5 (missing: 0), t_us (u32) and seq."""

    name = "csv"

    def __init__(self, columns: str | list[str] | tuple[str, ...] = DEFAULT_COLUMNS, seq_modulo: int | None = None):
        super().__init__()
        self.columns = parse_columns(columns)
        if seq_modulo is not None and seq_modulo < 1:
            raise ValueError("seq_modulo must be a positive integer")
        self.seq_modulo = seq_modulo
        self._n = len(self.columns)
        used = [i for i, c in enumerate(self.columns) if c != "skip"]
        # Skipped columns are not even checked for being numbers.
        self._used = None if len(used) == self._n else _getter(used)
        pos = {c: k for k, c in enumerate(c for c in self.columns if c != "skip")}
        missing = len(pos)  # index of a 0 appended to the values for absent channels
        self._counts = _getter([pos.get(c, missing) for c in CHANNELS])
        self._t = pos.get("t_us")
        self._seq = pos.get("seq")
        self._seq_limit = seq_modulo if seq_modulo is not None else U32
        self.time_wrap_us = U32 if self._t is not None else None

    def parse(self, line: bytes) -> Frame | str:
        fields = line.split(b",")
        if len(fields) != self._n:
            return "field_count"
        if self._used is not None:
            fields = self._used(fields)
        values = int_fields(line, fields)
        if values is None:
            return "non_numeric"
        values.append(0)
        counts = self._counts(values)
        if min(counts) < INT32_MIN or max(counts) > INT32_MAX:
            return "out_of_range"
        t_us = seq = None
        if self._t is not None:
            t_us = values[self._t]
            if not 0 <= t_us < U32:
                return "out_of_range"
        if self._seq is not None:
            seq = values[self._seq]
            if not 0 <= seq < self._seq_limit:
                return "out_of_range"
        return Frame(counts, t_us, seq)


class CsvEncoder(Encoder):
    """Prints a Frame as one line in the column map's order (skip columns print 0)."""

    name = "csv"

    def __init__(self, columns: str | list[str] | tuple[str, ...] = DEFAULT_COLUMNS, newline: bytes = b"\r\n"):
        self.columns = parse_columns(columns)
        self.newline = newline

    def encode(self, frame: Frame) -> bytes:
        """One line; counts beyond the frame's length print as 0, a missing time or seq as 0."""
        values = []
        for c in self.columns:
            if c == "t_us":
                values.append(0 if frame.device_time_us is None else frame.device_time_us % U32)
            elif c == "seq":
                values.append(0 if frame.seq is None else frame.seq)
            elif c == "skip":
                values.append(0)
            else:
                slot = CHANNELS.index(c)
                values.append(int(frame.counts[slot]) if slot < len(frame.counts) else 0)
        return ",".join(map(str, values)).encode("ascii") + self.newline


def _getter(indices: list[int]):
    """itemgetter that always returns a tuple, even for one index."""
    if len(indices) == 1:
        (i,) = indices
        return lambda seq: (seq[i],)
    return itemgetter(*indices)
