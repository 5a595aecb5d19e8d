"""The simulated Acc_Gyro board: LIS331AL accelerometer, LPR550AL 2-axis gyro, 10-bit ADC.

The inverse of the seed's formulas 2 and 3: physical readings in, ADC counts out, with noise,
sensor full-scale clipping, quantisation and the ADC's end stops. The gyro's true zero-rate
voltages differ from the datasheet's 1.23 V, as on a real board, so a calibration that trusts
the datasheet is visibly off. Optional errors for calibration tests: an accelerometer that reads
scale·(M·true) + offset (M a small misalignment), a gyro zero that drifts linearly with time, and
gyro channels wired to swapped ADC inputs or with an inverted sign.
"""

from dataclasses import dataclass

import numpy as np

from imubus_contract import messages

from .motion import G0


@dataclass(frozen=True)
class BoardParams:
    """Electrical model of the board (volts, g, deg/s)."""

    vref_v: float = 3.3
    adc_bits: int = 10
    acc_zero_g_v: float = 1.65
    acc_sensitivity_v_per_g: float = 0.4785
    acc_range_g: float = 2.0  # LIS331AL full scale
    gyro_zero_rate_v: tuple[float, float] = (1.245, 1.218)  # true zero-rate output, XZ and YZ channels
    gyro_sensitivity_v_per_dps: float = 0.002
    gyro_invert: int = 1
    gyro_range_dps: float = 500.0  # LPR550AL full scale
    acc_noise_g: float = 0.005  # rms, per axis
    gyro_noise_dps: float = 0.2  # rms, per channel
    # The accelerometer reads diag(acc_scale)·acc_matrix·true + acc_offset_g (all in g, before noise).
    acc_offset_g: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    acc_matrix: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    gyro_drift_dps_per_min: float = 0.0  # both channels' zero rate moves by this much per minute of sensor time
    gyro_swap: bool = False  # the XZ channel on ADC input 4 and the YZ channel on input 3
    gyro_channel_invert: tuple[int, int] = (1, 1)  # extra sign of the XZ and YZ channels (a mounting flip)

    @property
    def adc_max(self) -> int:
        """Largest ADC count (2^bits - 1)."""
        return 2**self.adc_bits - 1


def misalignment_matrix(angle_deg: float, seed: int = 0) -> tuple[tuple[float, float, float], ...]:
    """A rotation by angle_deg about a seeded random axis, as the rows of a 3×3 matrix."""
    axis = np.random.default_rng(seed).standard_normal(3)
    axis /= np.linalg.norm(axis)
    a = np.radians(angle_deg)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    m = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k  # Rodrigues
    return tuple(tuple(float(v) for v in row) for row in m)


def rotate_to_sensor(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q)ᵀ·v: an earth-frame vector (..., 3) seen in the sensor frame, for w,x,y,z quaternions (..., 4)."""
    q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    a, b, c = v[..., 0], v[..., 1], v[..., 2]
    # Written out component by component: np.cross costs more than the rest of a small batch.
    return np.stack([
        (1 - 2 * (y * y + z * z)) * a + 2 * (x * y + w * z) * b + 2 * (x * z - w * y) * c,
        2 * (x * y - w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z + w * x) * c,
        2 * (x * z + w * y) * a + 2 * (y * z - w * x) * b + (1 - 2 * (x * x + y * y)) * c,
    ], axis=-1)


def readings(q: np.ndarray, omega: np.ndarray, acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ideal sensor outputs: accelerometer (..., 3) in g and the seed's (RateAxz, RateAyz) (..., 2) in deg/s.

    q: sensor-to-earth w,x,y,z; omega: body rate, rad/s, sensor frame; acc: linear acceleration,
    m/s², earth frame. The accelerometer reads specific force: +1 g on the axis pointing up at rest.
    """
    acc_g = rotate_to_sensor(q, np.asarray(acc, dtype=float) / G0 + [0.0, 0.0, 1.0])
    omega_dps = np.degrees(np.asarray(omega, dtype=float))
    rates = np.stack([-omega_dps[..., 1], omega_dps[..., 0]], axis=-1)
    return acc_g, rates


class Board:
    """The board's analogue front end and ADC; `rng` None gives noise-free (still quantised) counts."""

    def __init__(self, params: BoardParams = BoardParams(), rng: np.random.Generator | None = None):
        self.params = params
        self.rng = rng

    def counts(self, acc_g: np.ndarray, rates_dps: np.ndarray,
               t_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """ADC counts (n, 6) int32 in RAW channel order, and per-sample flags (n,) uint32.

        acc_g: true specific force, g; rates_dps: true (RateAxz, RateAyz), deg/s; t_s: sensor time,
        s, which the gyro zero drift needs (None: no drift).
        """
        p = self.params
        acc_g = np.asarray(acc_g, dtype=float).reshape(-1, 3)
        rates_dps = np.asarray(rates_dps, dtype=float).reshape(-1, 2)
        acc_g = acc_g @ (np.asarray(p.acc_matrix, dtype=float).T * p.acc_scale) + p.acc_offset_g
        rates_dps = rates_dps * p.gyro_channel_invert
        if t_s is not None and p.gyro_drift_dps_per_min:
            rates_dps = rates_dps + (np.asarray(t_s, dtype=float).reshape(-1, 1) / 60.0) * p.gyro_drift_dps_per_min
        if self.rng is not None:
            # One (n, 5) draw per call: the noise sequence is the same however samples are batched.
            noise = self.rng.standard_normal((len(acc_g), 5))
            acc_g = acc_g + noise[:, :3] * p.acc_noise_g
            rates_dps = rates_dps + noise[:, 3:] * p.gyro_noise_dps
        acc_v = np.clip(acc_g, -p.acc_range_g, p.acc_range_g) * p.acc_sensitivity_v_per_g + p.acc_zero_g_v
        gyro_v = (np.clip(rates_dps, -p.gyro_range_dps, p.gyro_range_dps) * p.gyro_invert
                  * p.gyro_sensitivity_v_per_dps + np.asarray(p.gyro_zero_rate_v))
        if p.gyro_swap:
            gyro_v = gyro_v[:, ::-1]
        volts = np.concatenate([acc_v, gyro_v], axis=1)
        adc = np.clip(np.rint(volts * p.adc_max / p.vref_v), 0, p.adc_max).astype(np.int32)
        counts = np.zeros((len(adc), 6), dtype=np.int32)
        counts[:, :5] = adc
        # Flag only what the counts themselves show (the ADC's end stops), as any real source would.
        at_stop = (adc == 0) | (adc == p.adc_max)
        flags = np.full(len(adc), messages.GYRO_Z_ABSENT, dtype=np.uint32)
        flags[at_stop[:, :3].any(axis=1)] |= messages.ACC_SATURATED
        flags[at_stop[:, 3:].any(axis=1)] |= messages.GYRO_SATURATED
        return counts, flags
