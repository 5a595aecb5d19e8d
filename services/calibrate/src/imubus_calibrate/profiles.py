"""Board profiles: ADC, accelerometer and gyro constants of a board, and its channel mapping."""

import dataclasses
import json
import math
import zlib
from dataclasses import dataclass, field

N_SLOTS = 6  # length of the RAW message's counts field


@dataclass(frozen=True)
class BoardProfile:
    """Constants of one board: the seed's formulas 2 (accelerometer) and 3 (gyro) and the wiring.

    The gyro is the seed's 2-axis kind: one channel measures RateAxz (rotation about Y), the
    other RateAyz (rotation about X); index 0 of every gyro pair is the XZ channel, 1 the YZ one.
    """

    name: str
    adc_bits: int  # ADC resolution; full scale is 2**adc_bits - 1 counts
    vref: float  # ADC reference voltage, V
    acc_zero_v: tuple[float, float, float]  # VzeroG per axis x, y, z, V
    acc_sensitivity: tuple[float, float, float]  # per axis x, y, z, V/g
    gyro_zero_v: tuple[float, float]  # VzeroRate of the XZ and YZ channels, V
    gyro_sensitivity: tuple[float, float]  # XZ and YZ channels, V/(deg/s)
    acc_slots: tuple[int, int, int] = (0, 1, 2)  # counts slots holding Rx, Ry, Rz
    gyro_slots: tuple[int, int] = (3, 4)  # counts slots feeding RateAxz and RateAyz
    invert: tuple[int, int] = (1, 1)  # InvertAxz, InvertAyz (+1 or -1)
    channels: tuple[str, ...] = field(default=())  # name of each counts slot ('' if unused)

    def __post_init__(self):
        # Frozen dataclass: normalise sequences (e.g. lists from a dict) into tuples of numbers.
        for name, (conv, n) in _SEQUENCES.items():
            object.__setattr__(self, name, _tuple(name, getattr(self, name), conv, n))
        object.__setattr__(self, "adc_bits", int(self.adc_bits))
        object.__setattr__(self, "vref", float(self.vref))
        object.__setattr__(self, "channels", tuple(str(c) for c in self.channels))
        self._check()

    def _check(self) -> None:
        if not 1 <= self.adc_bits <= 31:
            raise ValueError(f"profile {self.name}: adc_bits {self.adc_bits} is not in 1..31")
        numbers = (self.vref,) + self.acc_zero_v + self.acc_sensitivity + self.gyro_zero_v + self.gyro_sensitivity
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError(f"profile {self.name}: every voltage and sensitivity must be finite")
        if self.vref <= 0:
            raise ValueError(f"profile {self.name}: vref {self.vref} V must be positive")
        if any(s == 0 for s in self.acc_sensitivity + self.gyro_sensitivity):
            raise ValueError(f"profile {self.name}: sensitivities must be nonzero")
        slots = self.acc_slots + self.gyro_slots
        if len(set(slots)) != len(slots) or not all(0 <= s < N_SLOTS for s in slots):
            raise ValueError(f"profile {self.name}: slots {slots} must be distinct and in 0..{N_SLOTS - 1}")
        if any(i not in (-1, 1) for i in self.invert):
            raise ValueError(f"profile {self.name}: invert {self.invert} must be +1 or -1 each")
        if self.channels and len(self.channels) != N_SLOTS:
            raise ValueError(f"profile {self.name}: channels must name all {N_SLOTS} slots")

    @property
    def full_scale(self) -> int:
        """The largest ADC count, 2**adc_bits - 1."""
        return (1 << self.adc_bits) - 1

    @classmethod
    def from_dict(cls, data: dict) -> "BoardProfile":
        """A profile from a plain dict (e.g. a parsed data file); unknown keys are an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown profile key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**data)

    def to_dict(self) -> dict:
        """The profile as a plain dict of JSON-friendly values."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    def with_gyro_zero(self, gyro_zero_v) -> "BoardProfile":
        """A copy with the measured VzeroRate (V) of the XZ and YZ channels."""
        return dataclasses.replace(self, gyro_zero_v=tuple(gyro_zero_v))


_SEQUENCES = {"acc_zero_v": (float, 3), "acc_sensitivity": (float, 3), "gyro_zero_v": (float, 2),
              "gyro_sensitivity": (float, 2), "acc_slots": (int, 3), "gyro_slots": (int, 2), "invert": (int, 2)}


def _tuple(name: str, value, conv, n: int) -> tuple:
    try:
        values = tuple(conv(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"profile field {name}: expected {n} numbers, got {value!r}") from None
    if len(values) != n:
        raise ValueError(f"profile field {name}: expected {n} numbers, got {len(values)}")
    return values


def calibration_id(profile: BoardProfile) -> int:
    """A nonzero 32-bit id of the profile's values (CRC-32 of a canonical JSON form)."""
    canonical = json.dumps(profile.to_dict(), sort_keys=True, separators=(",", ":"))
    return zlib.crc32(canonical.encode()) or 1  # 0 is reserved for "datasheet profile"


# The seed's Acc_Gyro board: LIS331AL accelerometer, LPR550AL 2-axis gyro, 10-bit ADC at 3.3 V.
ACC_GYRO = BoardProfile(
    name="acc_gyro",
    adc_bits=10,
    vref=3.3,
    acc_zero_v=(1.65, 1.65, 1.65),
    acc_sensitivity=(0.4785, 0.4785, 0.4785),
    gyro_zero_v=(1.23, 1.23),
    gyro_sensitivity=(0.002, 0.002),
    acc_slots=(0, 1, 2),
    gyro_slots=(3, 4),
    invert=(1, 1),
    channels=("AdcRx", "AdcRy", "AdcRz", "AdcGyroXZ", "AdcGyroYZ", ""),
)

profiles: dict[str, BoardProfile] = {p.name: p for p in (ACC_GYRO,)}
