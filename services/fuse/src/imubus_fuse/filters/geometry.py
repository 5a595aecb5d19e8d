"""Compiled vector and quaternion maths shared by the kernels (w, x, y, z; sensor to earth, earth z up)."""

import math

import numba

# Every kernel function is compiled with this: cached across processes, and IEEE arithmetic (a division
# by zero gives inf or nan, which the driver's safety net catches, instead of raising mid-batch).
kernel = numba.njit(cache=True, error_model="numpy")

SMALL_ANGLE = 1e-4  # rad; below it the Rodrigues coefficients come from their series (error < 1e-18)


@kernel
def norm3(x, y, z):
    """|(x, y, z)| without overflow or underflow (as math.hypot)."""
    m = max(abs(x), abs(y), abs(z))
    if m == 0.0 or not math.isfinite(m):
        return m
    x, y, z = x / m, y / m, z / m
    return m * math.sqrt(x * x + y * y + z * z)


@kernel
def normalise3(v):
    """v (3,) ← v / |v|."""
    n = norm3(v[0], v[1], v[2])
    v[0], v[1], v[2] = v[0] / n, v[1] / n, v[2] / n


@kernel
def rotate(v, tx, ty, tz):
    """v (3,) turned in place by the rotation vector (tx, ty, tz), rad: Rodrigues' v + a·t × v + b·t × (t × v)."""
    theta2 = tx * tx + ty * ty + tz * tz
    theta = math.sqrt(theta2)
    if theta < SMALL_ANGLE:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0  # sin θ/θ and (1 - cos θ)/θ², by their series
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    cx, cy, cz = ty * v[2] - tz * v[1], tz * v[0] - tx * v[2], tx * v[1] - ty * v[0]  # t × v
    dx, dy, dz = ty * cz - tz * cy, tz * cx - tx * cz, tx * cy - ty * cx  # t × (t × v)
    v[0], v[1], v[2] = v[0] + a * cx + b * dx, v[1] + a * cy + b * dy, v[2] + a * cz + b * dz


@kernel
def quat_from_up(ux, uy, uz, q):
    """q (4,) = the yaw-zero sensor-to-earth rotation taking up onto earth z (as frames.quat_from_up)."""
    roll = math.atan2(uy, uz)
    pitch = math.atan2(-ux, math.hypot(uy, uz))
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    q[0], q[1], q[2], q[3] = cr * cp, sr * cp, cr * sp, -sr * sp


@kernel
def up_from_quat(q, up):
    """up (3,) = R(q)ᵀ·[0, 0, 1], normalised (as frames.up_from_quat)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
    n = math.hypot(math.hypot(ux, uy), uz)
    up[0], up[1], up[2] = ux / n, uy / n, uz / n


@kernel
def rotate_body(q, wx, wy, wz, dt):
    """q ← q ⊗ exp(ω·dt/2): the sensor turned by the body rate ω (rad/s) for dt s; renormalised."""
    angle = math.hypot(math.hypot(wx, wy), wz) * dt
    if angle < 1e-12:
        dw, dx, dy, dz = 1.0, wx * dt / 2, wy * dt / 2, wz * dt / 2
    else:
        s = math.sin(angle / 2) * dt / angle
        dw, dx, dy, dz = math.cos(angle / 2), wx * s, wy * s, wz * s
    w, x, y, z = q[0], q[1], q[2], q[3]
    nw = w * dw - x * dx - y * dy - z * dz
    nx = w * dx + x * dw + y * dz - z * dy
    ny = w * dy - x * dz + y * dw + z * dx
    nz = w * dz + x * dy - y * dx + z * dw
    normalise4(nw, nx, ny, nz, q)


@kernel
def normalise4(w, x, y, z, q):
    """q (4,) = (w, x, y, z) / norm."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n
