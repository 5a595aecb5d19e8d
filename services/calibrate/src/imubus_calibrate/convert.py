"""Raw counts to SI units with a board profile and an optional calibration, vectorised over batches.

Analog boards use the seed's formulas 2 and 3: R = (adc * Vref / (2^bits - 1) - Vzero) / Sensitivity;
digital boards R = (counts - zero) / counts_per_unit.
"""

import numpy as np
from imubus_contract import messages
from imubus_contract.units import DEG, STANDARD_GRAVITY

from .calibration import Calibration
from .profiles import AXES, Profile


class Conversion:
    """The conversion in force: a profile, plus a calibration's axis map, gyro zero and accel correction."""

    def __init__(self, profile: Profile, calibration: Calibration | None = None):
        self.datasheet = profile
        self.calibration = calibration
        p = profile
        if calibration is not None:
            if calibration.board != profile.name:
                raise ValueError(f"calibration {calibration.id} is for board {calibration.board!r}, "
                                 f"not profile {profile.name!r}")
            if calibration.axis_map is not None:
                p = p.with_axis_map(calibration.axis_map.slots, calibration.axis_map.invert)
            if calibration.gyro is not None:
                foreign = [s for s in calibration.gyro.slots if s not in p.gyro_slots]
                if foreign:
                    raise ValueError(f"calibration {calibration.id}: gyro zero for slot(s) {foreign}, which "
                                     f"are not gyro slots of profile {p.name} {list(p.gyro_slots)}")
                p = p.with_gyro_zero_for_slots(calibration.gyro.slots, calibration.gyro.zero)
        self.profile = p  # the profile with the calibration's gyro wiring and zero levels
        self._acc_slots = list(p.acc_slots)
        self._gyro_slots = list(p.gyro_slots)
        self._analog = p.kind == "analog"
        self._acc_zero, self._acc_per_g = np.array(p.acc_zero), np.array(p.acc_per_g)
        self._gyro_zero, self._gyro_per_dps = np.array(p.gyro_zero), np.array(p.gyro_per_dps)
        self._invert = np.array(p.gyro_invert, dtype=float)
        # Body axis and sign of each gyro channel: body[:, axis[i]] = sign[i] * rate[:, i].
        self._axis = [AXES.index(a[1]) for a in p.gyro_axes]
        self._sign = np.array([1.0 if a[0] == "+" else -1.0 for a in p.gyro_axes])
        self.has_z = 2 in self._axis
        accel = calibration.accel if calibration is not None else None
        self._offset = np.array(accel.offset_g) if accel else None
        self._matrix = np.array(accel.matrix) if accel else None

    @property
    def calibration_id(self) -> int:
        """calibration_id of the samples: the calibration's bus_id, 0 for the profile alone."""
        return self.calibration.bus_id if self.calibration is not None else 0

    def _raw(self, counts, slots) -> np.ndarray:
        """Raw readings of the given slots: volts (analog) or counts (digital), float."""
        c = np.asarray(counts)[..., slots].astype(float)
        if not self._analog:
            return c
        return c * self.profile.vref / self.profile.full_scale  # the seed's order of operations

    def acc_datasheet_g(self, counts) -> np.ndarray:
        """(n, 3) acceleration in g from the profile's values alone (no accel correction)."""
        return (self._raw(counts, self._acc_slots) - self._acc_zero) / self._acc_per_g

    def acc_g(self, counts) -> np.ndarray:
        """(n, 3) acceleration in g, with the calibration's correction matrix @ (r - offset) if any."""
        r = self.acc_datasheet_g(counts)
        if self._matrix is None:
            return r
        return (r - self._offset) @ self._matrix.T

    def gyro_raw(self, counts) -> np.ndarray:
        """(n, channels) gyro readings in raw units (V or counts), in profile.gyro_slots order."""
        return self._raw(counts, self._gyro_slots)

    def gyro_dps_per_slot(self, counts) -> np.ndarray:
        """(n, channels) rate of each gyro channel, deg/s: invert * (raw - zero) / per_dps.

        seed_2axis: columns RateAxz, RateAyz (the seed's formula 3).
        """
        return self._invert * (self.gyro_raw(counts) - self._gyro_zero) / self._gyro_per_dps

    def body_rates(self, counts) -> np.ndarray:
        """(n, 3) sensor-frame angular rate (wx, wy, wz), rad/s; an axis without a channel reads 0."""
        return self.body_from_slots(self.gyro_dps_per_slot(counts))

    def body_from_slots(self, rates_dps) -> np.ndarray:
        """Per-channel rates (n, channels) deg/s -> sensor-frame rates (n, 3) rad/s."""
        rates = np.asarray(rates_dps, dtype=float) * DEG
        body = np.zeros(rates.shape[:-1] + (3,))
        for i, axis in enumerate(self._axis):
            body[..., axis] = self._sign[i] * rates[..., i]
        return body + 0.0  # turns the -0.0 of a negated zero rate into 0.0

    def saturation_flags(self, counts) -> np.ndarray:
        """ACC_SATURATED / GYRO_SATURATED per sample (u32, n): a count at an end stop or a reading over range."""
        counts = np.asarray(counts)
        p = self.profile

        def flagged(slots, values, limit):
            hit = np.zeros(counts.shape[:-1], dtype=bool)
            if p.end_stops is not None:
                c = counts[..., slots]
                hit |= np.any((c <= p.end_stops[0]) | (c >= p.end_stops[1]), axis=-1)
            if limit is not None:
                hit |= np.any(np.abs(values) > limit, axis=-1)
            return hit

        acc = flagged(self._acc_slots, self.acc_datasheet_g(counts), p.range_g)
        gyro = flagged(self._gyro_slots, self.gyro_dps_per_slot(counts), p.range_dps)
        return (np.where(acc, messages.ACC_SATURATED, 0) | np.where(gyro, messages.GYRO_SATURATED, 0)).astype(np.uint32)

    def calibrate_batch(self, raw: np.ndarray, bias_rad_s=None, extra_flags: int = 0,
                        calibration_id: int | None = None) -> np.ndarray:
        """A RAW batch to a CALIBRATED batch (acc m/s², gyro rad/s, sensor frame).

        seq, t_sensor_ns, t_host_ns and the incoming flags (e.g. GAP) are copied; GYRO_Z_ABSENT
        (no z channel), saturation flags and extra_flags are added; bias_rad_s (3,) is subtracted
        from the gyro. calibration_id defaults to self.calibration_id.
        """
        out = messages.empty(messages.Kind.CALIBRATED, len(raw))
        for name in ("seq", "t_sensor_ns", "t_host_ns"):
            out[name] = raw[name]
        counts = raw["counts"]
        out["acc"] = self.acc_g(counts) * STANDARD_GRAVITY
        gyro = self.body_rates(counts)
        if bias_rad_s is not None:
            gyro = gyro - np.asarray(bias_rad_s, dtype=float)
            if not self.has_z:
                gyro[..., 2] = 0.0  # an absent axis stays 0 whatever the bias says
        out["gyro"] = gyro
        z_absent = 0 if self.has_z else messages.GYRO_Z_ABSENT
        out["flags"] = raw["flags"] | self.saturation_flags(counts) | np.uint32(z_absent | extra_flags)
        out["calibration_id"] = self.calibration_id if calibration_id is None else calibration_id
        return out


