"""The 2nd-order Butterworth low-pass of inertial and the smoother, for variable sample intervals."""

import math

from .geometry import kernel

SQRT2 = math.sqrt(2.0)


@kernel
def butterworth(tau, dt, coef):
    """2nd-order Butterworth low-pass of time constant tau (s) at interval dt: b0, b1, b2, a1, a2 (bilinear)."""
    fc = SQRT2 / (2.0 * math.pi * tau)  # Hz; VQF's choice: the step response settles like a first order of tau
    c = math.tan(math.pi * min(fc * dt, 0.49))  # a cut-off above Nyquist: almost no filtering
    d = c * c + SQRT2 * c + 1.0
    b0 = c * c / d
    coef[0], coef[1], coef[2] = b0, 2.0 * b0, b0
    coef[3], coef[4] = 2.0 * (c * c - 1.0) / d, (1.0 - SQRT2 * c + c * c) / d


@kernel
def lowpass(z, x, coef):
    """One sample x through the Butterworth whose states are z = x[n-1], x[n-2], y[n-1], y[n-2].

    Direct form I: its state does not depend on the coefficients, so a changing dt changes the
    filter, not its memory.
    """
    y = coef[0] * x + coef[1] * z[0] + coef[2] * z[1] - coef[3] * z[2] - coef[4] * z[3]
    z[1], z[0] = z[0], x
    z[3], z[2] = z[2], y
    return y


@kernel
def hold(z, x):
    """The Butterworth at rest at input x (its DC gain is 1)."""
    z[0] = z[1] = z[2] = z[3] = x
