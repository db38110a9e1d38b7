"""Building blocks of the scripted experts: min-jerk pose segments with human-like variation.

A demonstrator does not move at one speed along straight lines: each segment gets its own
duration (a random speed factor) and a smooth lateral "bump" that vanishes at both ends, so
precision points (hover over the axis, the fork tip at the gap) are hit exactly while the path in
between varies from demo to demo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crdagger.control.so3 import exp_so3, log_so3


def min_jerk(tau: float) -> float:
    """Min-jerk time scaling ``s(τ)`` on ``[0, 1]`` (zero velocity and acceleration at the ends)."""
    tau = min(max(tau, 0.0), 1.0)
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


@dataclass
class _Segment:
    t0: float
    t1: float
    p0: np.ndarray
    p1: np.ndarray
    R0: np.ndarray
    w: np.ndarray  # rotation vector from R0 to R1, in R0's frame
    bump: np.ndarray  # (3,) peak lateral offset [m] at mid-segment


class PoseTrajectory:
    """Piecewise min-jerk trajectory of TCP poses ``(4, 4)`` in world, built segment by segment.

    Position is interpolated linearly, rotation geodesically, both with the min-jerk profile;
    ``bump`` adds ``bump * sin(π τ)`` to the position (zero at the segment ends).
    """

    def __init__(self, T0: np.ndarray, t0: float = 0.0):
        self._segments: list[_Segment] = []
        self._T_end = np.array(T0, dtype=float)
        self._t_end = float(t0)
        self._out = np.eye(4)
        self._k = 0

    @property
    def end_time(self) -> float:
        return self._t_end

    @property
    def end_pose(self) -> np.ndarray:
        return self._T_end.copy()

    def add(self, T: np.ndarray, duration_s: float, bump_m: np.ndarray | None = None) -> float:
        """Append a segment to pose ``T`` lasting ``duration_s``; returns its end time."""
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        T = np.asarray(T, dtype=float)
        R0 = self._T_end[:3, :3].copy()
        seg = _Segment(
            t0=self._t_end,
            t1=self._t_end + duration_s,
            p0=self._T_end[:3, 3].copy(),
            p1=T[:3, 3].copy(),
            R0=R0,
            w=log_so3(R0.T @ T[:3, :3]),
            bump=np.zeros(3) if bump_m is None else np.asarray(bump_m, dtype=float),
        )
        self._segments.append(seg)
        self._T_end = T.copy()
        self._t_end = seg.t1
        return seg.t1

    def hold(self, duration_s: float) -> float:
        return self.add(self._T_end, duration_s)

    def at(self, t: float) -> np.ndarray:
        """Pose at time ``t`` ``(4, 4)`` (clamped to the ends; the array is reused)."""
        segs = self._segments
        out = self._out
        if not segs or t >= self._t_end:
            out[:] = self._T_end
            return out
        k = self._k if self._k < len(segs) and segs[self._k].t0 <= t else 0
        while k + 1 < len(segs) and t >= segs[k].t1:
            k += 1
        self._k = k
        s = segs[k]
        tau = (t - s.t0) / (s.t1 - s.t0)
        a = min_jerk(tau)
        out[:3, 3] = s.p0 + a * (s.p1 - s.p0) + math.sin(math.pi * min(max(tau, 0.0), 1.0)) * s.bump
        out[:3, :3] = s.R0 @ exp_so3(a * s.w)
        return out


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(p, R=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = p
    return T


def lateral_bump(
    rng: np.random.Generator, sigma_m: float, axis: np.ndarray | None = None
) -> np.ndarray:
    """A random bump ``(3,)``; with ``axis`` given, the component along it is removed."""
    b = rng.normal(0.0, sigma_m, 3)
    if axis is not None:
        a = np.asarray(axis, dtype=float)
        a = a / np.linalg.norm(a)
        b -= (b @ a) * a
    return b
