"""Time-indexed pose commands: the buffer the controller reads its reference from, and the
history that answers "what was commanded at ``t - Δt``" for the look-ahead delta (paper eq. 3).
"""

from __future__ import annotations

import bisect

import numpy as np

from crdagger import geometry, native
from crdagger.control.admittance import _mm, _mm4
from crdagger.control.so3 import exp_so3, log_so3


class TimedPoseBuffer:
    """Poses ``T_world_tool`` ``(4, 4)`` at strictly increasing times [s].

    ``at(t)`` interpolates linearly in position and geodesically in rotation, and clamps outside
    the stored range (a policy that stops sending commands holds its last pose). A bounded
    ``capacity`` keeps it a ring: the oldest entries are dropped first.

    The controller reads it every 2 ms and a segment spans a base step (100 ms), so ``at``
    keeps the segment it last read (:func:`pose_segment`) until the buffer changes.
    """

    def __init__(self, capacity: int = 4096):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._t: list[float] = []
        self._T: list[np.ndarray] = []
        self._version = 0  # bumped by every change: a cached segment of another version is stale
        self._seg_key: tuple[int, int] | None = None
        self._seg: np.ndarray | None = None
        self._segment_pose = native.pick("segment_pose", segment_pose_python)

    def __len__(self) -> int:
        return len(self._t)

    @property
    def times(self) -> np.ndarray:
        return np.asarray(self._t)

    def clear(self) -> None:
        """Drop every command (take-over mode clears the buffer at button-down)."""
        self._t.clear()
        self._T.clear()
        self._version += 1

    def append(self, t: float, T: np.ndarray) -> None:
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("a buffered pose must be a finite (4, 4) transform")
        if self._t and t <= self._t[-1]:
            raise ValueError(f"times must increase: {t} after {self._t[-1]}")
        self._t.append(float(t))
        self._T.append(T.copy())
        if len(self._t) > self.capacity:
            del self._t[0], self._T[0]
        self._version += 1

    def replace_from(self, times: np.ndarray, poses: np.ndarray) -> None:
        """Replace everything at or after ``times[0]`` with a new chunk (a base re-plan)."""
        times = np.asarray(times, dtype=float)
        poses = np.asarray(poses, dtype=float)
        if times.ndim != 1 or poses.shape != (len(times), 4, 4):
            raise ValueError(
                f"chunk shapes must be (N,) and (N, 4, 4), got {times.shape}, {poses.shape}"
            )
        k = bisect.bisect_left(self._t, float(times[0]))
        del self._t[k:], self._T[k:]
        self._version += 1
        for t, T in zip(times, poses, strict=True):
            self.append(float(t), T)

    def at(self, t: float) -> np.ndarray:
        """Interpolated pose at time ``t`` (a new array)."""
        if not self._t:
            raise LookupError("the pose buffer is empty")
        k = bisect.bisect_right(self._t, t)
        if k == 0:
            return self._T[0].copy()
        if k == len(self._t):
            return self._T[-1].copy()
        if self._seg_key != (self._version, k):
            self._seg = pose_segment(self._T[k - 1], self._T[k])
            self._seg_key = (self._version, k)
        t0, t1 = self._t[k - 1], self._t[k]
        out = np.empty((4, 4))
        self._segment_pose(self._seg, (t - t0) / (t1 - t0), out)
        return out


def pose_segment(T0: np.ndarray, T1: np.ndarray) -> np.ndarray:
    """What interpolating from ``T0`` to ``T1`` needs at every fraction, computed once per
    segment: ``(18,)`` = the start rotation (row-major), both positions and the rotation
    vector between the rotations."""
    R0 = T0[:3, :3]
    return np.concatenate(
        [R0.ravel(), T0[:3, 3], T1[:3, 3], log_so3(R0.T @ T1[:3, :3])], dtype=float
    )


def pose_on_segment(segment: np.ndarray, s: float) -> np.ndarray:
    """``(4, 4)`` pose a fraction ``s`` along a :func:`pose_segment` (a new array)."""
    out = np.empty((4, 4))
    native.pick("segment_pose", segment_pose_python)(segment, s, out)
    return out


def segment_pose_python(segment: np.ndarray, s: float, out: np.ndarray) -> None:
    """The Python reference of the compiled ``segment_pose`` (read every control tick by the
    buffer and the residual's frames): linear in position, ``R0 exp(s w)`` in rotation, into
    ``out``; plain floats, each product summed in order, as the compiled port."""
    g = segment.tolist()
    R0, p0, p1, w = g[0:9], g[9:12], g[12:15], g[15:18]
    R = _mm([R0[0:3], R0[3:6], R0[6:9]], exp_so3((s * w[0], s * w[1], s * w[2])).tolist())
    r = 1.0 - s
    out[:3] = [[*R[i], r * p0[i] + s * p1[i]] for i in range(3)]
    out[3] = (0.0, 0.0, 0.0, 1.0)


def compose_python(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A @ B`` of 4x4 transforms, each entry summed over k = 0..3 in order (the
    Python reference of the compiled ``compose``; numpy's portable dgemm sums in this order)."""
    out[:] = _mm4(A.tolist(), B.tolist())


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """``(4, 4)`` pose a fraction ``s`` of the way from ``T0`` to ``T1``: linear in position,
    geodesic in rotation (a new array)."""
    return pose_on_segment(pose_segment(T0, T1), s)


def lookahead_delta(
    commanded: TimedPoseBuffer, t: float, T_measured: np.ndarray, lookahead_s: float
) -> np.ndarray:
    """Paper eq. 3 as the authors' code computes it: ``inv(T_cmd[t - Δt]) @ T_meas[t]``.

    ``lookahead_s`` is the estimated command-to-motion latency; 0 gives the naive delta that
    misreads a lagging robot as a correction (the intention misinterpretation).
    """
    if lookahead_s < 0:
        raise ValueError(f"lookahead_s must be >= 0, got {lookahead_s}")
    return geometry.relative(commanded.at(t - lookahead_s), T_measured)
