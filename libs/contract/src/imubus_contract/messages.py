"""Message types: numpy structured dtypes, one record per sample, little-endian and packed."""

from enum import IntEnum

import numpy as np


class Kind(IntEnum):
    """Message kind, byte 5 of every binary payload."""

    RAW = 1
    CALIBRATED = 2
    ATTITUDE = 3
    TRUTH = 4


# Sample flags (u32 bit set); meanings are shared by every kind of message.
GYRO_Z_ABSENT = 1 << 0  # the board has no Z gyro: gz is 0 and carries no information
ZERO_RATE_UNCALIBRATED = 1 << 1  # gyro zero rate from the datasheet, not yet measured
ACC_SATURATED = 1 << 2  # an accelerometer channel at the ADC's end stop or over range
GYRO_SATURATED = 1 << 3  # a gyro channel at the ADC's end stop or over range
GAP = 1 << 4  # samples were lost (or time jumped) just before this one
ACC_IGNORED = 1 << 5  # attitude: the accelerometer did not correct this step
GYRO_SKIPPED = 1 << 6  # attitude: the gyro propagation was skipped (e.g. |RzEst| < threshold)
HAS_BIAS = 1 << 7  # attitude: the bias field holds an estimate
INPUT_REJECTED = 1 << 8  # attitude: the input was unusable; the previous state was republished
RESTART = 1 << 9  # a stream begins here: its publisher (or a stage before it) started; seq may start again
ACC_DISTURBED = 1 << 10  # attitude: |acc| far from 1 g (linear acceleration, shock), used anyway: suspect

FLAG_NAMES = {
    GYRO_Z_ABSENT: "gyro_z_absent",
    ZERO_RATE_UNCALIBRATED: "zero_rate_uncalibrated",
    ACC_SATURATED: "acc_saturated",
    GYRO_SATURATED: "gyro_saturated",
    GAP: "gap",
    ACC_IGNORED: "acc_ignored",
    GYRO_SKIPPED: "gyro_skipped",
    HAS_BIAS: "has_bias",
    INPUT_REJECTED: "input_rejected",
    RESTART: "restart",
    ACC_DISTURBED: "acc_disturbed",
}

_HEADER = [
    ("seq", "<u8"),  # per-device sample counter, set by acquire, carried downstream
    ("t_sensor_ns", "<i8"),  # sensor (device) time, ns
    ("t_host_ns", "<i8"),  # host receive time of the raw sample, ns since the Unix epoch
    ("flags", "<u4"),
]

RAW = np.dtype(_HEADER + [
    # ADC counts in the board's channel order; acc_gyro: AdcRx, AdcRy, AdcRz, AdcGyroXZ, AdcGyroYZ, 0
    ("counts", "<i4", (6,)),
])

CALIBRATED = np.dtype(_HEADER + [
    ("acc", "<f8", (3,)),  # specific force, m/s², sensor frame (reads +9.81 on the up axis at rest)
    ("gyro", "<f8", (3,)),  # angular rate, rad/s, sensor frame, right-handed
    ("calibration_id", "<u4"),  # which calibration produced this sample (0: datasheet profile)
])

ATTITUDE = np.dtype(_HEADER + [
    ("q", "<f8", (4,)),  # sensor-to-earth rotation w, x, y, z (earth z up)
    ("rest", "<f8", (3,)),  # unit "up" direction in the sensor frame (the seed's Rest)
    ("axz", "<f8"),  # atan2(RxEst, RzEst), rad
    ("ayz", "<f8"),  # atan2(RyEst, RzEst), rad
    ("axr", "<f8"),  # acos(RxEst), rad
    ("ayr", "<f8"),  # acos(RyEst), rad
    ("azr", "<f8"),  # acos(RzEst), rad
    ("roll", "<f8"),  # rad, about the sensor x axis
    ("pitch", "<f8"),  # rad, about the sensor y axis
    ("bias", "<f8", (3,)),  # gyro bias estimate, rad/s (valid when HAS_BIAS)
])

TRUTH = np.dtype(_HEADER + [
    ("q", "<f8", (4,)),  # true sensor-to-earth rotation w, x, y, z
    ("up", "<f8", (3,)),  # true unit "up" direction in the sensor frame
])

DTYPES = {Kind.RAW: RAW, Kind.CALIBRATED: CALIBRATED, Kind.ATTITUDE: ATTITUDE, Kind.TRUTH: TRUTH}


def empty(kind: Kind, n: int) -> np.ndarray:
    """A zeroed, writable batch of n records of the given kind.

    Over a zeroed bytearray: np.zeros and np.empty of a record dtype cost a few µs more, which a live
    stage pays for every message of one sample.
    """
    dtype = DTYPES[kind] if kind in DTYPES else DTYPES[Kind(kind)]
    return np.frombuffer(bytearray(n * dtype.itemsize), dtype=dtype)


def copy(records: np.ndarray) -> np.ndarray:
    """A writable copy of a 1-D record array, made by copying its bytes: ndarray.copy() of a record dtype
    goes field by field, and bytearray() of the array builds its buffer format first (6 µs for one
    record, 2.7 through tobytes())."""
    return np.frombuffer(bytearray(records.tobytes()), dtype=records.dtype)