def finite_rows(calibrated: np.ndarray) -> np.ndarray:
    """Boolean mask (n,) of samples whose acc and gyro are all finite."""
    return np.isfinite(calibrated["acc"]).all(axis=1) & np.isfinite(calibrated["gyro"]).all(axis=1)


# -- older module-level names, kept for existing callers ----------------------------------------------
def acc_g(counts, profile: Profile) -> np.ndarray:
    """(n, 3) acceleration in g with the profile's values."""
    return Conversion(profile).acc_g(counts)


def gyro_volts(counts, profile: Profile) -> np.ndarray:
    """(n, channels) gyro readings in raw units (V for analog boards)."""
    return Conversion(profile).gyro_raw(counts)


def gyro_dps(counts, profile: Profile) -> np.ndarray:
    """(n, channels) rate per gyro channel, deg/s (seed_2axis: RateAxz, RateAyz)."""
    return Conversion(profile).gyro_dps_per_slot(counts)


def calibrate_batch(raw: np.ndarray, profile: Profile, calibration_id: int = 0, extra_flags: int = 0) -> np.ndarray:
    """A RAW batch to a CALIBRATED batch with the profile alone."""
    return Conversion(profile).calibrate_batch(raw, extra_flags=extra_flags, calibration_id=calibration_id)
