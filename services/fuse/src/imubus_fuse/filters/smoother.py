"""Offline smoothing: gravity averaged in the gyro's almost-inertial frame from both sides in time.

A causal filter estimates the gravity direction from the past alone; a recording analysed later
has the future too. Here, over a whole recording:
1. the gyro bias: inertial run forward, and backward in time (the gyro's sign reversed, each
   interval turned by the sample that covers it), averaged: the forward estimate is poor at the
   start, the backward one at the end;
2. the gyro, bias removed, integrated into q_g, the rotation from the sensor to a frame I that
   would be inertial if the gyro were perfect; the accelerometer turned into I;
3. in I gravity stands still and a linear acceleration integrates to a bounded velocity, so the
   accelerometer is low-passed there without lag: inertial's 2nd-order Butterworth of time
   constant tau_acc run forward in time and then backward (zero phase), over the trusted readings;
4. the inclination that turns that vector onto earth z (no yaw), after q_g: q, sensor to earth.
A zero-phase average follows a slow drift of I (what is left of the bias) exactly, where a causal
one lags it by its time constant. This is the structure of VQF's offline mode (Laidig & Seel 2023),
with inertial's bias estimate and variable sample intervals.
"""

import math
from dataclasses import dataclass

import numpy as np

from .base import Params, param, register
from .geometry import kernel, normalise4
from .inertial import Inertial
from .lowpass import butterworth, hold, lowpass
from .smoothing import OfflineFilter


@dataclass(frozen=True)
class SmootherParams(Params):
    """Time constant of the zero-phase low-pass, and the gyro's axes."""

    # 3 s, VQF's (and inertial's while accelerated): a translation's Δv is averaged over it, from both
    # sides, and a residual gyro bias has no lag to cause.
    tau_acc: float = param(3.0, unit="s", gt=0.0,
                           help="time constant of the Butterworth low-pass of the accelerometer in the almost-"
                                "inertial frame, run forward in time and then backward")
    gyro_z_absent: bool = param(False, help="the gyro has no Z axis (a GYRO_Z_ABSENT stream): gz is taken as 0 "
                                            "and no Z bias is estimated")


@kernel
def strapdown(gyro, bias, dt, zabs, q0, q):
    """q[i] = q[i-1] ⊗ exp((gyro[i] - bias[i])·dt[i]/2), q[0] = q0: the sensor's rotation to I."""
    q[0, :] = q0
    for i in range(1, len(dt)):
        wx, wy = gyro[i, 0] - bias[i, 0], gyro[i, 1] - bias[i, 1]
        wz = 0.0 if zabs else gyro[i, 2] - bias[i, 2]
        angle = math.sqrt(wx * wx + wy * wy + wz * wz) * dt[i]
        if angle < 1e-12:
            dw, dx, dy, dz = 1.0, wx * dt[i] / 2, wy * dt[i] / 2, wz * dt[i] / 2
        else:
            s = math.sin(angle / 2) * dt[i] / angle
            dw, dx, dy, dz = math.cos(angle / 2), wx * s, wy * s, wz * s
        w, x, y, z = q[i - 1, 0], q[i - 1, 1], q[i - 1, 2], q[i - 1, 3]
        normalise4(w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
                   w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw, q[i])


@kernel
def zero_phase(x, dt, tau):
    """x (m, k) low-passed in place, forward in time then backward, by inertial's Butterworth of time constant tau.

    Each pass starts at rest at its first sample; dt[i] is the interval before sample i.
    """
    m, k = x.shape
    coef = np.empty(5)
    z = np.empty((k, 4))
    for j in range(k):
        hold(z[j], x[0, j])
    for i in range(m):
        butterworth(tau, dt[max(i, 1)] if m > 1 else 1.0, coef)
        for j in range(k):
            x[i, j] = lowpass(z[j], x[i, j], coef)
    for j in range(k):
        hold(z[j], x[m - 1, j])
    for i in range(m - 1, -1, -1):
        butterworth(tau, dt[min(i + 1, m - 1)] if m > 1 else 1.0, coef)
        for j in range(k):
            x[i, j] = lowpass(z[j], x[i, j], coef)


