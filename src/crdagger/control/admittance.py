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

Why compiled, and plain-float algebra in Python: this runs 500 times per simulated second inside
every rollout. On 3-vectors and 3x3 matrices numpy's per-call overhead dominates, so the Python
step (:func:`_step_python`, the reference and the fallback) works on floats and nested lists, and
the compiled port of it (``crdagger._native``) takes about a twentieth of its time
(0.9 against 16 µs, benchmarks/bench_control.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from crdagger import native
from crdagger.control.so3 import log_so3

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
            # (<= 1e100: the step compares squares, which must not overflow)
            if not (math.isfinite(v) and 0 < v <= 1e100):
                raise ValueError(f"{name} must be a positive number up to 1e100, got {v}")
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


# The controller's state, one float64 array shared by both implementations of the step
# (the compiled one in src/crdagger/_native.c and :func:`_step_python`): offsets.
ST_P, ST_R, ST_V = 0, 3, 12  # position, rotation (row-major), body twist [v, w]
ST_PREF, ST_RREF, ST_HAVE = 18, 21, 30  # the previous reference, and whether there is one
ST_JOG, ST_K, ST_D, ST_IM = 31, 32, 38, 44  # jogging flag, K, D, 1/M
ST_LO, ST_HI = 50, 53  # workspace bounds
ST_LIMITS = 56  # max spring force, torque, speed, angular speed, wrench force, torque, jumps
ST_DT, ST_EQ2, ST_STEPS, ST_DIAG = 64, 65, 66, 67  # dt, law eq2, step count, fault norms²
ST_SIZE = 69

_FAULTS = {
    1: "non-finite external wrench",
    3: "non-finite reference wrench",
    4: "non-finite reference pose",
}  # codes 2 and 5 carry numbers (see _reason)


class AdmittanceController:
    """Stateful 500 Hz admittance law producing pose commands ``T_world_cmd``.

    Usage: ``reset(T_start)``, then per control period ``T_cmd = step(T_ref, wrench_ext,
    wrench_ref)``. On invalid input the controller *faults*: it holds the last safe pose,
    zeroes its velocity, records the reason in ``fault`` and keeps holding until ``reset``.
    It never returns a non-finite command.

    The step runs compiled (``crdagger._native``, built at install) where it was built, else
    in Python (:func:`_step_python`); both give the same bits (tests/control/test_native.py).
    The config's period, law, gains and limits are read once, here (``set_gains`` and
    ``set_jogging`` change the gains afterwards).
    """

    def __init__(self, config: AdmittanceConfig | None = None):
        self.config = config or AdmittanceConfig()
        c = self.config
        self._step = native.pick("adm_step", _step_python)
        st = self._st = np.zeros(ST_SIZE)
        st[ST_R : ST_R + 9] = np.eye(3).ravel()
        st[ST_RREF : ST_RREF + 9] = np.eye(3).ravel()
        st[ST_K : ST_K + 6] = c.stiffness
        st[ST_D : ST_D + 6] = c.damping
        st[ST_IM : ST_IM + 6] = 1.0 / c.inertia
        st[ST_LO : ST_LO + 3] = c.workspace_min_m
        st[ST_HI : ST_HI + 3] = c.workspace_max_m
        st[ST_LIMITS : ST_LIMITS + 8] = [
            c.max_spring_force_n,
            c.max_spring_torque_nm,
            c.max_speed_m_s,
            c.max_angular_speed_rad_s,
            c.max_wrench_force_n,
            c.max_wrench_torque_nm,
            c.max_reference_jump_m,
            c.max_reference_jump_rad,
        ]
        st[ST_DT] = c.dt_s
        st[ST_EQ2] = c.law == "eq2"
        self.jogging = False
        self.fault: str | None = None
        self._T_out = np.eye(4)
        self._zero6 = np.zeros(6)

    # -- state -------------------------------------------------------------------------------
    def reset(self, T_start: np.ndarray) -> None:
        T_start = np.asarray(T_start, dtype=float)
        if T_start.shape != (4, 4) or not np.all(np.isfinite(T_start)):
            raise ValueError("reset pose must be a finite (4, 4) transform")
        st = self._st
        st[ST_P : ST_P + 3] = T_start[:3, 3]
        st[ST_R : ST_R + 9] = T_start[:3, :3].ravel()
        st[ST_V : ST_V + 6] = 0.0
        st[ST_HAVE] = 0.0
        self.fault = None

    @property
    def pose(self) -> np.ndarray:
        """Current command pose ``(4, 4)`` (a copy)."""
        T = np.eye(4)
        T[:3, :3] = self._st[ST_R : ST_R + 9].reshape(3, 3)
        T[:3, 3] = self._st[ST_P : ST_P + 3]
        return T

    @property
    def twist(self) -> np.ndarray:
        """Current body twist ``(6,)`` [m/s, rad/s] in the tool frame (a copy)."""
        return self._st[ST_V : ST_V + 6].copy()

    def set_jogging(self, on: bool) -> None:
        """Free-jogging (take-over): K = 0 and low damping, so the human alone moves the tool."""
        self.jogging = bool(on)
        c, st = self.config, self._st
        st[ST_JOG] = self.jogging
        st[ST_K : ST_K + 6] = 0.0 if on else c.stiffness
        st[ST_D : ST_D + 6] = c.jog_damping if on else c.damping
        # The reference is ignored while jogging; restart its finite difference afterwards.
        st[ST_HAVE] = 0.0

    def set_gains(self, stiffness=None, damping=None) -> None:
        """Change K and/or D at run time (validated like the config)."""
        if stiffness is not None:
            k = _vec6(stiffness, "stiffness")
            if np.any(k < 0):
                raise ValueError(f"stiffness must be >= 0, got {k.tolist()}")
            self._st[ST_K : ST_K + 6] = k
        if damping is not None:
            d = _vec6(damping, "damping")
            if np.any(d <= 0):
                raise ValueError(f"damping must be > 0, got {d.tolist()}")
            self._st[ST_D : ST_D + 6] = d

    def _hold(self, reason: str) -> np.ndarray:
        if self.fault is None:
            self.fault = reason
        st = self._st
        st[ST_V : ST_V + 6] = 0.0
        self._T_out[:3, :3] = st[ST_R : ST_R + 9].reshape(3, 3)
        self._T_out[:3, 3] = st[ST_P : ST_P + 3]
        return self._T_out

    def _reason(self, code: int) -> str:
        a, b = math.sqrt(self._st[ST_DIAG]), math.sqrt(self._st[ST_DIAG + 1])
        if code == 2:
            return f"external wrench out of range (|f| {a:.1f} N, |tau| {b:.1f} N·m)"
        if code == 5:
            return f"reference jumped {1000 * a:.1f} mm / {math.degrees(b):.1f} deg in one step"
        return _FAULTS[code]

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
        wr = self._zero6 if wrench_ref is None else wrench_ref
        try:
            code = self._step(self._st, T_ref, wrench_ext, wr, self._T_out)
        except (BufferError, ValueError, TypeError):  # not contiguous float64 arrays
            code = self._step(self._st, *(_f64(x) for x in (T_ref, wrench_ext, wr)), self._T_out)
        if code > 0:
            return self._hold(self._reason(code))
        if code < 0:  # every 500 steps: keep R orthonormal against round-off drift
            u, _, vt_ = np.linalg.svd(self._st[ST_R : ST_R + 9].reshape(3, 3))
            R = u @ vt_
            self._st[ST_R : ST_R + 9] = R.ravel()
            self._T_out[:3, :3] = R
        return self._T_out


def _f64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def _step_python(st, T_ref, wrench_ext, wrench_ref, out) -> int:
    """One step of the law on the state array ``st``, writing the command into ``out``
    (4, 4); the reference the compiled ``adm_step`` is a port of, operation for operation.

    Returns 0, or -1 when R is due to be re-orthonormalised (every 500 steps), or a fault code
    (state unchanged; ``ST_DIAG`` holds the squared norms that codes 2 and 5 report)."""
    lim = st[ST_LIMITS : ST_LIMITS + 8].tolist()
    w = np.asarray(wrench_ext, dtype=float).ravel().tolist()
    f2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    t2 = w[3] * w[3] + w[4] * w[4] + w[5] * w[5]
    if not (math.isfinite(f2) and math.isfinite(t2)):
        return 1
    if f2 > lim[4] ** 2 or t2 > lim[5] ** 2:
        st[ST_DIAG : ST_DIAG + 2] = f2, t2
        return 2
    wr = np.asarray(wrench_ref, dtype=float).ravel().tolist()
    if not math.isfinite(
        wr[0] * wr[0]
        + wr[1] * wr[1]
        + wr[2] * wr[2]
        + wr[3] * wr[3]
        + wr[4] * wr[4]
        + wr[5] * wr[5]
    ):
        return 3
    w = [w[0] - wr[0], w[1] - wr[1], w[2] - wr[2], w[3] - wr[3], w[4] - wr[4], w[5] - wr[5]]
    T = np.asarray(T_ref, dtype=float).tolist()
    r0, r1, r2 = T[0], T[1], T[2]
    if not math.isfinite(sum(r0) + sum(r1) + sum(r2)):
        return 4
    p_ref = [r0[3], r1[3], r2[3]]
    R_ref = [r0[:3], r1[:3], r2[:3]]

    s = st.tolist()
    p, v = s[ST_P : ST_P + 3], s[ST_V : ST_V + 6]
    R = [s[ST_R : ST_R + 3], s[ST_R + 3 : ST_R + 6], s[ST_R + 6 : ST_R + 9]]
    K, D, iM = s[ST_K : ST_K + 6], s[ST_D : ST_D + 6], s[ST_IM : ST_IM + 6]
    dt = s[ST_DT]
    # Unrolled rather than comprehensions over range(6): the same float operations in the
    # same order as the compiled step.
    acc = [w[0] * iM[0], w[1] * iM[1], w[2] * iM[2], w[3] * iM[3], w[4] * iM[4], w[5] * iM[5]]
    if not s[ST_JOG]:
        # Spring in the tool frame: R^T (p_ref - p) and log(R^T R_ref).
        e = [p_ref[0] - p[0], p_ref[1] - p[1], p_ref[2] - p[2]]
        sp = _mtv(R, e)
        sf = [K[0] * sp[0], K[1] * sp[1], K[2] * sp[2]]
        er = _log(_mtm(R, R_ref))
        st_ = [K[3] * er[0], K[4] * er[1], K[5] * er[2]]
        fs = math.sqrt(sf[0] * sf[0] + sf[1] * sf[1] + sf[2] * sf[2])
        if fs > lim[0]:
            k = lim[0] / fs
            sf = [sf[0] * k, sf[1] * k, sf[2] * k]
        ts = math.sqrt(st_[0] * st_[0] + st_[1] * st_[1] + st_[2] * st_[2])
        if ts > lim[1]:
            k = lim[1] / ts
            st_ = [st_[0] * k, st_[1] * k, st_[2] * k]
        dv = [-v[0], -v[1], -v[2], -v[3], -v[4], -v[5]]
        if s[ST_HAVE]:
            pp = s[ST_PREF : ST_PREF + 3]
            Rp = [
                s[ST_RREF : ST_RREF + 3],
                s[ST_RREF + 3 : ST_RREF + 6],
                s[ST_RREF + 6 : ST_RREF + 9],
            ]
            dp = [p_ref[0] - pp[0], p_ref[1] - pp[1], p_ref[2] - pp[2]]
            dth = _log(_mtm(Rp, R_ref))
            dp2 = dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]
            dth2 = dth[0] * dth[0] + dth[1] * dth[1] + dth[2] * dth[2]
            if dp2 > lim[6] ** 2 or dth2 > lim[7] ** 2:
                st[ST_DIAG : ST_DIAG + 2] = dp2, dth2
                return 5
            if s[ST_EQ2]:
                # v_ref by finite difference, rotated from world (translation) and the
                # previous reference frame (rotation) into the current tool frame.
                vt = _mtv(R, dp)
                wt = _mtv(R, _mv(Rp, dth))
                idt = 1.0 / dt
                dv[0] += vt[0] * idt
                dv[1] += vt[1] * idt
                dv[2] += vt[2] * idt
                dv[3] += wt[0] * idt
                dv[4] += wt[1] * idt
                dv[5] += wt[2] * idt
        st[ST_PREF : ST_PREF + 3] = p_ref
        st[ST_RREF : ST_RREF + 9] = R_ref[0] + R_ref[1] + R_ref[2]
        st[ST_HAVE] = 1.0
        acc[0] += (sf[0] + D[0] * dv[0]) * iM[0]
        acc[1] += (sf[1] + D[1] * dv[1]) * iM[1]
        acc[2] += (sf[2] + D[2] * dv[2]) * iM[2]
        acc[3] += (st_[0] + D[3] * dv[3]) * iM[3]
        acc[4] += (st_[1] + D[4] * dv[4]) * iM[4]
        acc[5] += (st_[2] + D[5] * dv[5]) * iM[5]
    else:
        for i in range(6):
            acc[i] -= D[i] * v[i] * iM[i]

    v = [
        v[0] + acc[0] * dt,
        v[1] + acc[1] * dt,
        v[2] + acc[2] * dt,
        v[3] + acc[3] * dt,
        v[4] + acc[4] * dt,
        v[5] + acc[5] * dt,
    ]
    sp2 = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if sp2 > lim[2]:
        k = lim[2] / sp2
        v[0], v[1], v[2] = v[0] * k, v[1] * k, v[2] * k
    wn = math.sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5])
    if wn > lim[3]:
        k = lim[3] / wn
        v[3], v[4], v[5] = v[3] * k, v[4] * k, v[5] * k
    dpw = _mv(R, v)
    p = [p[0] + dpw[0] * dt, p[1] + dpw[1] * dt, p[2] + dpw[2] * dt]
    lo, hi = s[ST_LO : ST_LO + 3], s[ST_HI : ST_HI + 3]
    x, y, z = p
    if x < lo[0] or x > hi[0] or y < lo[1] or y > hi[1] or z < lo[2] or z > hi[2]:
        p = [min(max(p[i], lo[i]), hi[i]) for i in range(3)]
        v[0] = v[1] = v[2] = 0.0  # stop at the boundary rather than push through it
    R = _mm(R, _exp((v[3] * dt, v[4] * dt, v[5] * dt)))
    st[ST_P : ST_P + 3] = p
    st[ST_V : ST_V + 6] = v
    st[ST_R : ST_R + 9] = R[0] + R[1] + R[2]
    steps = s[ST_STEPS] + 1.0
    st[ST_STEPS] = steps
    r0, r1, r2 = R
    out[:3] = [  # one assignment of the 3x4 block (two slice assignments cost twice)
        [r0[0], r0[1], r0[2], p[0]],
        [r1[0], r1[1], r1[2], p[1]],
        [r2[0], r2[1], r2[2], p[2]],
    ]
    return -1 if steps % 500.0 == 0.0 else 0


