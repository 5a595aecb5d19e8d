"""Scripted, repeating motion with exact attitude, body rates (rad/s) and linear acceleration (m/s²).

The attitude is q = qy(pitch) ⊗ qx(roll) ⊗ qd(tilt) (sensor to earth, earth z up, yaw zero), where
qd turns about the sensor's diagonal d = (1, 1, 0)/√2; with tilt zero, roll and pitch are exactly
those of imubus_contract.frames. Each angle follows min-jerk segments between keyframes (zero rate
and zero angular acceleration at every keyframe), so rates are finite and exact. Only one angle
moves at a time and only while the others are zero, so the body rate has no z component: the
board's two gyro channels see the whole rotation. Linear acceleration comes in shaking episodes:
sines under a raised-cosine envelope.

Nominal script, one period of 60 s (a seed scales the angles by up to ±8 % and the shaking
amplitudes by up to ±20 %, frequencies by up to ±10 %):

     0 –  4 s  rest, level (the zero-rate measurement window)
     4 –  7 s  roll 0 → +120°
     7 –  9 s  rest at roll +120° (upside-down-ish: up = (0, 0.87, -0.5))
     9 – 15 s  roll +120° → -120°
    15 – 17 s  rest at roll -120°
    17 – 20 s  roll -120° → 0
    20 – 22 s  rest, level
    22 – 25 s  pitch 0 → +120°
    25 – 27 s  rest at pitch +120°
    27 – 33 s  pitch +120° → -120°
    33 – 35 s  rest at pitch -120°
    35 – 38 s  pitch -120° → 0
    38 – 40 s  rest, level
    40 – 43 s  combined X+Y: tilt 0 → +100° about the diagonal (1, 1, 0)/√2
    43 – 44 s  rest at tilt +100° (up = (-0.70, 0.70, -0.17))
    44 – 47 s  tilt back to level
    47 – 48 s  rest, level
    48 – 52 s  horizontal shaking, level: 2 Hz along earth (0.85, 0.53, 0), peak 9.4 m/s² (~0.96 g)
    52 – 53 s  rest, level
    53 – 57 s  vertical bouncing, 1.5 Hz, peak 5 m/s², while roll goes slowly 0 → +30° → 0
    57 – 58 s  rest, level
    58 – 59 s  fast pitch flick 0 → +60° → 0 (peak 225 deg/s)
    59 – 60 s  rest, level (runs into the next period's starting rest)

Peak rates of the slow rotations are 75 deg/s (at most 81 with a seed).

Two more scripts drive the guided calibrations; they are exact (a seed changes nothing), with no
shaking:

six-faces, period 50 s: each face down in turn, held 5 s, with 2.5 s transitions; a 180° turn
between opposite faces passes through level without stopping:

     0 –  5 s  +Z up (face Z- down), level        27.5 – 30 s  roll +180° → 0
     5 – 7.5   roll 0 → -90°                      30 – 32.5    pitch 0 → -90°
   7.5 – 12.5  -Y up                            32.5 – 37.5    +X up
  12.5 – 15    roll -90° → +90°                 37.5 – 40      pitch -90° → +90°
    15 – 20    +Y up                              40 – 45      -X up
    20 – 22.5  roll +90° → +180°                  45 – 47.5    pitch +90° → 0
  22.5 – 27.5  -Z up                            47.5 – 50      rest, level (into the next period)

axis-map, period 25 s: the seed's axis-mapping moves, each swing ±40° (peak rate 100 deg/s):

     0 –  4 s  rest, level
     4 – 10.5  pitch (about Y) 0 → +40° → -40° → +40° → -40° → 0
  10.5 – 14.5  rest, level
  14.5 – 21    roll (about X), the same swings
    21 – 25    rest, level
"""

from dataclasses import dataclass

import numpy as np
from imubus_contract.units import STANDARD_GRAVITY as G0

PERIOD_S = 60.0
SCRIPTS = ("default", "six-faces", "axis-map")

# (time s, angle deg) keyframes; the first and last values agree so the script repeats smoothly.
_ROLL = [(0, 0), (4, 0), (7, 120), (9, 120), (15, -120), (17, -120), (20, 0), (53, 0), (55, 30), (57, 0),
         (60, 0)]
_PITCH = [(0, 0), (22, 0), (25, 120), (27, 120), (33, -120), (35, -120), (38, 0), (58, 0), (58.5, 60),
          (59, 0), (60, 0)]
_TILT = [(0, 0), (40, 0), (43, 100), (44, 100), (47, 0), (60, 0)]
_DIAGONAL = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
# (start s, end s, frequency Hz, peak acceleration m/s² in the earth frame)
_SHAKES = [(48, 52, 2.0, (8.0, 5.0, 0.0)), (53, 57, 1.5, (0.0, 0.0, 5.0))]

_SIX_FACES_ROLL = [(0, 0), (5, 0), (7.5, -90), (12.5, -90), (15, 90), (20, 90), (22.5, 180), (27.5, 180),
                   (30, 0), (50, 0)]
