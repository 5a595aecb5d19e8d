"""Gyro axis mapping, the seed's procedure: which gyro slot moves when the device turns, and its sign.

Turning about Y changes Axz = atan2(Rx, Rz) and the seed's RateAxz must equal d(Axz)/dt; turning
about X changes Ayz = atan2(Ry, Rz) and RateAyz = d(Ayz)/dt. The slot that moves most during a
turn is that turn's channel; the sign of its correlation with the accelerometer's angle rate says
whether it must be inverted. Both signals are averaged over short bins first: differentiating a
per-sample accelerometer angle would amplify its noise far beyond the signal.
"""

from dataclasses import dataclass

import numpy as np

ABOUT = {"y": ("Axz", 0), "x": ("Ayz", 1)}  # turn axis -> (the angle it changes, its numerator axis)


@dataclass(frozen=True)
class Limits:
    """When a detection is refused."""

    min_correlation: float = 0.8  # |correlation| of the moving slot with the angle rate
    max_other_share: float = 0.2  # variance of the next slot relative to the moving one
    min_swing_deg: float = 15.0  # range of the angle over the turn
    max_cross_ratio: float = 0.5  # range of the other angle relative to this one
    bin_s: float = 0.05  # averaging bin, s


@dataclass(frozen=True)
class Detection:
    """The result for one turn (about 'y' or 'x')."""

    about: str
    angle: str  # 'Axz' or 'Ayz'
    slots: tuple[int, ...]  # candidate slots, in the order of the variances
    variance: tuple[float, ...]  # each candidate's rate variance, (deg/s)²
    slot: int  # the slot that moved most
    correlation: float  # signed correlation of that slot's rate with d(angle)/dt
    gain: float  # slope of that slot's rate against d(angle)/dt (1 when the datasheet sensitivity is right)
    swing_deg: float  # range of the angle over the turn
    cross_swing_deg: float  # range of the other angle
    problems: tuple[str, ...]

    @property
    def sign(self) -> int:
        """+1 if the slot's rate follows d(angle)/dt, -1 if it must be inverted."""
        return 1 if self.correlation >= 0 else -1

    @property
    def other_share(self) -> float:
        """Variance of the next-most-moving slot relative to this one."""
        return self.variance[1] / self.variance[0] if len(self.variance) > 1 and self.variance[0] > 0 else 0.0


def angle_deg(acc_g: np.ndarray, about: str) -> np.ndarray:
    """Axz (about 'y') or Ayz (about 'x') of each sample, degrees, unwrapped."""
    acc_g = np.asarray(acc_g, dtype=float)
    numerator = acc_g[:, ABOUT[about][1]]
    return np.degrees(np.unwrap(np.arctan2(numerator, acc_g[:, 2])))


