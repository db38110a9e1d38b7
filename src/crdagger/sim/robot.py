"""The simulated robot: a position-controlled, non-back-drivable arm seen from its tool.

It implements the same small interface a real robot driver does (``Robot``): take a TCP pose
command every control period, report the measured TCP pose and twist, and read the wrist F/T
sensor. Everything between the command and the motion is what makes tracking error real:

    command --(latency: FIFO of N periods)--> first-order lag (time constant tau)
            --> six joint position servos (stiff, force-limited, velocity feed-forward)
            --> flange --> wrist F/T --> tool

Wrenches are returned as the *external* wrench acting on the tool, gravity compensated, in the
TCP frame about the TCP (the frame the admittance law uses): ``wrist`` = contact + human,
``handle`` = human alone (a second sensor in the handle, as on the real interface), so
``contact = wrist - handle``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from crdagger import geometry
from crdagger.control.so3 import exp_so3, log_so3
from crdagger.sim.scene import SERVO_JOINTS


class Robot(Protocol):
    """What the runtime needs from any robot, simulated or real."""

    dt_s: float

    @property
    def time_s(self) -> float: ...
    def command(self, T_world_tcp: np.ndarray) -> None: ...
    def step(self) -> None: ...
    def tcp_pose(self) -> np.ndarray: ...
    def tcp_twist(self) -> np.ndarray: ...
    def wrist_wrench(self) -> np.ndarray: ...


@dataclass
class ServoConfig:
    """How the simulated arm follows pose commands (a UR under servoL, roughly)."""

    latency_s: float = 0.008
    """Pure delay between a command and the servo starting to act on it (a few RTDE cycles)."""
    lag_s: float = 0.02
    """First-order tracking lag time constant after the delay (0 = none): the smoothing a UR's
    servoL look-ahead applies. With eq. 1 (D/K = 50 ms) this gives the paper's ~30 mm
    tracking error at 0.375 m/s (`crdagger control tracking-error`)."""
    control_dt_s: float = 0.002
    """Control period: commands arrive at this rate; physics may substep inside it."""

    def __post_init__(self):
        if not (0 <= self.latency_s <= 1.0):
            raise ValueError(f"latency_s must be in [0, 1], got {self.latency_s}")
        if not (0 <= self.lag_s <= 1.0):
            raise ValueError(f"lag_s must be in [0, 1], got {self.lag_s}")
        if not (0 < self.control_dt_s <= 0.02):
            raise ValueError(f"control_dt_s must be in (0, 0.02], got {self.control_dt_s}")


class SimRobot:
    """MuJoCo implementation of :class:`Robot` on a scene from :mod:`crdagger.sim.scene`."""

    def __init__(self, model, data=None, servo: ServoConfig | None = None):
        import mujoco

        self._mj = mujoco
        self.model = model
        self.data = data if data is not None else mujoco.MjData(model)
        self.servo = servo or ServoConfig()
        self.dt_s = self.servo.control_dt_s
        n_sub = self.dt_s / model.opt.timestep
        self.substeps = int(round(n_sub))
        if self.substeps < 1 or abs(n_sub - self.substeps) > 1e-6:
            raise ValueError(
                f"control period {self.dt_s} s must be a whole number of physics steps "
                f"({model.opt.timestep} s)"
            )
        m = model
        name2id = mujoco.mj_name2id
        ob = mujoco.mjtObj
        self._qadr = np.array([m.jnt_qposadr[name2id(m, ob.mjOBJ_JOINT, j)] for j in SERVO_JOINTS])
        self._vadr = np.array([m.jnt_dofadr[name2id(m, ob.mjOBJ_JOINT, j)] for j in SERVO_JOINTS])
        self._act = np.array([name2id(m, ob.mjOBJ_ACTUATOR, j) for j in SERVO_JOINTS])
        # Velocity feed-forward through a position servo: ctrl = q* + (kv/kp) q*' cancels the
        # servo's damping term at the target velocity, so it tracks without steady lag.
        self._ff = m.actuator_biasprm[self._act, 2] / -m.actuator_biasprm[self._act, 1]
        self._flange = name2id(m, ob.mjOBJ_BODY, "flange")
        self._tool = name2id(m, ob.mjOBJ_BODY, "tool")
        self._handle = name2id(m, ob.mjOBJ_BODY, "handle")
        self._tcp = name2id(m, ob.mjOBJ_SITE, "tcp")
        self._wrist_site = name2id(m, ob.mjOBJ_SITE, "wrist_ft")
        self._handle_site = name2id(m, ob.mjOBJ_SITE, "handle_ft")
        adr = lambda s: int(m.sensor_adr[name2id(m, ob.mjOBJ_SENSOR, s)])  # noqa: E731
        self._wf, self._wt = adr("wrist_force"), adr("wrist_torque")
        self._hf, self._ht = adr("handle_force"), adr("handle_torque")
        self._g = m.opt.gravity.copy()
        # Fixed transforms, resolved once: flange->tcp (to turn TCP commands into flange
        # targets), and the wrench maps from each sensor site to the TCP.
        mujoco.mj_forward(m, self.data)
        T_w_flange = self._body_pose(self._flange)
        T_w_tcp = self._site_pose(self._tcp)
        self._T_tcp_flange = geometry.relative(T_w_tcp, T_w_flange)
        self._W_tcp_wrist = self._wrench_map(self._wrist_site, T_w_tcp)
        self._W_tcp_handle = self._wrench_map(self._handle_site, T_w_tcp)
        # Mass properties below each sensor, for gravity compensation (a real F/T is biased).
        self._m_wrist = float(m.body_subtreemass[self._tool])
        self._m_handle = float(m.body_subtreemass[self._handle])
        self._q_target = np.zeros(6)
        self._queue: deque[np.ndarray] = deque()
        self._delay_steps = int(round(self.servo.latency_s / self.dt_s))
        self._servo_T = T_w_tcp.copy()
        self._last_cmd = T_w_tcp.copy()
        self._human_world = np.zeros(6)
        self._vel6 = np.zeros(6)

    # -- frames --------------------------------------------------------------------------
    def _body_pose(self, bid: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[bid].reshape(3, 3)
        T[:3, 3] = self.data.xpos[bid]
        return T

    def _site_pose(self, sid: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[sid].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[sid]
        return T

    def _wrench_map(self, site: int, T_w_tcp: np.ndarray) -> np.ndarray:
        """6x6 ``W`` with ``wrench_tcp = W @ wrench_site`` (both rigid on the tool)."""
        T_tcp_site = geometry.relative(T_w_tcp, self._site_pose(site))
        return geometry.adjoint(geometry.invert(T_tcp_site)).T

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    # -- commands ------------------------------------------------------------------------
    def _joint_targets(self, T_world_tcp: np.ndarray, q_prev: np.ndarray) -> np.ndarray:
        """Joint values placing the TCP at ``T_world_tcp``: flange position and Ry·Rx·Rz angles
        (closed form), each angle unwrapped to the branch nearest ``q_prev``."""
        T = T_world_tcp @ self._T_tcp_flange
        R = T[:3, :3].tolist()
        a = math.atan2(R[0][2], R[2][2])
        b = math.asin(min(1.0, max(-1.0, -R[1][2])))
        c = math.atan2(R[1][0], R[1][1])
        q = np.array([T[0, 3], T[1, 3], T[2, 3], a, b, c])
        q[3:] = q_prev[3:] + (q[3:] - q_prev[3:] + np.pi) % (2 * np.pi) - np.pi
        return q

    def reset(self, T_world_tcp: np.ndarray) -> None:
        """Place the arm at a TCP pose at rest and clear the command queue."""
        T_world_tcp = np.asarray(T_world_tcp, dtype=float)
        q = self._joint_targets(T_world_tcp, np.zeros(6))
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = 0.0
        self.data.ctrl[self._act] = q
        self._q_target = q
        self._queue.clear()
        self._servo_T = T_world_tcp.copy()
        self._last_cmd = T_world_tcp.copy()
        self._human_world[:] = 0.0
        self.data.xfrc_applied[self._handle] = 0.0
        self._mj.mj_forward(self.model, self.data)

    def command(self, T_world_tcp: np.ndarray) -> None:
        """Send the TCP pose command for the coming control period (copied)."""
        self._last_cmd = np.array(T_world_tcp, dtype=float)

    def apply_human_wrench(self, wrench_world: np.ndarray, about_world: np.ndarray | None = None) -> None:
        """The human's push on the handle: ``(6,)`` [N, N·m] in world axes, about the point
        ``about_world`` (default: the handle's centre of mass). It stays applied until changed.
        ``about_world = robot.tcp_pose()[:3, 3]`` applies a pure wrench at the TCP."""
        w = np.array(wrench_world, dtype=float)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f"human wrench must be 6 finite values, got {wrench_world!r}")
        if about_world is not None:
            # xfrc_applied acts at the body's centre of mass: move the torque there.
            w[3:] += np.cross(np.asarray(about_world) - self.data.xipos[self._handle], w[:3])
        self._human_world[:] = w
        self.data.xfrc_applied[self._handle] = w

    def step(self) -> None:
        """One control period: latency FIFO, first-order lag, then physics substeps."""
        self._queue.append(self._last_cmd)
        if len(self._queue) > self._delay_steps:
            target = self._queue.popleft()
            lag = self.servo.lag_s
            a = 1.0 if lag <= 0 else self.dt_s / (lag + self.dt_s)
            S = self._servo_T
            S[:3, 3] += a * (target[:3, 3] - S[:3, 3])
            S[:3, :3] = S[:3, :3] @ exp_so3(a * log_so3(S[:3, :3].T @ target[:3, :3]))
            q = self._joint_targets(S, self._q_target)
            self.data.ctrl[self._act] = q + self._ff * (q - self._q_target) / self.dt_s
            self._q_target = q
        for _ in range(self.substeps):
            self._mj.mj_step(self.model, self.data)
        # No mj_forward here, on purpose: mj_step evaluates kinematics and sensors at the
        # state *before* integrating, with the control that acted during the step. Readings
        # are therefore one physics step (2 ms) old — like a real robot's feedback — and the
        # wrench is consistent with the pose. Re-running mj_forward at the new state with the
        # old control made the wrist sensor read a spurious ~2 N while moving at 0.15 m/s.

    # -- feedback ------------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """Measured TCP pose ``T_world_tcp`` ``(4, 4)``."""
        return self._site_pose(self._tcp)

    def servo_pose(self) -> np.ndarray:
        """Where the servo is currently driving the TCP (after latency and lag)."""
        return self._servo_T.copy()

    def tcp_twist(self) -> np.ndarray:
        """Measured TCP twist ``(6,)`` [m/s, rad/s] in the TCP frame."""
        self._mj.mj_objectVelocity(
            self.model, self.data, self._mj.mjtObj.mjOBJ_SITE, self._tcp, self._vel6, 1
        )
        return np.concatenate((self._vel6[3:], self._vel6[:3]))

    def _external(self, f_adr: int, t_adr: int, site: int, mass: float, W: np.ndarray) -> np.ndarray:
        d = self.data
        R = d.site_xmat[site].reshape(3, 3)
        mg = mass * (R.T @ self._g)  # the subtree's weight in the site frame
        body = self._tool if site == self._wrist_site else self._handle
        c = R.T @ (d.subtree_com[body] - d.site_xpos[site])
        # The sensor reads what the parent exerts on the subtree: -(m g) - F_ext at rest.
        # (cross product by hand: np.cross costs ~15 µs, a tenth of the whole control step)
        w = np.empty(6)
        w[:3] = -d.sensordata[f_adr : f_adr + 3] - mg
        w[3] = -d.sensordata[t_adr] - (c[1] * mg[2] - c[2] * mg[1])
        w[4] = -d.sensordata[t_adr + 1] - (c[2] * mg[0] - c[0] * mg[2])
        w[5] = -d.sensordata[t_adr + 2] - (c[0] * mg[1] - c[1] * mg[0])
        return W @ w

    def wrist_wrench(self) -> np.ndarray:
        """External wrench on the tool (contact + human) ``(6,)``, TCP frame, about the TCP."""
        return self._external(self._wf, self._wt, self._wrist_site, self._m_wrist, self._W_tcp_wrist)

    def handle_wrench(self) -> np.ndarray:
        """The human's wrench alone ``(6,)``, TCP frame, about the TCP (the handle sensor)."""
        return self._external(self._hf, self._ht, self._handle_site, self._m_handle, self._W_tcp_handle)

    def applied_human_wrench(self) -> np.ndarray:
        """Ground truth of the human's push ``(6,)``, TCP frame, about the TCP (for analysis;
        the interface itself only has the handle sensor, :meth:`handle_wrench`)."""
        d = self.data
        R = d.site_xmat[self._tcp].reshape(3, 3)
        f, tau = self._human_world[:3], self._human_world[3:]
        r = d.xipos[self._handle] - d.site_xpos[self._tcp]
        return np.concatenate((R.T @ f, R.T @ (tau + np.cross(r, f))))

    def contact_wrench(self) -> np.ndarray:
        """Contact wrench = wrist - handle ``(6,)``, TCP frame: the residual's force input."""
        return self.wrist_wrench() - self.handle_wrench()