# Small-matrix algebra on nested lists: the 500 Hz step is ~40 of these operations, and at this
# size plain floats are several times faster than numpy's per-call overhead (benchmarks/).
def _mv(A, x):
    return [
        A[0][0] * x[0] + A[0][1] * x[1] + A[0][2] * x[2],
        A[1][0] * x[0] + A[1][1] * x[1] + A[1][2] * x[2],
        A[2][0] * x[0] + A[2][1] * x[1] + A[2][2] * x[2],
    ]


def _mtv(A, x):
    return [
        A[0][0] * x[0] + A[1][0] * x[1] + A[2][0] * x[2],
        A[0][1] * x[0] + A[1][1] * x[1] + A[2][1] * x[2],
        A[0][2] * x[0] + A[1][2] * x[1] + A[2][2] * x[2],
    ]


def _mm(A, B):
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = B
    return [
        [
            a00 * b00 + a01 * b10 + a02 * b20,
            a00 * b01 + a01 * b11 + a02 * b21,
            a00 * b02 + a01 * b12 + a02 * b22,
        ],
        [
            a10 * b00 + a11 * b10 + a12 * b20,
            a10 * b01 + a11 * b11 + a12 * b21,
            a10 * b02 + a11 * b12 + a12 * b22,
        ],
        [
            a20 * b00 + a21 * b10 + a22 * b20,
            a20 * b01 + a21 * b11 + a22 * b21,
            a20 * b02 + a21 * b12 + a22 * b22,
        ],
    ]