def rotate(q, v):
    """R(q)·v for rows of unit quaternions q (m, 4) and vectors v (m, 3)."""
    w, x, y, z = q.T
    vx, vy, vz = v.T
    return np.column_stack([(1 - 2 * (y * y + z * z)) * vx + 2 * (x * y - w * z) * vy + 2 * (x * z + w * y) * vz,
                            2 * (x * y + w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z - w * x) * vz,
                            2 * (x * z - w * y) * vx + 2 * (y * z + w * x) * vy + (1 - 2 * (x * x + y * y)) * vz])


def multiply(a, b):
    """a ⊗ b for rows of quaternions (m, 4)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.column_stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


@register
class Smoother(OfflineFilter):
    """Offline only: the accelerometer low-passed in the almost-inertial frame from both sides in time.

    Assumes what inertial assumes (linear accelerations integrate to bounded velocity changes, a
    slowly drifting gyro bias), with the whole recording at hand. Choose it to analyse a recording
    after the fact: it is not causal, so the live service refuses it; imubus-fuse --input and
    imubus eval run it. A time jump or a restart begins a new segment, smoothed on its own.
    """

    name = "smoother"
    Params = SmootherParams

    def segment(self, gyro, acc, dt, acc_ok, gyro_ok):
        bias = self._bias_both_ways(gyro, acc, dt, acc_ok, gyro_ok)
        first = acc[0] / np.linalg.norm(acc[0])  # a segment begins with a trusted reading
        q_g = np.empty((len(dt), 4))
        strapdown(gyro, bias, dt, self.params.gyro_z_absent, _yaw_zero(first), q_g)
        # The trusted readings in I, averaged: weights w (0 for an untrusted reading) low-passed alike.
        ok = acc_ok.astype(float)[:, None]
        sums = np.ascontiguousarray(np.column_stack([rotate(q_g, acc) * ok, ok]))
        zero_phase(sums, dt, self.params.tau_acc)
        g = sums[:, 0:3] / sums[:, 3:4]
        e = g / np.linalg.norm(g, axis=1, keepdims=True)
        # The inclination taking e onto earth z, no yaw (VQF's accelerometer correction), then q = c ⊗ q_g.
        cw = np.sqrt(np.maximum((e[:, 2] + 1.0) / 2.0, 0.0))
        upright = cw > 1e-6
        safe = np.where(upright, cw, 1.0)
        c = np.where(upright[:, None], np.column_stack([cw, 0.5 * e[:, 1] / safe, -0.5 * e[:, 0] / safe,
                                                        np.zeros(len(e))]), [0.0, 1.0, 0.0, 0.0])
        q = multiply(c, q_g)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        w, x, y, z = q.T
        up = np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        return q, up, bias

    def _bias_both_ways(self, gyro, acc, dt, acc_ok, gyro_ok):
        """The gyro bias (m, 3) rad/s: inertial's estimate forward in time and backward, averaged."""
        params = [f"max_dt={self.params.max_dt!r}", f"gyro_z_absent={self.params.gyro_z_absent}"]
        forward = Inertial(Inertial.Params.from_strings(params)).run_batch(gyro, acc, dt, acc_ok, gyro_ok)
        # Backward, sample i follows i + 1 by dt[i + 1], over which the gyro read gyro[i + 1]: turned back.
        back_gyro = np.vstack([np.zeros((1, 3)), -gyro[:0:-1]])
        back_dt = np.concatenate([[0.0], dt[:0:-1]])
        back_ok = np.concatenate([[False], gyro_ok[:0:-1]])
        backward = Inertial(Inertial.Params.from_strings(params)).run_batch(back_gyro, acc[::-1], back_dt,
                                                                             acc_ok[::-1], back_ok)
        return (forward.bias - backward.bias[::-1]) / 2  # the backward pass saw the gyro's sign reversed


def _yaw_zero(u):
    """The yaw-zero sensor-to-earth rotation taking the unit up u onto earth z (w, x, y, z)."""
    roll, pitch = math.atan2(u[1], u[2]), math.atan2(-u[0], math.hypot(u[1], u[2]))
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    return np.array([cr * cp, sr * cp, cr * sp, -sr * sp])
