"""CSV files of samples: the offline tools' input and output, with clear errors."""

import csv
from pathlib import Path

import numpy as np


class CsvError(ValueError):
    """A CSV file that cannot be read as the expected table."""


def read_columns(path: str | Path, required: list[str], optional: list[str] = ()) -> dict[str, np.ndarray]:
    """Read the named float columns of a CSV file with a header row; CsvError says what is wrong."""
    path = Path(path)
    try:
        f = path.open(newline="")
    except OSError as e:
        raise CsvError(f"{path}: cannot open: {e.strerror}") from None
    with f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in required if c not in header]
        if missing:
            raise CsvError(f"{path}: missing column(s) {', '.join(missing)}; the header has {', '.join(header) or 'nothing'}")
        wanted = list(required) + [c for c in optional if c in header]
        index = [header.index(c) for c in wanted]
        rows = []
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            try:
                rows.append([float(row[i]) for i in index])
            except IndexError:
                raise CsvError(f"{path}:{lineno}: {len(row)} cells where the header has {len(header)}") from None
            except ValueError:
                bad = next(wanted[k] for k, i in enumerate(index) if not _is_float(row[i]))
                raise CsvError(f"{path}:{lineno}: column {bad}: {row[header.index(bad)]!r} is not a number") from None
    data = np.array(rows, dtype=float).reshape(-1, len(wanted))
    if len(data) == 0:
        raise CsvError(f"{path}: no data rows")
    return {c: data[:, k] for k, c in enumerate(wanted)}


def check_time(path: str | Path, t: np.ndarray) -> None:
    """Raise CsvError unless t is finite and strictly increasing."""
    if not np.all(np.isfinite(t)):
        raise CsvError(f"{path}: column t: non-finite time at row {int(np.argmin(np.isfinite(t))) + 2}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        row = int(np.argmax(steps <= 0)) + 3
        raise CsvError(f"{path}:{row}: column t: time does not increase ({float(t[row - 3])!r} then {float(t[row - 2])!r})")


def write_columns(path: str | Path, columns: dict[str, np.ndarray], fmt: str = "%.9g") -> None:
    """Write equal-length columns as a CSV file with a header row."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt=fmt)


def _is_float(cell: str) -> bool:
    try:
        float(cell)
        return True
    except ValueError:
        return False
