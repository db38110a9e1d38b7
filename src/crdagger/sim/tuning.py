"""Gain-tuning experiments a user runs before a real experiment, on the simulated arm.

- :func:`step_response`: a constant force (or torque) at the TCP in free space; the controller's
  command and the measured TCP against the ideal spring-mass-damper ``M x'' + D x' + K x = F``.
- :func:`tracking_error`: a fast contact-free reference; how far the measured TCP trails it
  under eq. 1 vs eq. 2, with and without look-ahead matching (paper eq. 3). This is the error
  that turns a small correction into a misread one (the paper's intention misinterpretation).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from crdagger.control import AdmittanceConfig, AdmittanceController, TimedPoseBuffer
from crdagger.control.so3 import log_so3
from crdagger.sim.robot import ServoConfig, SimRobot
from crdagger.sim.scene import SceneSpec, build_model

AXES = ("x", "y", "z", "rx", "ry", "rz")
START_POSE = np.array([[1.0, 0, 0, 0.0], [0, 1.0, 0, 0.0], [0, 0, 1.0, 0.35], [0, 0, 0, 1.0]])


def spring_mass_damper(
    mass: float, damping: float, stiffness: float, force: float, t: np.ndarray
) -> np.ndarray:
    """Closed-loop ideal ``x(t)`` of ``M x'' + D x' + K x = F`` from rest (solve_ivp, tight tol)."""
    sol = solve_ivp(
        lambda _t, y: [y[1], (force - damping * y[1] - stiffness * y[0]) / mass],
        (0.0, float(t[-1])),
        [0.0, 0.0],
        t_eval=t,
        rtol=1e-10,
        atol=1e-12,
        method="DOP853",
    )
    return sol.y[0]


def _axis_index(axis: str) -> int:
    if axis not in AXES:
        raise ValueError(f"unknown axis {axis!r}; choose one of {', '.join(AXES)}")
    return AXES.index(axis)


