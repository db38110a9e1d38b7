"""SE(3) helpers shared by the controller, the simulator, the labels and the policies.

Conventions (the authors' code uses the same):
- a *pose7* is ``[x, y, z, qw, qx, qy, qz]`` (scalar-first unit quaternion);
- a *pose9* is ``[x, y, z, r11, r12, r13, r21, r22, r23]``: position and the first two
  **rows** of the rotation matrix (the 6-D continuous rotation representation);
- a *matrix* is a 4x4 homogeneous transform ``T_a_b`` mapping frame-b coordinates to frame a;
- a *wrench* is ``[fx, fy, fz, tx, ty, tz]`` in [N, N·m], expressed in a named frame.

Every function accepts leading batch dimensions (``(..., 4, 4)``, ``(..., 9)``, ``(..., 7)``).
Quaternion conversions use ``scipy.spatial.transform.Rotation``; the 500 Hz controller has its
own allocation-free Rodrigues formulas in :mod:`crdagger.control.so3`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "adjoint",
    "identity",
    "invert",
    "make_pose",
    "matrix_to_pose7",
    "matrix_to_pose9",
    "pose7_to_matrix",
    "pose9_to_matrix",
    "relative",
    "rotation_6d_to_matrix",
    "transform_wrench",
]


def identity(batch_shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity transforms of shape ``(*batch_shape, 4, 4)``."""
    return np.broadcast_to(np.eye(4), (*batch_shape, 4, 4)).copy()


def make_pose(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``(..., 3)`` position and ``(..., 3, 3)`` rotation -> ``(..., 4, 4)`` transform."""
    position = np.asarray(position, dtype=float)
    rotation = np.asarray(rotation, dtype=float)
    T = identity(position.shape[:-1])
    T[..., :3, :3] = rotation
    T[..., :3, 3] = position
    return T


def _check_last(x: np.ndarray, n: int, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (n,):
        raise ValueError(f"{what} must have last dimension {n}, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{what} contains NaN or inf")
    return x


def _check_matrix(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"a pose matrix must have shape (..., 4, 4), got {T.shape}")
    return T


def pose7_to_matrix(pose7: np.ndarray) -> np.ndarray:
    """``(..., 7)`` ``[x,y,z,qw,qx,qy,qz]`` -> ``(..., 4, 4)``. The quaternion is normalised."""
    pose7 = _check_last(pose7, 7, "pose7")
    quat = pose7[..., 3:]
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(norm < 1e-9):
        raise ValueError("pose7 has a zero quaternion")
    flat = (quat / norm).reshape(-1, 4)
    R = Rotation.from_quat(flat, scalar_first=True).as_matrix().reshape(*quat.shape[:-1], 3, 3)
    return make_pose(pose7[..., :3], R)


def matrix_to_pose7(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 7)`` with a scalar-first quaternion, ``qw >= 0``."""
    T = _check_matrix(T)
    R = T[..., :3, :3].reshape(-1, 3, 3)
    quat = Rotation.from_matrix(R).as_quat(scalar_first=True, canonical=True)
    return np.concatenate([T[..., :3, 3], quat.reshape(*T.shape[:-2], 4)], axis=-1)


def matrix_to_pose9(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 9)``: position + first two rows of R."""
    T = _check_matrix(T)
    rows = T[..., :2, :3].reshape(*T.shape[:-2], 6)
    return np.concatenate([T[..., :3, 3], rows], axis=-1)


def rotation_6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """``(..., 6)`` first two rows (not necessarily orthonormal) -> ``(..., 3, 3)`` rotation.

    Gram-Schmidt on the two rows, third row by the cross product, so any network output that
    is not degenerate maps to a valid rotation.
    """
    r6 = _check_last(r6, 6, "6-D rotation")
    a, b = r6[..., :3], r6[..., 3:]
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(na < 1e-9):
        raise ValueError("6-D rotation has a zero first row")
    x = a / na
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    if np.any(nb < 1e-9):
        raise ValueError("6-D rotation has parallel rows")
    y = b / nb
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-2)


def pose9_to_matrix(pose9: np.ndarray) -> np.ndarray:
    """``(..., 9)`` -> ``(..., 4, 4)`` (rotation re-orthonormalised)."""
    pose9 = _check_last(pose9, 9, "pose9")
    return make_pose(pose9[..., :3], rotation_6d_to_matrix(pose9[..., 3:]))


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)`` (uses R^T, not a general inverse)."""
    T = _check_matrix(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    p = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    return make_pose(p, R_t)


def relative(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``inv(T_a) @ T_b``: pose b expressed in frame a (the authors' delta convention)."""
    return invert(T_a) @ _check_matrix(T_b)


def _skew(p: np.ndarray) -> np.ndarray:
    S = np.zeros((*p.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -p[..., 2], p[..., 1]
    S[..., 1, 0], S[..., 1, 2] = p[..., 2], -p[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -p[..., 1], p[..., 0]
    return S


def adjoint(T_a_b: np.ndarray) -> np.ndarray:
    """6x6 adjoint of ``T_a_b`` acting on twists ordered ``[v, w]``.

    ``twist_a = Ad(T_a_b) @ twist_b``. Wrenches ordered ``[f, tau]`` transform with the
    transpose of the inverse: ``wrench_a = Ad(T_b_a).T @ wrench_b``.
    """
    T_a_b = _check_matrix(T_a_b)
    R, p = T_a_b[..., :3, :3], T_a_b[..., :3, 3]
    Ad = np.zeros((*T_a_b.shape[:-2], 6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., :3, 3:] = _skew(p) @ R
    return Ad


def transform_wrench(wrench_b: np.ndarray, T_a_b: np.ndarray) -> np.ndarray:
    """Express a wrench given in frame b (about b's origin) in frame a (about a's origin)."""
    wrench_b = _check_last(wrench_b, 6, "wrench")
    T_b_a = invert(T_a_b)
    return np.einsum("...ji,...j->...i", adjoint(T_b_a), wrench_b)
