"""Raw counts to SI units with a board profile and an optional calibration, vectorised over batches.

Analog boards use the seed's formulas 2 and 3: R = (adc * Vref / (2^bits - 1) - Vzero) / Sensitivity;
digital boards R = (counts - zero) / counts_per_unit.
"""

import numpy as np
from imubus_contract import codec, messages
from imubus_contract.compiled import entry
from imubus_contract.units import DEG, STANDARD_GRAVITY

from .bias import STATES
from .bias_kernel import ASSESS, DONE
from .calibration import Calibration
from .kernel import MAX_CHANNELS, PARAMS, calibrate_payload, calibrate_rows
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
        self._channels = self._acc_slots + self._gyro_slots  # acc x, y, z, then the gyro channels
        self._analog = p.kind == "analog"
        n_gyro = len(self._gyro_slots)
        # Each channel's datasheet reading (g, deg/s): invert * (count * vref / full_scale - zero) / per_unit
        # (the seed's formulas 2 and 3, in its order of operations); digital: invert * (count - zero) / per_unit.
        self._vref, self._full_scale = (float(p.vref), float(p.full_scale)) if self._analog else (1.0, 1.0)
        self._zero = np.array(p.acc_zero + tuple(p.gyro_zero), dtype=float)
        self._per_unit = np.array(p.acc_per_g + tuple(p.gyro_per_dps), dtype=float)
        self._invert = np.concatenate([np.ones(3), np.array(p.gyro_invert, dtype=float)])
        # Saturation: a reading beyond the range, or a count at an end stop, flags its sensor.
        inf = np.inf
        self._limit = np.array([p.range_g or inf] * 3 + [p.range_dps or inf] * n_gyro)
        self._sensor_flag = np.array([messages.ACC_SATURATED] * 3 + [messages.GYRO_SATURATED] * n_gyro)
        self._stops = np.array(p.end_stops if p.end_stops is not None else (-np.inf, np.inf), dtype=float)
        # Readings -> sensor-frame SI (acc m/s², gyro rad/s): si = reading @ to_si + si_offset, with
        # the calibration's accel correction matrix @ (r - offset) folded in.
        accel = calibration.accel if calibration is not None else None
        self._offset = np.array(accel.offset_g, dtype=float) if accel else None
        self._matrix = np.array(accel.matrix, dtype=float) if accel else None
        acc_matrix = np.eye(3) if accel is None else self._matrix
        acc_offset = np.zeros(3) if accel is None else self._offset
        self._to_si = np.zeros((3 + n_gyro, 6))
        self._to_si[:3, :3] = acc_matrix.T * STANDARD_GRAVITY
        self._si_offset = np.zeros(6)  # adding it also turns a -0.0 (a negated zero) into 0.0
        self._si_offset[:3] = -(acc_offset @ acc_matrix.T) * STANDARD_GRAVITY
        # Body axis and sign of each gyro channel: body[:, axis[i]] = sign[i] * rate[:, i].
        self._axis = [AXES.index(a[1]) for a in p.gyro_axes]
        for i, (axis, a) in enumerate(zip(self._axis, p.gyro_axes)):
            self._to_si[3 + i, 3 + axis] = (1.0 if a[0] == "+" else -1.0) * DEG
        self.has_z = 2 in self._axis
        self._gyro_axes = np.array([1.0, 1.0, 1.0 if self.has_z else 0.0])  # a bias on an absent axis is not applied
        # The kernel's constants, one record made once, and its per-call arguments that do not change.
        self._params = _params(self)
        self._z_absent = 0 if self.has_z else messages.GYRO_Z_ABSENT
        self._live = None  # calibrate_payload's compiled entry for a live message (fill_and_track)
        self._no_bias = np.zeros(3)

    @property
    def calibration_id(self) -> int:
        """calibration_id of the samples: the calibration's bus_id, 0 for the profile alone."""
        return self.calibration.bus_id if self.calibration is not None else 0

    def readings(self, counts) -> np.ndarray:
        """(n, 3 + channels) datasheet readings: acc x, y, z in g (no accel correction), then each gyro
        channel's rate in deg/s (its invert applied), in profile.gyro_slots order."""
        return self._readings(np.asarray(counts)[..., self._channels])

    def _readings(self, channel_counts: np.ndarray) -> np.ndarray:
        return self._invert * ((channel_counts * self._vref / self._full_scale - self._zero) / self._per_unit)

    def acc_datasheet_g(self, counts) -> np.ndarray:
        """(n, 3) acceleration in g from the profile's values alone (no accel correction)."""
        return self.readings(counts)[..., :3]

    def acc_g(self, counts) -> np.ndarray:
        """(n, 3) acceleration in g, with the calibration's correction matrix @ (r - offset) if any."""
        r = self.acc_datasheet_g(counts)
        if self._matrix is None:
            return r
        return (r - self._offset) @ self._matrix.T

    def gyro_raw(self, counts) -> np.ndarray:
        """(n, channels) gyro readings in raw units (V or counts), in profile.gyro_slots order."""
        c = np.asarray(counts)[..., self._gyro_slots].astype(float)
        if not self._analog:
            return c
        return c * self.profile.vref / self.profile.full_scale  # the seed's order of operations

    def gyro_dps_per_slot(self, counts) -> np.ndarray:
        """(n, channels) rate of each gyro channel, deg/s: invert * (raw - zero) / per_dps.

        seed_2axis: columns RateAxz, RateAyz (the seed's formula 3).
        """
        return self.readings(counts)[..., 3:]

    def body_rates(self, counts) -> np.ndarray:
        """(n, 3) sensor-frame angular rate (wx, wy, wz), rad/s; an axis without a channel reads 0."""
        return self._si(self.readings(counts))[..., 3:]

    def body_from_slots(self, rates_dps) -> np.ndarray:
        """Per-channel rates (n, channels) deg/s -> sensor-frame rates (n, 3) rad/s."""
        rates = np.asarray(rates_dps, dtype=float)
        return rates @ self._to_si[3:, 3:] + 0.0  # + 0.0 turns the -0.0 of a negated zero rate into 0.0

    def _si(self, readings: np.ndarray) -> np.ndarray:
        """(n, 6) sensor-frame acc m/s² and gyro rad/s from the readings."""
        return readings @ self._to_si + self._si_offset

    def saturation_flags(self, counts) -> np.ndarray:
        """ACC_SATURATED / GYRO_SATURATED per sample (u32, n): a count at an end stop or a reading over range."""
        return self._saturation(np.asarray(counts)[..., self._channels], self.readings(counts))

    def _saturation(self, channel_counts: np.ndarray, readings: np.ndarray) -> np.ndarray:
        over = np.abs(readings) > self._limit
        stops = self.profile.end_stops
        if stops is not None:
            over |= (channel_counts <= stops[0]) | (channel_counts >= stops[1])
        return np.bitwise_or.reduce(over * self._sensor_flag, axis=-1).astype(np.uint32)

    def calibrate_batch(self, raw: np.ndarray, bias_rad_s=None, extra_flags: int = 0,
                        calibration_id: int | None = None) -> np.ndarray:
        """A RAW batch to a CALIBRATED batch (acc m/s², gyro rad/s, sensor frame).

        seq, t_sensor_ns, t_host_ns and the incoming flags (e.g. GAP) are copied; GYRO_Z_ABSENT
        (no z channel), saturation flags and extra_flags are added; bias_rad_s (3,) is subtracted
        from the gyro. calibration_id defaults to self.calibration_id.
        """
        return self.calibrate(raw, bias_rad_s, extra_flags, calibration_id)[0]

    def calibrate(self, raw: np.ndarray, bias_rad_s=None, extra_flags: int = 0,
                  calibration_id: int | None = None) -> tuple[np.ndarray, int]:
        """calibrate_batch(), and how many of its samples are not finite."""
        # One layout (contiguous, read-only, the RAW dtype), as a live payload's records are: the kernel is
        # compiled (and loaded) for that one only.
        raw = np.require(raw, dtype=messages.RAW, requirements=["C"]).view()
        raw.flags.writeable = False
        out = messages.empty(messages.Kind.CALIBRATED, len(raw))
        bias = self._no_bias if bias_rad_s is None else np.asarray(bias_rad_s, dtype=float) * self._gyro_axes
        params = self._params
        if calibration_id is not None:
            params = params.copy()
            params["calibration_id"] = calibration_id
        return out, calibrate_rows(params, self._z_absent | extra_flags, bias, raw, out)

    def fill(self, raw: np.ndarray, out: np.ndarray, extra_flags: int = 0) -> int:
        """calibrate() of the read-only RAW records of a payload (codec.view) into CALIBRATED records out, in
        place: the live path; how many samples are not finite."""
        return calibrate_rows(self._params, self._z_absent | extra_flags, self._no_bias, raw, out)

    def fill_and_track(self, raw_payload: bytes, payload: bytearray, extra_flags: int, tracker, seq):
        """fill() of a checked RAW payload's records into a CALIBRATED payload of as many (codec.new_payload), then
        tracker.correct() over them (a BiasTracker), in one compiled call for the most part: (how many samples
        are not finite, whether the one sample followed the stream whose SeqWatch.state is seq, the tracker's
        state (bias.STATES), None or what is left to do). With non-finite samples nothing is tracked: the caller drops
        them, then corrects what is left. What is left, a function to call before the tracker takes more, is the
        tracker's Python part (a rest window to assess) once every record is written: the payload can be sent
        first."""
        args = (self._params, self._z_absent | extra_flags, raw_payload, payload, *tracker.kernel_args, seq)
        if type(raw_payload) is bytes and type(payload) is bytearray:  # a live message: the types entry() is for
            if self._live is None:
                self._live = entry(calibrate_payload, *args)
            non_finite, i, why, followed, code = self._live(*args)
        else:
            non_finite, i, why, followed, code = calibrate_payload(*args)
        if non_finite or why == DONE:
            return non_finite, followed, STATES[code], None

        def rest():
            tracker.resume(codec.records(payload), i, why)

        if why == ASSESS and i == codec.count(payload) - 1:  # the last sample's gyro is corrected already
            return 0, followed, STATES[code], rest
        rest()  # a window to assess, or a buffer to grow, before the records that follow are written
        return 0, followed, tracker.state, None


def _params(c: Conversion) -> np.ndarray:
    """The kernel's PARAMS record of conversion c."""
    m = len(c._channels)
    if m > MAX_CHANNELS:
        raise ValueError(f"profile {c.profile.name}: {m} channels, a RAW record holds {MAX_CHANNELS}")
    p = np.zeros(1, dtype=PARAMS)
    p["m"], p["vref"], p["full_scale"], p["calibration_id"] = m, c._vref, c._full_scale, c.calibration_id
    p["channels"][0, :m] = c._channels
    for name in ("zero", "per_unit", "invert", "limit", "sensor_flag", "to_si"):
        p[name][0, :m] = getattr(c, "_" + name)
    p["stops"], p["si_offset"] = c._stops, c._si_offset
    return p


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
