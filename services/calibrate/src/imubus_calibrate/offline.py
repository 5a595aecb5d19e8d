"""Offline calibration of a CSV file of raw ADC counts into a CSV file of SI samples."""

import numpy as np
from imubus_contract import messages
from imubus_contract.csvio import CsvError, check_time, read_columns, write_columns

from .convert import calibrate_batch, finite_rows
from .profiles import BoardProfile
from .zero_rate import CHANNELS, Stillness, assess, window_end

OUTPUT_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")


class OfflineError(ValueError):
    """Input that cannot be calibrated; the message says why."""


def read_raw(path: str, profile: BoardProfile) -> tuple[np.ndarray, np.ndarray]:
    """(t s (n,), counts (n, 6)) from a CSV with a t column and one column per named counts slot."""
    names = [n for n in profile.channels if n]
    data = read_columns(path, ["t"] + names)
    t = data["t"]
    check_time(path, t)
    counts = np.zeros((len(t), len(profile.channels)), dtype=np.int64)
    for slot, name in enumerate(profile.channels):
        if not name:
            continue
        column = data[name]
        bad = (column != np.round(column)) | (column < 0) | (column > profile.full_scale)
        if bad.any():
            row = int(np.argmax(bad))
            raise CsvError(f"{path}: column {name}: {float(column[row]):g} in data row {row + 1} is not an ADC count "
                           f"(an integer in 0..{profile.full_scale} for a {profile.adc_bits}-bit ADC)")
        counts[:, slot] = column.astype(np.int64)
    return t, counts


def measure_zero_rate(t: np.ndarray, counts: np.ndarray, profile: BoardProfile, still: Stillness) -> BoardProfile:
    """The profile with VzeroRate measured over the first still.window_s seconds, which must be still."""
    j = window_end(t, still.window_s)
    if j is None:
        raise OfflineError(f"the recording lasts {t[-1] - t[0]:.3f} s, shorter than the "
                           f"{still.window_s:g} s asked for by --measure-zero-rate")
    verdict = assess(t[:j + 1], counts[:j + 1], profile, still)
    if not verdict.still:
        raise OfflineError(f"cannot measure the gyro zero rate: the device moves in the first "
                           f"{still.window_s:g} s ({verdict.reason})")
    return profile.with_gyro_zero(verdict.stats.zero_v)


def calibrate_file(src: str, dst: str, profile: BoardProfile, still: Stillness | None = None) -> str:
    """Calibrate the raw CSV `src` into `dst`; measures the zero rate first if `still` is given.

    Returns a one-line summary; raises CsvError or OfflineError with a clear message.
    """
    t, counts = read_raw(src, profile)
    if still is not None:
        used = measure_zero_rate(t, counts, profile, still)
        source = f"measured over the first {still.window_s:g} s"
    else:
        used, source = profile, "datasheet"
    raw = messages.empty(messages.Kind.RAW, len(t))
    raw["seq"] = np.arange(len(t))
    raw["t_sensor_ns"] = np.round(t * 1e9).astype(np.int64)
    raw["counts"] = counts
    cal = calibrate_batch(raw, used)
    if not finite_rows(cal).all():
        raise OfflineError(f"profile {profile.name} gives non-finite values for {src}")
    columns = {"t": t}
    columns.update(zip(("ax", "ay", "az"), cal["acc"].T))
    columns.update(zip(("gx", "gy", "gz"), cal["gyro"].T))
    try:
        write_columns(dst, columns, fmt="%.10g")
    except OSError as e:
        raise OfflineError(f"{dst}: cannot write: {e.strerror or e}") from None
    saturated = int(np.count_nonzero(cal["flags"] & (messages.ACC_SATURATED | messages.GYRO_SATURATED)))
    zero = ", ".join(f"{ch} {v:.4f} V" for ch, v in zip(CHANNELS, used.gyro_zero_v))
    return (f"calibrated {len(t)} samples over {t[-1] - t[0]:.3f} s with profile {profile.name}; "
            f"gyro zero rate {zero} ({source}); {saturated} saturated; wrote {dst}")
