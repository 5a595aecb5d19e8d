"""ADC counts to SI units with the seed's formulas 2 and 3, vectorised over batches."""

import math

import numpy as np
from imubus_contract import messages

from .profiles import BoardProfile

STANDARD_GRAVITY = 9.80665  # m/s² per g
DEG = math.pi / 180.0  # rad per degree


def volts(counts: np.ndarray, profile: BoardProfile) -> np.ndarray:
    """ADC counts (any shape) to volts: adc * Vref / (2^bits - 1)."""
    return np.asarray(counts, dtype=float) * (profile.vref / profile.full_scale)


def acc_g(counts: np.ndarray, profile: BoardProfile) -> np.ndarray:
    """Formula 2: R = (adc * Vref / (2^bits - 1) - VzeroG) / Sensitivity, in g, (n, 3) from counts (n, 6)."""
    adc = np.asarray(counts)[..., list(profile.acc_slots)]
    return (volts(adc, profile) - np.array(profile.acc_zero_v)) / np.array(profile.acc_sensitivity)


def gyro_volts(counts: np.ndarray, profile: BoardProfile) -> np.ndarray:
    """Voltages (V) of the XZ and YZ gyro channels, (n, 2) from counts (n, 6)."""
    return volts(np.asarray(counts)[..., list(profile.gyro_slots)], profile)


def gyro_dps(counts: np.ndarray, profile: BoardProfile) -> np.ndarray:
    """Formula 3: Rate = Invert * (adc * Vref / (2^bits - 1) - VzeroRate) / Sensitivity, in deg/s.

    Returns (n, 2): column 0 is RateAxz, column 1 is RateAyz.
    """
    return (np.array(profile.invert) * (gyro_volts(counts, profile) - np.array(profile.gyro_zero_v))
            / np.array(profile.gyro_sensitivity))


def body_rates(rates_dps: np.ndarray) -> np.ndarray:
    """(RateAxz, RateAyz) in deg/s (n, 2) to sensor-frame (wx, wy, wz) in rad/s (n, 3).

    RateAxz = -wy and RateAyz = +wx, so w = (RateAyz, -RateAxz, 0). The seed's board has no
    Z gyro: wz is 0 and carries no information (samples are flagged GYRO_Z_ABSENT).
    """
    rates = np.asarray(rates_dps, dtype=float) * DEG
    return np.stack([rates[..., 1], -rates[..., 0], np.zeros_like(rates[..., 0])], axis=-1)


def saturation_flags(counts: np.ndarray, profile: BoardProfile) -> np.ndarray:
    """ACC_SATURATED / GYRO_SATURATED per sample (u32, n) for counts at or beyond the ADC's end stops."""
    counts = np.asarray(counts)

    def at_stop(slots):
        adc = counts[..., list(slots)]
        return np.any((adc <= 0) | (adc >= profile.full_scale), axis=-1)

    return (np.where(at_stop(profile.acc_slots), messages.ACC_SATURATED, 0)
            | np.where(at_stop(profile.gyro_slots), messages.GYRO_SATURATED, 0)).astype(np.uint32)


def calibrate_batch(raw: np.ndarray, profile: BoardProfile, calibration_id: int = 0,
                    extra_flags: int = 0) -> np.ndarray:
    """A RAW batch to a CALIBRATED batch (acc m/s², gyro rad/s, sensor frame).

    seq, t_sensor_ns, t_host_ns and the incoming flags (e.g. GAP) are copied; GYRO_Z_ABSENT,
    saturation flags and `extra_flags` (e.g. ZERO_RATE_UNCALIBRATED) are added.
    """
    out = messages.empty(messages.Kind.CALIBRATED, len(raw))
    for name in ("seq", "t_sensor_ns", "t_host_ns"):
        out[name] = raw[name]
    counts = raw["counts"]
    out["acc"] = acc_g(counts, profile) * STANDARD_GRAVITY
    out["gyro"] = body_rates(gyro_dps(counts, profile))
    out["flags"] = (raw["flags"] | saturation_flags(counts, profile)
                    | np.uint32(messages.GYRO_Z_ABSENT | extra_flags))
    out["calibration_id"] = calibration_id
    return out


def finite_rows(calibrated: np.ndarray) -> np.ndarray:
    """Boolean mask (n,) of samples whose acc and gyro are all finite."""
    return np.isfinite(calibrated["acc"]).all(axis=1) & np.isfinite(calibrated["gyro"]).all(axis=1)
