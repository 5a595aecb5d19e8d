"""Offline fusion: a CSV of calibrated samples in, a CSV of attitude out."""

import time
from dataclasses import dataclass

import numpy as np
from imubus_contract import csvio

from . import attitude
from .filters import Filter

INPUT_COLUMNS = ["t", "ax", "ay", "az", "gx", "gy", "gz"]  # s, m/s², rad/s, sensor frame
OUTPUT_COLUMNS = ["t", "qw", "qx", "qy", "qz", "rx", "ry", "rz"]  # s, sensor-to-earth q, unit up


@dataclass
class Summary:
    """What one offline run did."""

    algorithm: str
    samples: int
    fuse_s: float  # time spent in the filter, s
    total_s: float  # including reading and writing, s
    rejected: dict[str, int]

    def line(self) -> str:
        """One human-readable line."""
        rejected = ", ".join(f"{k}={v}" for k, v in self.rejected.items() if v) or "none"
        rate = self.samples / max(self.fuse_s, 1e-9)
        return (f"{self.algorithm}: {self.samples} samples fused at {rate:.0f} samples/s "
                f"({self.total_s:.2f} s with I/O); rejected: {rejected}")


def fuse_file(filt: Filter, input_path: str, output_path: str) -> Summary:
    """Fuse input_path into output_path with filt; CsvError/OSError describe what is wrong."""
    start = time.perf_counter()
    cols = csvio.read_columns(input_path, INPUT_COLUMNS)
    t = cols["t"]
    csvio.check_time(input_path, t)
    gyro = np.column_stack([cols["gx"], cols["gy"], cols["gz"]])
    acc = np.column_stack([cols["ax"], cols["ay"], cols["az"]])
    t0 = time.perf_counter()
    result = attitude.run(filt, t, gyro, acc)
    fuse_s = time.perf_counter() - t0
    q, up = result.q, result.up
    csvio.write_columns(output_path, dict(zip(OUTPUT_COLUMNS, [t, *q.T, *up.T])), fmt="%.17g")
    return Summary(filt.name, len(t), fuse_s, time.perf_counter() - start, dict(filt.rejected))
