"""Scores of one algorithm on one recording: inclination error, convergence from a wrong start, bias, speed."""

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from imubus_contract import frames
from imubus_contract.messages import GYRO_Z_ABSENT, HAS_BIAS
from imubus_fuse import attitude, filters

from .loaders import Recording

CONVERGED_DEG = 2.0  # converged once the wrong start stays within this of the normal start
START_OFFSET_DEG = 90.0  # how far off the wrong start is
WARMUP_SAMPLES = 200  # run first, untimed, so one-off costs (JIT compilation, caches) are not in the speed

DEFINITIONS = {
    "inclination error": "angle between the estimated up (Rest) and the true up R(q)ᵀ·[0,0,1], deg",
    "motion": "rows marked moving (the file's column, or derived for files without one) with finite truth",
    "overall": "every row with finite truth",
    "rmse/p95/max": "root mean square, 95th percentile and maximum of the inclination error",
    "convergence_s": (f"the filter is started {START_OFFSET_DEG:g}° off (one synthetic sample whose "
                      "accelerometer reading is the first sample's turned by that angle, then the recording); "
                      "time from the first sample after which its up stays within "
                      f"{CONVERGED_DEG:g}° of the same filter started normally, s (null: never)"),
    "bias_error_dps": ("mean |estimated − true gyro bias| over the second half of the recording, deg/s; "
                       "null where the filter has no estimate or the true bias is not known"),
    "samples_per_s": "samples fused per second of wall time through the batch path (attitude.Runner)",
    "time offset": ("how much later the IMU sees the motion than its reference: the shift of the reference's "
                    "angular rate (from consecutive truth quaternions) that best matches the gyro, to a tenth of "
                    "a sample; no filter can remove it"),
    "motion_offset": ("the motion figures again, against the reference shifted by the recording's time offset: "
                      "what is left is the filter's own error"),
}


@dataclass
class Spec:
    """An algorithm as evaluated: a label for the tables, the registry name and its parameters."""

    label: str
    name: str
    assignments: list[str] = field(default_factory=list)
    tuned: bool = False

    def make(self) -> filters.Filter:
        """A fresh filter."""
        return filters.create(self.name, self.assignments)

    def params(self) -> dict:
        """Every parameter's value, defaults included."""
        return dataclasses.asdict(self.make().params)


def inclination_error_deg(up: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """(n,) deg between estimated and true up; NaN where the truth is missing."""
    err = np.full(len(up), np.nan)
    ok = np.all(np.isfinite(q_true), axis=1)
    err[ok] = np.degrees(frames.angle_between(up[ok], frames.up_from_quat(q_true[ok])))
    return err


def summary(err: np.ndarray, rows: np.ndarray) -> dict:
    """RMSE, p95 and max (deg) of err over the rows (bool mask) where it is finite; None values if none."""
    e = err[rows & np.isfinite(err)]
    if e.size == 0:
        return {"rmse_deg": None, "p95_deg": None, "max_deg": None, "n": 0}
    return {"rmse_deg": float(np.sqrt(np.mean(e ** 2))), "p95_deg": float(np.percentile(e, 95)),
            "max_deg": float(e.max()), "n": int(e.size)}


def run(spec: Spec, rec: Recording, t=None, gyro=None, acc=None, flags=None) -> tuple[attitude.Result, filters.Filter]:
    """A fresh filter of spec over the recording (or the given samples) through the batch path."""
    f = spec.make()
    if t is None:
        t, gyro, acc, flags = rec.t, rec.gyro, rec.acc, rec.flags
    res = attitude.Runner(f).run(np.round(t * 1e9).astype(np.int64), gyro, acc, flags)
    return res, f


def wrong_start(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """The recording with one synthetic sample first: the first usable reading turned START_OFFSET_DEG, at rest.

    Returns (t, gyro, acc, flags, a0) with a0 the unit direction of the reading that was turned.
    """
    norms = np.linalg.norm(rec.acc, axis=1)
    first = int(np.argmax(np.isfinite(norms) & (norms > 0)))
    a = rec.acc[first]
    a0 = a / np.linalg.norm(a)
    helper = np.eye(3)[int(np.argmin(np.abs(a0)))]  # the sensor axis least aligned with the reading
    axis = np.cross(a0, helper)
    axis /= np.linalg.norm(axis)
    turn = np.radians(START_OFFSET_DEG)
    turned = a * np.cos(turn) + np.cross(axis, a) * np.sin(turn)  # Rodrigues, axis ⟂ a
    dt = float(np.median(np.diff(rec.t))) if rec.samples > 1 else 0.01
    flags = None if rec.flags is None else np.r_[rec.flags[first] & GYRO_Z_ABSENT, rec.flags]  # the board's, only
    return (np.concatenate([[rec.t[0] - dt], rec.t]), np.vstack([np.zeros(3), rec.gyro]),
            np.vstack([turned, rec.acc]), flags, a0)


def convergence_s(t: np.ndarray, deviation_deg: np.ndarray, threshold: float = CONVERGED_DEG) -> float | None:
    """Time from t[0] after which deviation stays below threshold; None if it never does."""
    above = np.flatnonzero(~(deviation_deg < threshold))
    if above.size == 0:
        return 0.0
    last = int(above[-1])
    return None if last == len(t) - 1 else float(t[last + 1] - t[0])


def bias_error_dps(res: attitude.Result, rec: Recording) -> float | None:
    """Mean |estimated − true bias| over the second half, deg/s; None without an estimate or a truth."""
    if rec.bias_true is None:
        return None
    half = np.arange(rec.samples) >= rec.samples // 2
    has = half & ((res.flags & HAS_BIAS) != 0) & np.all(np.isfinite(rec.bias_true), axis=1)
    if not has.any():
        return None
    return float(np.degrees(np.mean(np.linalg.norm(res.bias[has] - rec.bias_true[has], axis=1))))


def evaluate(spec: Spec, rec: Recording, shifted_up: np.ndarray | None = None) -> tuple[dict, np.ndarray]:
    """Every score of spec on rec, and its inclination error over time (deg, NaN without truth).

    shifted_up (n, 3): the true up at the IMU's time (timing.shifted_up), scored as motion_offset.
    """
    run(spec, rec, rec.t[:WARMUP_SAMPLES], rec.gyro[:WARMUP_SAMPLES], rec.acc[:WARMUP_SAMPLES],
        None if rec.flags is None else rec.flags[:WARMUP_SAMPLES])
    start = time.perf_counter()
    res, f = run(spec, rec)
    elapsed = time.perf_counter() - start
    err = inclination_error_deg(res.up, rec.q_true)
    truth = rec.has_truth
    t_w, gyro_w, acc_w, flags_w, a0 = wrong_start(rec)
    res_w, _ = run(spec, rec, t_w, gyro_w, acc_w, flags_w)
    offset = float(np.degrees(frames.angle_between(res_w.up[0], a0)))
    deviation = np.degrees(frames.angle_between(res_w.up[1:], res.up))
    scores = {
        "motion": summary(err, rec.moving & truth),
        "motion_offset": None if shifted_up is None else summary(
            np.degrees(frames.angle_between(res.up, shifted_up)), rec.moving & truth),
        "overall": summary(err, truth),
        "convergence_s": convergence_s(rec.t, deviation),
        "start_offset_deg": offset,
        "bias_error_dps": bias_error_dps(res, rec),
        "samples_per_s": rec.samples / max(elapsed, 1e-9),
        "rejected": {k: v for k, v in f.rejected.items() if v},
    }
    return scores, err
