"""Offline recording: the simulator straight to a CSV of counts and truth, as fast as possible."""

from pathlib import Path

import numpy as np

from imubus_contract import csvio

from .sim import Simulator

COLUMNS = ["t", "AdcRx", "AdcRy", "AdcRz", "AdcGyroXZ", "AdcGyroYZ", "qw", "qx", "qy", "qz"]
_CHUNK = 50_000  # samples per simulation step, so the models' temporary arrays stay small


def record_csv(sim: Simulator, path: str | Path, duration_s: float) -> int:
    """Write duration_s of simulated samples (t in s from the sensor clock) to path; return the row count."""
    total = int(round(duration_s * sim.rate_hz))
    if total < 1:
        raise ValueError(f"a duration of {duration_s} s holds no sample at {sim.rate_hz} Hz")
    raws, truths = [], []
    while total > 0:
        raw, truth = sim.next_batch(min(total, _CHUNK), 0)
        raws.append(raw)
        truths.append(truth)
        total -= len(raw)
    raw, truth = np.concatenate(raws), np.concatenate(truths)
    columns = {"t": raw["t_sensor_ns"] / 1e9}
    columns.update({name: raw["counts"][:, k] for k, name in enumerate(COLUMNS[1:6])})
    columns.update({name: truth["q"][:, k] + 0.0 for k, name in enumerate(COLUMNS[6:])})  # + 0.0: no "-0" cells
    csvio.write_columns(path, columns)
    return len(raw)
