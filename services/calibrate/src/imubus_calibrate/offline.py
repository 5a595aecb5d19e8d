"""Offline calibration of a CSV file of raw counts into a CSV file of SI samples."""

import numpy as np
from imubus_contract import messages
from imubus_contract.csvio import CsvError, check_time, read_columns, write_columns

from .calibration import Calibration
from .convert import Conversion
from .profiles import Profile
from .stillness import StillLimits, window_end
from .zero_rate import measure

OUTPUT_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")
INT32 = (-2**31, 2**31 - 1)  # the RAW message's counts are int32


class OfflineError(ValueError):
    """Input that cannot be calibrated; the message says why."""


def read_raw(path: str, profile: Profile) -> tuple[np.ndarray, np.ndarray]:
    """(t s (n,), counts (n, 6)) from a CSV with a t column and one column per named counts slot."""
    names = [n for n in profile.channels if n]
    data = read_columns(path, ["t"] + names)
    t = data["t"]
    check_time(path, t)
    lo, hi = profile.end_stops or INT32
    if profile.kind == "analog":
        what = f"an ADC count (an integer in {lo}..{hi} for a {profile.adc_bits}-bit ADC)"
    else:
        what = f"a count (an integer in {lo}..{hi})"
    counts = np.zeros((len(t), len(profile.channels)), dtype=np.int64)
    for slot, name in enumerate(profile.channels):
        if not name:
            continue
        column = data[name]
        bad = (column != np.round(column)) | (column < lo) | (column > hi)
        if bad.any():
            row = int(np.argmax(bad))
            raise CsvError(f"{path}: column {name}: {float(column[row]):g} in data row {row + 1} is not {what}")
        counts[:, slot] = column.astype(np.int64)
    return t, counts


def measure_zero_rate(t: np.ndarray, counts: np.ndarray, conversion: Conversion, still: StillLimits) -> Calibration:
    """A zero-rate calibration measured over the first still.window_s seconds, which must be at rest."""
    j = window_end(t, still.window_s)
    if j is None:
        raise OfflineError(f"the recording lasts {t[-1] - t[0]:.3f} s, shorter than the "
                           f"{still.window_s:g} s asked for by --measure-zero-rate")
    verdict = measure(t[:j + 1], counts[:j + 1], conversion, still)
    if not verdict.still:
        raise OfflineError(f"cannot measure the gyro zero rate: the device moves in the first "
                           f"{still.window_s:g} s ({verdict.reason})")
    zero = np.array(verdict.stats.zero)
    base = conversion.calibration
    measured = Calibration.new(conversion.profile.name, base.device if base else "offline", ["zero-rate"],
                               gyro_zero=zero, gyro_slots=conversion.profile.gyro_slots)
    return base.merged(measured) if base else measured


def calibrate_counts(t: np.ndarray, counts: np.ndarray, profile: Profile, still: StillLimits | None = None,
                     calibration: Calibration | None = None) -> tuple[np.ndarray, str]:
    """CALIBRATED records (flags included) for raw counts at times t (s), and a one-line summary;
    measures the zero rate first if `still` is given. Raises OfflineError with a clear message."""
    try:
        conversion = Conversion(profile, calibration)
    except ValueError as e:
        raise OfflineError(str(e)) from None
    if still is not None:
        conversion = Conversion(profile, measure_zero_rate(t, counts, conversion, still))
        source = f"measured over the first {still.window_s:g} s"
    elif calibration is not None and calibration.gyro is not None:
        source = f"calibration {calibration.id}"
    else:
        source = "datasheet"
    raw = messages.empty(messages.Kind.RAW, len(t))
    raw["seq"] = np.arange(len(t))
    raw["t_sensor_ns"] = np.round(t * 1e9).astype(np.int64)
    raw["counts"] = counts
    cal, non_finite = conversion.calibrate(raw)
    if non_finite:
        raise OfflineError(f"profile {profile.name} gives non-finite values")
    saturated = int(np.count_nonzero(cal["flags"] & (messages.ACC_SATURATED | messages.GYRO_SATURATED)))
    used = conversion.profile
    digits = 4 if used.raw_gyro_unit == "V" else 1
    zero = ", ".join(f"{role} {v:.{digits}f} {used.raw_gyro_unit}" for role, v in zip(used.gyro_labels, used.gyro_zero))
    with_cal = f" and calibration {calibration.id}" if calibration is not None else ""
    return cal, (f"calibrated {len(t)} samples over {t[-1] - t[0]:.3f} s with profile {profile.name}{with_cal}; "
                 f"gyro zero rate {zero} ({source}); {saturated} saturated")


def calibrate_file(src: str, dst: str, profile: Profile, still: StillLimits | None = None,
                   calibration: Calibration | None = None) -> str:
    """Calibrate the raw CSV `src` into `dst` (calibrate_counts); returns a one-line summary.

    Raises CsvError or OfflineError with a clear message.
    """
    t, counts = read_raw(src, profile)
    try:
        cal, summary = calibrate_counts(t, counts, profile, still, calibration)
    except OfflineError as e:
        raise OfflineError(f"{src}: {e}") from None
    columns = {"t": t}
    columns.update(zip(("ax", "ay", "az"), cal["acc"].T))
    columns.update(zip(("gx", "gy", "gz"), cal["gyro"].T))
    try:
        write_columns(dst, columns, fmt="%.10g")
    except OSError as e:
        raise OfflineError(f"{dst}: cannot write: {e.strerror or e}") from None
    return f"{summary}; wrote {dst}"
