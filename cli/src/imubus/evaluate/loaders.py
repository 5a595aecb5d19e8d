"""Recordings with ground truth: BROAD-layout CSV files, raw simulator recordings calibrated in-process, and
MCAP recordings (imubus's own, ROS 2 bags: mcap_loader)."""

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from imubus_contract import csvio
from imubus_contract.units import STANDARD_GRAVITY as G0

IMU_COLUMNS = ["t", "ax", "ay", "az", "gx", "gy", "gz"]  # s, m/s², rad/s
TRUTH_COLUMNS = ["qw", "qx", "qy", "qz"]  # sensor-to-earth, earth z up
RAW_MARKER = "AdcRx"  # a column of ADC counts: the file is a raw recording, not a calibrated one
RAW_PROFILE = "acc_gyro"  # the simulator's board
MOVING_RATE_DPS = 5.0  # derived "moving": the true angular rate is above this, deg/s ...
MOVING_ACC_G = 0.05  # ... or the measured specific force is further than this from 1 g
MOVING_RULE = (f"derived: true angular rate > {MOVING_RATE_DPS:g} deg/s or | |acc| - 1 g | > {MOVING_ACC_G:g} g "
               "(the file has no moving column)")
BIAS_WINDOW_S = 10.0  # the true gyro bias is the mean gyro-minus-truth residual over this window


class RecordingError(ValueError):
    """A file that cannot be evaluated; the message says why."""


@dataclass
class Recording:
    """One recording: calibrated samples, true attitude, which rows are scored as motion, the true bias."""

    name: str
    path: str
    kind: str  # "csv" (calibrated, truth columns) or "sim raw" (ADC counts calibrated here)
    t: np.ndarray  # (n,) s
    gyro: np.ndarray  # (n, 3) rad/s
    acc: np.ndarray  # (n, 3) m/s²
    q_true: np.ndarray  # (n, 4) w, x, y, z; NaN rows where the truth is missing
    moving: np.ndarray  # (n,) bool
    moving_source: str
    bias_true: np.ndarray | None  # (n, 3) rad/s, or None where it is not known
    bias_source: str
    calibration: str = ""  # how a raw recording was calibrated
    flags: np.ndarray | None = None  # (n,) the calibrated samples' flags (GYRO_Z_ABSENT, saturation), raw files only

    @property
    def samples(self) -> int:
        return len(self.t)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def rate_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.t))) if self.samples > 1 else float("nan")

    @property
    def has_truth(self) -> np.ndarray:
        return np.all(np.isfinite(self.q_true), axis=1)

    def describe(self) -> dict:
        """Plain facts about the recording for the report."""
        return {"name": self.name, "path": self.path, "kind": self.kind, "samples": self.samples,
                "duration_s": round(self.duration_s, 3), "rate_hz": round(self.rate_hz, 3),
                "truth_fraction": round(float(self.has_truth.mean()), 4),
                "moving_samples": int(np.count_nonzero(self.moving & self.has_truth)),
                "moving_source": self.moving_source, "bias_source": self.bias_source,
                "calibration": self.calibration}


def header(path: str | Path) -> list[str]:
    """The column names of a CSV file's header row."""
    try:
        with Path(path).open(newline="") as f:
            return [h.strip() for h in next(csv.reader(f), [])]
    except OSError as e:
        raise RecordingError(f"{path}: cannot open: {e.strerror}") from None


def load(path: str | Path, raw_zero_rate_s: float = 2.0, name: str | None = None, topic: str | None = None,
         truth_topic: str | None = None) -> Recording:
    """Read a recording; a raw simulator file (AdcRx... columns) is calibrated with its first
    raw_zero_rate_s seconds as the zero-rate window (0: the datasheet zero rate, gyro offset left in).
    An MCAP file (or a rosbag2 directory) is read by mcap_loader; topic and truth_topic choose a ROS 2
    bag's IMU and ground-truth topics."""
    from . import mcap_loader

    path = Path(path)
    name = name or path.stem
    if mcap_loader.is_mcap(path):
        return mcap_loader.load(path, name, raw_zero_rate_s, topic, truth_topic)
    try:
        if RAW_MARKER in header(path):
            return _load_raw(path, name, raw_zero_rate_s)
        return _load_csv(path, name)
    except csvio.CsvError as e:
        raise RecordingError(str(e)) from None


def _load_csv(path: Path, name: str) -> Recording:
    columns = header(path)
    if not columns:
        raise RecordingError(f"{path}: the file is empty")
    if not set(TRUTH_COLUMNS) <= set(columns):
        raise RecordingError(f"{path}: no ground truth (columns {','.join(TRUTH_COLUMNS)}); a simulator "
                             "recording is evaluated from its raw file (imubus-acquire --record-csv), "
                             "which holds the truth")
    d = csvio.read_columns(path, IMU_COLUMNS + TRUTH_COLUMNS, ["moving"])
    csvio.check_time(path, d["t"])
    gyro, acc, q = _vectors(d)
    if "moving" in d:
        moving, source = d["moving"] == 1, "the file's moving column"
    else:
        moving, source = derive_moving(d["t"], q, acc), MOVING_RULE
    return Recording(name, str(path), "csv", d["t"], gyro, acc, q, moving, source, None,
                     "n/a: not known for this recording (only a simulator's truth is exact enough to derive it)")