def _mtm(A, B):
    """A^T B."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = B
    return [
        [
            a00 * b00 + a10 * b10 + a20 * b20,
            a00 * b01 + a10 * b11 + a20 * b21,
            a00 * b02 + a10 * b12 + a20 * b22,
        ],
        [
            a01 * b00 + a11 * b10 + a21 * b20,
            a01 * b01 + a11 * b11 + a21 * b21,
            a01 * b02 + a11 * b12 + a21 * b22,
        ],
        [
            a02 * b00 + a12 * b10 + a22 * b20,
            a02 * b01 + a12 * b11 + a22 * b21,
            a02 * b02 + a12 * b12 + a22 * b22,
        ],
    ]


def _mm4(A, B):
    """A @ B of 4x4 nested lists, each entry summed over k = 0..3 in order (the order of
    numpy's portable dgemm, so the same bits as the numpy products these replaced there)."""
    return [
        [Ai[0] * B[0][j] + Ai[1] * B[1][j] + Ai[2] * B[2][j] + Ai[3] * B[3][j] for j in range(4)]
        for Ai in A
    ]


def _log(R):
    """Rotation vector of a rotation given as nested lists (as :func:`log_so3`)."""
    vx, vy, vz = R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1]
    c = max(-1.0, min(1.0, 0.5 * (R[0][0] + R[1][1] + R[2][2] - 1.0)))
    s = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    th = math.atan2(s, c)
    if th < 1e-6:
        k = 0.5 + th * th / 12.0
    elif th < math.pi - 1e-4:
        k = th / (2.0 * s)
    else:
        return log_so3(np.array(R)).tolist()
    return [k * vx, k * vy, k * vz]


def _exp(w):
    x, y, z = w
    th2 = x * x + y * y + z * z
    if th2 < 1e-16:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return [
        [1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
        [a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z],
        [-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)],
    ]
