"""Allocation-light SO(3) exp/log for the 500 Hz loop.

scipy's ``Rotation`` costs ~10-20 µs a call, a sizeable share of the 2 ms control period, so the
controller uses these closed-form Rodrigues formulas instead (everything else uses scipy).
"""

from __future__ import annotations

import math

import numpy as np


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` [rad] -> rotation matrix ``(3, 3)``."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-16:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
            [a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z],
            [-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)],
        ]
    )


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` -> rotation vector ``(3,)`` [rad], valid up to and at pi."""
    r = R.tolist()
    vx, vy, vz = r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]
    c = max(-1.0, min(1.0, 0.5 * (r[0][0] + r[1][1] + r[2][2] - 1.0)))
    s = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    th = math.atan2(s, c)
    if th < 1e-6:
        k = 0.5 + th * th / 12.0
        return np.array([k * vx, k * vy, k * vz])
    if th < math.pi - 1e-4:
        k = th / (2.0 * s)
        return np.array([k * vx, k * vy, k * vz])
    # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
    B = (np.asarray(R) + np.eye(3)) / 2.0
    i = int(np.argmax(np.diag(B)))
    axis = B[i] / math.sqrt(max(B[i, i], 1e-12))
    if axis @ np.array([vx, vy, vz]) < 0:
        axis = -axis
    return th * axis / np.linalg.norm(axis)