def _load_raw(path: Path, name: str, zero_rate_s: float) -> Recording:
    # The calibrate package's own offline conversion, so the figures are those of the real pipeline.
    from imubus_calibrate import offline
    from imubus_calibrate.profiles import profiles
    from imubus_calibrate.stillness import StillLimits

    if not set(TRUTH_COLUMNS) <= set(header(path)):
        raise RecordingError(f"{path}: a raw recording without ground truth (columns {','.join(TRUTH_COLUMNS)})")
    still = StillLimits(window_s=zero_rate_s) if zero_rate_s > 0 else None
    t, counts = offline.read_raw(str(path), profiles[RAW_PROFILE])
    try:
        cal, summary = offline.calibrate_counts(t, counts, profiles[RAW_PROFILE], still)
    except offline.OfflineError as e:
        raise RecordingError(f"{path}: {e}") from None
    d = csvio.read_columns(path, TRUTH_COLUMNS)
    q = _unit_quaternions(np.column_stack([d[c] for c in TRUTH_COLUMNS]))
    gyro, acc = cal["gyro"].astype(float), cal["acc"].astype(float)
    how = (f"zero rate measured over the first {zero_rate_s:g} s" if still else
           "datasheet zero rate: the board's gyro offset is left in")
    return Recording(name, str(path), "sim raw", t, gyro, acc, q, derive_moving(t, q, acc), MOVING_RULE,
                     true_bias(t, gyro, q),
                     f"gyro minus the simulator's exact rate, mean over {BIAS_WINDOW_S:g} s windows ({how})",
                     calibration=summary, flags=cal["flags"].copy())


def _vectors(d: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gyro = np.column_stack([d["gx"], d["gy"], d["gz"]])
    acc = np.column_stack([d["ax"], d["ay"], d["az"]])
    return gyro, acc, _unit_quaternions(np.column_stack([d[c] for c in TRUTH_COLUMNS]))


def _unit_quaternions(q: np.ndarray) -> np.ndarray:
    """The truth quaternions normalised; NaN rows where one is zero or NaN (missing truth)."""
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 0.5, q / norm, np.nan)


def interval_rates(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(n-1, 3) body angular rate, rad/s, over each interval between consecutive truth quaternions."""
    a, b = q[:-1], q[1:]
    # d = conj(a) ⊗ b, the rotation over the interval in the body frame (q̇ = ½ q ⊗ ω).
    aw, av = a[:, :1], -a[:, 1:]
    bw, bv = b[:, :1], b[:, 1:]
    dw = aw * bw - np.sum(av * bv, axis=1, keepdims=True)
    dv = aw * bv + bw * av + np.cross(av, bv)
    dv = np.where(dw < 0, -dv, dv)  # the short way round
    s = np.linalg.norm(dv, axis=1, keepdims=True)
    angle = 2 * np.arctan2(s, np.abs(dw))
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(s > 0, dv / s, 0.0)
    return axis * angle / np.diff(t)[:, None]


def derive_moving(t: np.ndarray, q: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Rows in motion: true rate above MOVING_RATE_DPS or |acc| off 1 g by more than MOVING_ACC_G."""
    n = len(t)
    rate = np.zeros(n)
    if n > 1:
        r = np.degrees(np.linalg.norm(interval_rates(t, q), axis=1))
        # A sample moves if the interval before or after it does.
        rate[1:] = np.fmax(rate[1:], r)
        rate[:-1] = np.fmax(rate[:-1], r)
    off_1g = np.abs(np.linalg.norm(acc, axis=1) / G0 - 1.0) > MOVING_ACC_G
    with np.errstate(invalid="ignore"):
        return (rate > MOVING_RATE_DPS) | off_1g


def true_bias(t: np.ndarray, gyro: np.ndarray, q: np.ndarray) -> np.ndarray | None:
    """(n, 3) rad/s: the gyro's offset from the exact truth rate, averaged over BIAS_WINDOW_S windows."""
    if len(t) < 2:
        return None
    residual = (gyro[:-1] + gyro[1:]) / 2 - interval_rates(t, q)
    ok = np.all(np.isfinite(residual), axis=1)
    if not ok.any():
        return None
    mid = (t[:-1] + t[1:]) / 2
    csum = np.vstack([np.zeros(3), np.cumsum(np.where(ok[:, None], residual, 0.0), axis=0)])
    count = np.concatenate([[0], np.cumsum(ok)])
    lo = np.searchsorted(mid, t - BIAS_WINDOW_S / 2)
    hi = np.searchsorted(mid, t + BIAS_WINDOW_S / 2)
    n = np.maximum(count[hi] - count[lo], 1)
    return (csum[hi] - csum[lo]) / n[:, None]