_SIX_FACES_PITCH = [(0, 0), (30, 0), (32.5, -90), (37.5, -90), (40, 90), (45, 90), (47.5, 0), (50, 0)]
_SWINGS = [(0, 0), (1, 40), (2.5, -40), (4, 40), (5.5, -40), (6.5, 0)]  # (s from the start, deg)
_AXIS_MAP_PITCH = [(0, 0)] + [(4 + t, a) for t, a in _SWINGS] + [(25, 0)]
_AXIS_MAP_ROLL = [(0, 0)] + [(14.5 + t, a) for t, a in _SWINGS] + [(25, 0)]
# script: (period s, roll, pitch, tilt keyframes, shakes)
_SCRIPTS = {
    "default": (PERIOD_S, _ROLL, _PITCH, _TILT, _SHAKES),
    "six-faces": (50.0, _SIX_FACES_ROLL, _SIX_FACES_PITCH, [(0, 0), (50, 0)], []),
    "axis-map": (25.0, _AXIS_MAP_ROLL, _AXIS_MAP_PITCH, [(0, 0), (25, 0)], []),
}


@dataclass(frozen=True)
class MotionState:
    """True motion at a set of times: q (n, 4) w,x,y,z; omega (n, 3) rad/s sensor frame; acc (n, 3) m/s² earth."""

    q: np.ndarray
    omega: np.ndarray
    acc: np.ndarray


class _Track:
    """One angle (rad) through min-jerk segments between keyframes, with its exact rate (rad/s)."""

    def __init__(self, keyframes: list[tuple[float, float]]):
        self.t = np.array([k[0] for k in keyframes], dtype=float)
        self.v = np.radians([k[1] for k in keyframes])

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(self.t, u, side="right") - 1, 0, len(self.t) - 2)
        h = self.t[i + 1] - self.t[i]
        tau = np.clip((u - self.t[i]) / h, 0.0, 1.0)
        dv = self.v[i + 1] - self.v[i]
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        ds = 30 * tau**2 * (1 - tau) ** 2
        return self.v[i] + dv * s, dv * ds / h


class Motion:
    """A scripted motion (one of SCRIPTS), repeating every period_s; seed None is the nominal script.

    The seed varies only the default script: the calibration scripts' faces must stay exact.
    """

    def __init__(self, seed: int | None = None, script: str = "default"):
        if script not in _SCRIPTS:
            raise ValueError(f"unknown motion script {script!r}; known: {', '.join(SCRIPTS)}")
        self.script = script
        self.period_s, roll, pitch, tilt, shakes = _SCRIPTS[script]
        if seed is not None and script == "default":
            rng = np.random.default_rng(seed)
            roll, pitch, tilt = _scaled(roll, rng), _scaled(pitch, rng), _scaled(tilt, rng)
            shakes = [(t0, t1, f * rng.uniform(0.9, 1.1), tuple(np.multiply(amp, rng.uniform(0.8, 1.2))))
                      for t0, t1, f, amp in shakes]
        self._roll, self._pitch, self._tilt = _Track(roll), _Track(pitch), _Track(tilt)
        self._shakes = [(float(t0), float(t1), float(f), np.asarray(amp, dtype=float)) for t0, t1, f, amp in shakes]

    def at(self, t: np.ndarray | float) -> MotionState:
        """The true motion at times t (s, any shape; results gain a trailing axis)."""
        t = np.asarray(t, dtype=float)
        u = np.mod(t, self.period_s)
        roll, roll_rate = self._roll(u)
        pitch, pitch_rate = self._pitch(u)
        tilt, tilt_rate = self._tilt(u)
        cr, sr = np.cos(roll / 2), np.sin(roll / 2)
        cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
        q_rp = np.stack([cr * cp, sr * cp, cr * sp, -sr * sp], axis=-1)
        q_d = np.concatenate([np.cos(tilt / 2)[..., None], np.sin(tilt / 2)[..., None] * _DIAGONAL], axis=-1)
        q = _quat_mul(q_rp, q_d)
        # For a ⊗ b the body rate is R(b)ᵀ·ω_a + ω_b; qy ⊗ qx alone turns at roll_rate·x + R(qx)ᵀ·pitch_rate·y.
        omega_rp = np.stack([roll_rate, pitch_rate * np.cos(roll), -pitch_rate * np.sin(roll)], axis=-1)
        omega = _rotate_about(_DIAGONAL, -tilt, omega_rp) + tilt_rate[..., None] * _DIAGONAL
        acc = np.zeros(t.shape + (3,))
        for t0, t1, f, amp in self._shakes:
            inside = (u >= t0) & (u <= t1)
            envelope = np.sin(np.pi * (u - t0) / (t1 - t0)) ** 2
            wave = np.where(inside, envelope * np.sin(2 * np.pi * f * (u - t0)), 0.0)
            acc += wave[..., None] * amp
        return MotionState(q=q, omega=omega, acc=acc)


def _scaled(keyframes: list[tuple[float, float]], rng: np.random.Generator) -> list[tuple[float, float]]:
    """Scale each distinct angle of a track by one random factor, so rests stay rests and zeros zero."""
    factor = {a: rng.uniform(0.92, 1.08) for a in sorted({a for _, a in keyframes})}
    return [(t, a * factor[a]) for t, a in keyframes]


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of w,x,y,z quaternions (..., 4)."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    return np.concatenate([aw * bw - np.sum(av * bv, axis=-1, keepdims=True),
                           aw * bv + bw * av + _cross(av, bv)], axis=-1)


def _rotate_about(axis: np.ndarray, angle: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by angle (rad, ...) about the fixed unit axis (Rodrigues)."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c + _cross(axis, v) * s + axis * (v @ axis)[..., None] * (1 - c)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (np.cross's overhead dominates small batches)."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)