def _bins(t: np.ndarray, values: np.ndarray, bin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Means of values (n, k) over consecutive bins of bin_s of time: (bin times (m,), means (m, k))."""
    index = np.floor((t - t[0]) / bin_s).astype(np.int64)
    _, start, count = np.unique(index, return_index=True, return_counts=True)
    sums = np.add.reduceat(values, start, axis=0)
    return np.add.reduceat(t, start) / count, sums / count[:, None]


def turn_range_deg(t_s, acc_g, about: str, bin_s: float = 0.05) -> float:
    """Range of Axz (about 'y') or Ayz (about 'x') over bin means, degrees (bins keep noise out of it)."""
    t = np.asarray(t_s, dtype=float)
    if len(t) == 0:
        return 0.0
    _, means = _bins(t, angle_deg(acc_g, about)[:, None], bin_s)
    return float(np.ptp(means[:, 0]))


def binned_rates(t_s, acc_g, gyro_dps, about: str, bin_s: float = 0.05):
    """(d(angle)/dt (m,), gyro (m, k)) deg/s at bin centres, by central differences of bin means."""
    t = np.asarray(t_s, dtype=float)
    gyro = np.asarray(gyro_dps, dtype=float).reshape(len(t), -1)
    tb, means = _bins(t, np.column_stack([angle_deg(acc_g, about), gyro]), bin_s)
    if len(tb) < 3:
        return np.empty(0), np.empty((0, gyro.shape[1]))
    rate = (means[2:, 0] - means[:-2, 0]) / (tb[2:] - tb[:-2])
    return rate, means[1:-1, 1:]


def detect(t_s, acc_g, gyro_dps, slots, about: str, limits: Limits = Limits()) -> Detection:
    """Which of `slots` (the columns of gyro_dps, raw per-slot rates in deg/s) turns about `about`."""
    if about not in ABOUT:
        raise ValueError(f"about must be 'y' or 'x', got {about!r}")
    t, acc_g = np.asarray(t_s, dtype=float), np.asarray(acc_g, dtype=float).reshape(-1, 3)
    ref, gyro = binned_rates(t, acc_g, gyro_dps, about, limits.bin_s)
    if len(ref) < 10:
        return Detection(about, ABOUT[about][0], tuple(slots), (0.0,) * len(slots), slots[0], 0.0, 0.0, 0.0, 0.0,
                         (f"too few samples to analyse the turn about {about.upper()} ({len(t)})",))
    swing, cross = (turn_range_deg(t, acc_g, axis, limits.bin_s) for axis in (about, "x" if about == "y" else "y"))
    problems = []
    # Axz and Ayz are meaningful only while Rz dominates: the seed's procedure starts level.
    level = float(np.median(acc_g[:, 2]) / max(np.median(np.linalg.norm(acc_g, axis=1)), 1e-9))
    if level < 0.5:
        tilt = np.degrees(np.arccos(np.clip(level, -1.0, 1.0)))
        problems.append(f"the device was not near level while turning (Z axis {tilt:.0f}° from vertical): "
                        f"start level, +Z up")
    variance = gyro.var(axis=0)
    order = np.argsort(variance)[::-1]
    k = int(order[0])
    g = gyro[:, k] - gyro[:, k].mean()
    r = ref - ref.mean()
    denominator = float(np.sqrt((g @ g) * (r @ r)))
    corr = float(g @ r) / denominator if denominator > 0 else 0.0
    gain = float(g @ r) / float(r @ r) if r @ r > 0 else 0.0
    det = Detection(about=about, angle=ABOUT[about][0], slots=tuple(int(slots[i]) for i in order),
                    variance=tuple(float(variance[i]) for i in order), slot=int(slots[k]), correlation=corr,
                    gain=gain, swing_deg=swing, cross_swing_deg=cross, problems=())
    name = det.angle
    if swing < limits.min_swing_deg:
        problems.append(f"{name} changed by only {swing:.1f}° (at least {limits.min_swing_deg:g}° needed): "
                        f"turn further about {about.upper()}")
    if cross > limits.max_cross_ratio * max(swing, 1e-9):
        problems.append(f"the turn was not about {about.upper()} alone: "
                        f"{'Ayz' if about == 'y' else 'Axz'} changed by {cross:.1f}°, {name} by {swing:.1f}°")
    if det.other_share > limits.max_other_share:
        problems.append(f"ambiguous: slots {det.slots[0]} and {det.slots[1]} moved alike (variance ratio "
                        f"{det.other_share:.2f} > {limits.max_other_share:g})")
    if abs(corr) < limits.min_correlation:
        problems.append(f"weak correlation {corr:+.2f} of slot {det.slot} with d({name})/dt "
                        f"(|r| ≥ {limits.min_correlation:g} needed)")
    return Detection(**{**det.__dict__, "problems": tuple(problems)})


@dataclass(frozen=True)
class AxisMapResult:
    """The wiring found: for seed_2axis roles (RateAxz, RateAyz); for 3axis roles (body x, body y)."""

    slots: tuple[int, ...]
    invert: tuple[int, ...]
    problems: tuple[str, ...]


def combine(about_y: Detection, about_x: Detection, gyro_kind: str) -> AxisMapResult:
    """The axis map from the two turns, with every problem of either and of the pair."""
    problems = list(about_y.problems) + list(about_x.problems)
    if about_y.slot == about_x.slot:
        problems.append(f"the same slot {about_y.slot} moved for both turns (about Y and about X)")
    if gyro_kind == "seed_2axis":
        # RateAxz = d(Axz)/dt and RateAyz = d(Ayz)/dt.
        slots, invert = (about_y.slot, about_x.slot), (about_y.sign, about_x.sign)
    elif gyro_kind == "3axis":
        # wx = d(Ayz)/dt and wy = -d(Axz)/dt (RateAxz = -wy).
        slots, invert = (about_x.slot, about_y.slot), (about_x.sign, -about_y.sign)
    else:
        raise ValueError(f"unknown gyro kind {gyro_kind!r}")
    return AxisMapResult(slots=slots, invert=invert, problems=tuple(problems))
