"""6-D Cartesian admittance control (paper eq. 1 and eq. 2), integrated at 500 Hz.

In the tool (body) frame, per axis::

    M a = K (q_ref - q) + D (v_ref - v) + (F_ext - F_ref)       (eq. 2; eq. 1 has v_ref = 0)

``F_ext`` is the external wrench on the tool (contact + human, gravity compensated) and
``F_ref`` the target wrench the tool should feel (the residual policy's wrench output): at rest
against a rigid surface the tool presses with ``F_ref`` on it; in free space it moves by
``-F_ref / K`` (the authors' "virtual target offset"). The output is a pose *command* that a
position-controlled, non-back-drivable robot then tracks.

Defaults. Stiffness and inertia follow the authors' configs (1000 N/m, 70 N·m/rad; 0.6 kg).
Their listed damping (5 N·s/m) would leave this mass-spring at a damping ratio of ~0.1 if read
as absolute, so we use near-critical absolute damping (50 N·s/m, 5 N·m·s/rad, with a rotational
inertia of 0.05 kg·m²) — the values the project's prototypes ran with (DESIGN.md §8). Free
jogging (take-over) keeps the authors' run/jog damping ratio (~0.4).

Why hand-written numpy: this runs 500 times per simulated second inside every rollout; the step
is kept to a few dozen small-array operations with no scipy calls (see benchmarks/).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from crdagger.control.so3 import exp_so3, log_so3

Law = Literal["eq1", "eq2"]


def _vec6(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape == (1,):
        a = np.repeat(a, 6)
    if a.shape == (2,):
        a = np.repeat(a, 3)
    if a.shape != (6,):
        raise ValueError(f"{name} must be a scalar, (translation, rotation) or 6 values, got {x!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


@dataclass
class AdmittanceConfig:
    """Gains, limits and safety thresholds. Vectors are ``[x, y, z, rx, ry, rz]`` in the tool
    frame; a scalar or a (translation, rotation) pair is broadcast."""

    dt_s: float = 0.002
    law: Law = "eq2"
    stiffness: np.ndarray = field(default_factory=lambda: [1000.0] * 3 + [70.0] * 3)
    """K: [N/m] x3, [N·m/rad] x3. Must be >= 0."""
    damping: np.ndarray = field(default_factory=lambda: [50.0] * 3 + [5.0] * 3)
    """D: [N·s/m] x3, [N·m·s/rad] x3. Must be > 0."""
    inertia: np.ndarray = field(default_factory=lambda: [0.6] * 3 + [0.05] * 3)
    """M: [kg] x3, [kg·m²] x3. Must be > 0."""
    jog_damping: np.ndarray = field(default_factory=lambda: [20.0] * 3 + [2.0] * 3)
    """D while free-jogging (K = 0), for take-over corrections."""
    max_spring_force_n: float = 20.0
    max_spring_torque_nm: float = 8.0
    max_speed_m_s: float = 0.5
    max_angular_speed_rad_s: float = 2.0
    workspace_min_m: np.ndarray = field(default_factory=lambda: [-1.0, -1.0, 0.0])
    workspace_max_m: np.ndarray = field(default_factory=lambda: [1.0, 1.0, 1.5])
    max_wrench_force_n: float = 300.0
    """A sensed force above this is treated as a sensor fault (the controller holds)."""
    max_wrench_torque_nm: float = 30.0
    max_reference_jump_m: float = 0.02
    """A reference that moves more than this in one control step is refused (jump fault)."""
    max_reference_jump_rad: float = 0.2

    def __post_init__(self):
        if not (math.isfinite(self.dt_s) and 0 < self.dt_s <= 0.1):
            raise ValueError(f"dt_s must be in (0, 0.1], got {self.dt_s}")
        if self.law not in ("eq1", "eq2"):
            raise ValueError(f"law must be 'eq1' or 'eq2', got {self.law!r}")
        self.stiffness = _vec6(self.stiffness, "stiffness")
        self.damping = _vec6(self.damping, "damping")
        self.inertia = _vec6(self.inertia, "inertia")
        self.jog_damping = _vec6(self.jog_damping, "jog_damping")
        if np.any(self.stiffness < 0):
            raise ValueError(f"stiffness must be >= 0, got {self.stiffness.tolist()}")
        for name in ("damping", "inertia", "jog_damping"):
            if np.any(getattr(self, name) <= 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name).tolist()}")
        for name in (
            "max_spring_force_n",
            "max_spring_torque_nm",
            "max_speed_m_s",
            "max_angular_speed_rad_s",
            "max_wrench_force_n",
            "max_wrench_torque_nm",
            "max_reference_jump_m",
            "max_reference_jump_rad",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        self.workspace_min_m = np.asarray(self.workspace_min_m, dtype=float)
        self.workspace_max_m = np.asarray(self.workspace_max_m, dtype=float)
        if self.workspace_min_m.shape != (3,) or self.workspace_max_m.shape != (3,):
            raise ValueError("workspace bounds must be 3 values each")
        if np.any(self.workspace_min_m >= self.workspace_max_m):
            raise ValueError("workspace_min_m must be below workspace_max_m on every axis")
        # Explicit integration of a mass-spring-damper is stable only for a small enough step.
        wn = np.sqrt(self.stiffness / self.inertia)
        if np.any(wn * self.dt_s > 0.5) or np.any(self.damping / self.inertia * self.dt_s > 1.0):
            raise ValueError(
                "gains too stiff for dt_s: need sqrt(K/M)·dt <= 0.5 and D/M·dt <= 1 on every axis"
            )

    @property
    def critical_damping_ratio(self) -> np.ndarray:
        """ζ = D / (2 sqrt(K M)) per axis (inf where K = 0)."""
        with np.errstate(divide="ignore"):
            return self.damping / (2.0 * np.sqrt(self.stiffness * self.inertia))


class AdmittanceController:
    """Stateful 500 Hz admittance law producing pose commands ``T_world_cmd``.

    Usage: ``reset(T_start)``, then per control period ``T_cmd = step(T_ref, wrench_ext,
    wrench_ref)``. On invalid input the controller *faults*: it holds the last safe pose,
    zeroes its velocity, records the reason in ``fault`` and keeps holding until ``reset``.
    It never returns a non-finite command.
    """

    def __init__(self, config: AdmittanceConfig | None = None):
        self.config = config or AdmittanceConfig()
        c = self.config
        self._K = c.stiffness.copy()
        self._D = c.damping.copy()
        self._inv_M = 1.0 / c.inertia
        self.jogging = False
        self.fault: str | None = None
        self._p = np.zeros(3)
        self._R = np.eye(3)
        self._v = np.zeros(6)  # body twist [v, w]
        # The previous reference, for eq. 2's finite difference and the jump check.
        self._p_ref_prev = np.zeros(3)
        self._R_ref_prev = np.eye(3)
        self._have_ref_prev = False
        self._T_out = np.eye(4)
        self._spring = np.zeros(6)
        self._damp_v = np.zeros(6)
        self._steps = 0

    # -- state -------------------------------------------------------------------------------
    def reset(self, T_start: np.ndarray) -> None:
        T_start = np.asarray(T_start, dtype=float)
        if T_start.shape != (4, 4) or not np.all(np.isfinite(T_start)):
            raise ValueError("reset pose must be a finite (4, 4) transform")
        self._p = T_start[:3, 3].copy()
        self._R = T_start[:3, :3].copy()
        self._v[:] = 0.0
        self._have_ref_prev = False
        self.fault = None

    @property
    def pose(self) -> np.ndarray:
        """Current command pose ``(4, 4)`` (a copy)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self._R, self._p
        return T

    @property
    def twist(self) -> np.ndarray:
        """Current body twist ``(6,)`` [m/s, rad/s] in the tool frame (a copy)."""
        return self._v.copy()

    def set_jogging(self, on: bool) -> None:
        """Free-jogging (take-over): K = 0 and low damping, so the human alone moves the tool."""
        self.jogging = bool(on)
        c = self.config
        self._K = np.zeros(6) if on else c.stiffness.copy()
        self._D = c.jog_damping.copy() if on else c.damping.copy()
        # The reference is ignored while jogging; restart its finite difference afterwards.
        self._have_ref_prev = False

    def set_gains(self, stiffness=None, damping=None) -> None:
        """Change K and/or D at run time (validated like the config)."""
        if stiffness is not None:
            k = _vec6(stiffness, "stiffness")
            if np.any(k < 0):
                raise ValueError(f"stiffness must be >= 0, got {k.tolist()}")
            self._K = k
        if damping is not None:
            d = _vec6(damping, "damping")
            if np.any(d <= 0):
                raise ValueError(f"damping must be > 0, got {d.tolist()}")
            self._D = d

    def _hold(self, reason: str) -> np.ndarray:
        if self.fault is None:
            self.fault = reason
        self._v[:] = 0.0
        self._T_out[:3, :3], self._T_out[:3, 3] = self._R, self._p
        return self._T_out

    # -- the law -----------------------------------------------------------------------------
    def step(
        self,
        T_ref: np.ndarray,
        wrench_ext: np.ndarray,
        wrench_ref: np.ndarray | None = None,
    ) -> np.ndarray:
        """Advance one period.

        T_ref: ``(4, 4)`` reference pose in world. wrench_ext: ``(6,)`` [N, N·m] external wrench
        on the tool, tool frame. wrench_ref: ``(6,)`` target wrench, tool frame (None = 0).
        Returns the command pose ``(4, 4)``; the array is reused by the next call (copy to keep).
        """
        if self.fault is not None:
            return self._hold(self.fault)
        c = self.config
        f2 = float(wrench_ext[0] ** 2 + wrench_ext[1] ** 2 + wrench_ext[2] ** 2)
        t2 = float(wrench_ext[3] ** 2 + wrench_ext[4] ** 2 + wrench_ext[5] ** 2)
        if not (math.isfinite(f2) and math.isfinite(t2)):
            return self._hold("non-finite external wrench")
        if f2 > c.max_wrench_force_n**2 or t2 > c.max_wrench_torque_nm**2:
            return self._hold(
                f"external wrench out of range (|f| {math.sqrt(f2):.1f} N, |tau| {math.sqrt(t2):.1f} N·m)"
            )
        if wrench_ref is not None and not math.isfinite(float(wrench_ref @ wrench_ref)):
            return self._hold("non-finite reference wrench")
        p_ref = T_ref[:3, 3]
        R_ref = T_ref[:3, :3]
        if not math.isfinite(float(T_ref.sum())):
            return self._hold("non-finite reference pose")

        R, dt = self._R, c.dt_s
        Rt = R.T
        F = wrench_ext if wrench_ref is None else wrench_ext - wrench_ref
        acc = F * self._inv_M  # a fresh array, updated in place below
        K, D, v = self._K, self._D, self._v
        if not self.jogging:
            spring = self._spring
            spring[:3] = K[:3] * (Rt @ (p_ref - self._p))
            spring[3:] = K[3:] * log_so3(Rt @ R_ref)
            fs = math.sqrt(float(spring[:3] @ spring[:3]))
            if fs > c.max_spring_force_n:
                spring[:3] *= c.max_spring_force_n / fs
            ts = math.sqrt(float(spring[3:] @ spring[3:]))
            if ts > c.max_spring_torque_nm:
                spring[3:] *= c.max_spring_torque_nm / ts
            damp_v = self._damp_v
            np.negative(v, out=damp_v)
            if self._have_ref_prev:
                dp = p_ref - self._p_ref_prev
                dth = log_so3(self._R_ref_prev.T @ R_ref)
                if float(dp @ dp) > c.max_reference_jump_m**2 or float(dth @ dth) > c.max_reference_jump_rad**2:
                    return self._hold(
                        f"reference jumped {1000 * math.sqrt(float(dp @ dp)):.1f} mm / "
                        f"{math.degrees(math.sqrt(float(dth @ dth))):.1f} deg in one step"
                    )
                if c.law == "eq2":
                    # v_ref by finite difference, rotated from world (translation) and the
                    # previous reference frame (rotation) into the current tool frame.
                    damp_v[:3] += Rt @ dp / dt
                    damp_v[3:] += Rt @ (self._R_ref_prev @ dth) / dt
            self._p_ref_prev[:] = p_ref
            self._R_ref_prev[:] = R_ref
            self._have_ref_prev = True
            spring += D * damp_v
            spring *= self._inv_M
            acc += spring
        else:
            acc -= D * v * self._inv_M

        v += acc * dt
        sp = math.sqrt(float(v[:3] @ v[:3]))
        if sp > c.max_speed_m_s:
            v[:3] *= c.max_speed_m_s / sp
        wn = math.sqrt(float(v[3:] @ v[3:]))
        if wn > c.max_angular_speed_rad_s:
            v[3:] *= c.max_angular_speed_rad_s / wn
        p = self._p + R @ v[:3] * dt
        lo, hi = c.workspace_min_m, c.workspace_max_m
        if (p < lo).any() or (p > hi).any():
            p = np.clip(p, lo, hi)
            v[:3] = 0.0  # stop at the boundary rather than push through it
        self._p = p
        self._R = R @ exp_so3(v[3:] * dt)
        self._steps += 1
        if self._steps % 500 == 0:  # keep R orthonormal against round-off drift
            u, _, vt = np.linalg.svd(self._R)
            self._R = u @ vt
        out = self._T_out
        out[:3, :3], out[:3, 3] = self._R, self._p
        return out
