"""Frame conventions: "up" vectors, roll/pitch and w,x,y,z quaternions (sensor to earth, z up)."""

import numpy as np


def up_from_quat(q: np.ndarray) -> np.ndarray:
    """Earth's up direction in the sensor frame, R(q)ᵀ·[0, 0, 1], for w,x,y,z quaternions (..., 4)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    up = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], axis=-1)
    return up / np.linalg.norm(up, axis=-1, keepdims=True)


def roll_pitch_from_up(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (rad) of a sensor whose up direction is `up` (..., 3), Z-Y-X convention."""
    up = np.asarray(up, dtype=float)
    rx, ry, rz = up[..., 0], up[..., 1], up[..., 2]
    return np.arctan2(ry, rz), np.arctan2(-rx, np.hypot(ry, rz))


def quat_from_roll_pitch(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Sensor-to-earth w,x,y,z quaternion for the given roll and pitch (rad), yaw zero."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    return np.stack([cr * cp, sr * cp, cr * sp, -sr * sp], axis=-1)


def quat_from_up(up: np.ndarray) -> np.ndarray:
    """Sensor-to-earth quaternion (yaw zero) that maps the sensor vector `up` onto earth z."""
    return quat_from_roll_pitch(*roll_pitch_from_up(up))


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between vectors a and b (..., 3), robust near 0 and π."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))