def _summary(t: np.ndarray, x: np.ndarray, target: float) -> dict:
    """Steady state (mean of the last 10%), overshoot [% of steady state], 2% settling time."""
    n = max(1, len(x) // 10)
    ss = float(np.mean(x[-n:]))
    peak = float(np.max(x) if target >= 0 else np.min(x))
    overshoot = 100.0 * max(0.0, (peak - ss) / ss) if abs(ss) > 0 else 0.0
    outside = np.nonzero(np.abs(x - ss) > 0.02 * abs(ss))[0]
    settling = float(t[outside[-1]]) if len(outside) else 0.0
    return {"steady_state": ss, "overshoot_pct": overshoot, "settling_time_s": settling}


@dataclass
class StepResponse:
    axis: str
    law: str
    magnitude: float
    """Applied force [N] or torque [N·m]."""
    unit: str
    t_s: np.ndarray
    commanded: np.ndarray
    """Controller command displacement along the axis [m or rad]."""
    measured: np.ndarray
    """Measured TCP displacement [m or rad]."""
    ideal: np.ndarray
    expected_deflection: float
    summary: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = asdict(self)
        for k in ("t_s", "commanded", "measured", "ideal"):
            d[k] = np.asarray(d[k]).tolist()
        return d


def step_response(
    axis: str = "x",
    magnitude: float = 5.0,
    duration_s: float = 1.5,
    law: str = "eq2",
    config: AdmittanceConfig | None = None,
    servo: ServoConfig | None = None,
) -> StepResponse:
    """Apply a constant wrench component at the TCP from t = 0 and record the response."""
    i = _axis_index(axis)
    if not np.isfinite(magnitude) or magnitude == 0:
        raise ValueError(f"magnitude must be a non-zero finite number, got {magnitude}")
    if duration_s <= 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    config = config or AdmittanceConfig(law=law)
    if config.law != law:
        config = AdmittanceConfig(**{**asdict(config), "law": law})
    K, D, M = config.stiffness[i], config.damping[i], config.inertia[i]
    if K <= 0:
        raise ValueError(f"stiffness on {axis} is {K}: a step response needs K > 0")
    robot = SimRobot(
        build_model(SceneSpec(timestep_s=config.dt_s)),
        servo=servo or ServoConfig(control_dt_s=config.dt_s),
    )
    robot.reset(START_POSE)
    ctrl = AdmittanceController(config)
    ctrl.reset(START_POSE)
    n = int(round(duration_s / config.dt_s))
    t = np.arange(1, n + 1) * config.dt_s
    cmd, meas = np.empty(n), np.empty(n)
    wrench = np.zeros(6)
    wrench[i] = magnitude
    R0 = START_POSE[:3, :3]
    for k in range(n):
        # The wrench is fixed in the TCP frame and applied about the TCP, re-expressed in world.
        T = robot.tcp_pose()
        w_world = np.concatenate((T[:3, :3] @ wrench[:3], T[:3, :3] @ wrench[3:]))
        robot.apply_human_wrench(w_world, about_world=T[:3, 3])
        T_cmd = ctrl.step(START_POSE, robot.wrist_wrench())
        robot.command(T_cmd)
        robot.step()
        for out, pose in ((cmd, T_cmd), (meas, robot.tcp_pose())):
            if i < 3:
                out[k] = (R0.T @ (pose[:3, 3] - START_POSE[:3, 3]))[i]
            else:
                out[k] = log_so3(R0.T @ pose[:3, :3])[i - 3]
    ideal = spring_mass_damper(M, D, K, magnitude, t)
    res = StepResponse(
        axis=axis,
        law=law,
        magnitude=float(magnitude),
        unit="N" if i < 3 else "N·m",
        t_s=t,
        commanded=cmd,
        measured=meas,
        ideal=ideal,
        expected_deflection=float(magnitude / K),
    )
    res.summary = {
        "expected_deflection": res.expected_deflection,
        "commanded": _summary(t, cmd, magnitude),
        "measured": _summary(t, meas, magnitude),
        "ideal": _summary(t, ideal, magnitude),
        "rms_commanded_vs_ideal": float(np.sqrt(np.mean((cmd - ideal) ** 2))),
        "rms_measured_vs_ideal": float(np.sqrt(np.mean((meas - ideal) ** 2))),
        "stiffness": float(K),
        "damping": float(D),
        "inertia": float(M),
        "damping_ratio": float(D / (2 * np.sqrt(K * M))),
    }
    return res


def min_jerk_reference(
    t: np.ndarray, start: np.ndarray, stroke_m: float, move_s: float, pause_s: float
) -> np.ndarray:
    """Back-and-forth minimum-jerk moves of ``stroke_m`` along x: ``(N, 4, 4)`` reference."""
    period = 2 * (move_s + pause_s)
    ph = np.mod(t, period)
    x = np.empty_like(t)
    for k, p in enumerate(ph):
        if p < move_s:
            s = p / move_s
            x[k] = stroke_m * (10 * s**3 - 15 * s**4 + 6 * s**5)
        elif p < move_s + pause_s:
            x[k] = stroke_m
        elif p < 2 * move_s + pause_s:
            s = (p - move_s - pause_s) / move_s
            x[k] = stroke_m * (1 - (10 * s**3 - 15 * s**4 + 6 * s**5))
        else:
            x[k] = 0.0
    T = np.broadcast_to(start, (len(t), 4, 4)).copy()
    T[:, 0, 3] += x
    return T


@dataclass
class TrackingRow:
    law: str
    lookahead_s: float
    max_error_mm: float
    rms_error_mm: float


def tracking_error(
    stroke_m: float = 0.2,
    move_s: float = 1.0,
    pause_s: float = 0.3,
    cycles: int = 2,
    lookahead_s: float | None = None,
    config: AdmittanceConfig | None = None,
    servo: ServoConfig | None = None,
) -> tuple[list[TrackingRow], dict]:
    """Tracking error of the measured TCP against the reference for eq. 1/eq. 2 × look-ahead
    off/on. ``lookahead_s`` defaults to the servo's latency + lag (the hardware-latency
    estimate the paper sets Δt from). Returns the rows and the time series of each run."""
    servo = servo or ServoConfig()
    if lookahead_s is None:
        lookahead_s = servo.latency_s + servo.lag_s
    if lookahead_s < 0:
        raise ValueError(f"lookahead_s must be >= 0, got {lookahead_s}")
    if stroke_m <= 0 or move_s <= 0 or pause_s < 0 or cycles < 1:
        raise ValueError("need stroke_m > 0, move_s > 0, pause_s >= 0, cycles >= 1")
    base = config or AdmittanceConfig()
    dt = base.dt_s
    n = int(round(cycles * 2 * (move_s + pause_s) / dt))
    t = np.arange(n) * dt
    ref = min_jerk_reference(t, START_POSE, stroke_m, move_s, pause_s)
    peak_speed = 1.875 * stroke_m / move_s
    rows, series = [], {"t_s": t, "reference_x": ref[:, 0, 3], "peak_speed_m_s": peak_speed}
    for law in ("eq1", "eq2"):
        cfg = AdmittanceConfig(**{**asdict(base), "law": law})
        robot = SimRobot(build_model(SceneSpec(timestep_s=dt)), servo=servo)
        robot.reset(START_POSE)
        ctrl = AdmittanceController(cfg)
        ctrl.reset(START_POSE)
        history = TimedPoseBuffer(capacity=n + 1)
        meas = np.empty((n, 3))
        for k in range(n):
            history.append(t[k], ref[k])
            robot.command(ctrl.step(ref[k], robot.wrist_wrench()))
            robot.step()
            meas[k] = robot.tcp_pose()[:3, 3]
        series[f"measured_x_{law}"] = meas[:, 0]
        # The measured pose reached after step k belongs to time t[k] + dt.
        t_meas = t + dt
        for la in (0.0, lookahead_s):
            matched = np.array([history.at(tm - la)[:3, 3] for tm in t_meas])
            err = np.linalg.norm(meas - matched, axis=1) * 1000.0
            rows.append(
                TrackingRow(law, float(la), float(err.max()), float(np.sqrt(np.mean(err**2))))
            )
    return rows, series
