"""Pelvis attitude terms that every observation contract uses, from a (w, x, y, z) quaternion."""

from __future__ import annotations

import numpy as np


def roll_pitch(quat: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) in rad of one quaternion, ZYX Euler convention."""
    w, x, y, z = quat
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return float(roll), float(pitch)


def projected_gravity(quat: np.ndarray) -> np.ndarray:
    """World gravity direction (0, 0, -1) expressed in the body frame: -R^T e_z."""
    w, x, y, z = quat
    return -np.array([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)])


def roll_pitch_gravity(quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`roll_pitch` and `projected_gravity` of [n, 4] quaternions: ([n, 2], [n, 3]); same operations.

    (Written into preallocated outputs, and the clip as maximum-then-minimum, the same values as
    np.clip without its Python-level dispatch: this runs every control step of every env.)"""
    w, x, y, z = quat.T
    xx_yy = 2.0 * (x * x + y * y)
    angles = np.empty((len(quat), 2))
    np.arctan2(2.0 * (w * x + y * z), 1.0 - xx_yy, out=angles[:, 0])
    np.arcsin(np.minimum(np.maximum(2.0 * (w * y - z * x), -1.0), 1.0), out=angles[:, 1])
    gravity = np.empty((len(quat), 3))
    gravity[:, 0] = 2.0 * (x * z - w * y)
    gravity[:, 1] = 2.0 * (y * z + w * x)
    gravity[:, 2] = 1.0 - xx_yy
    np.negative(gravity, out=gravity)
    return angles, gravity
