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

:class:`FaultInjection` (off by default; ``crdagger collect --inject-faults``) makes the arm
misbehave the way real ones do — NaN, spiking or dropped wrist F/T readings and jittering
command latency — so what collection and the store do with faulted episodes can be tested.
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

_EYE4 = np.eye(4)
_TWIST_ORDER = np.array([3, 4, 5, 0, 1, 2])  # MuJoCo's [rot, lin] -> our [lin, rot]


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


@dataclass(frozen=True)
class FaultInjection:
    """Faults the simulated arm injects, for testing (rates are probabilities per 2 ms step).

    Spec (``parse``/``to_spec``): comma-separated ``KEY:VALUE``, e.g.
    ``nan:0.01,spike:0.02,dropout:0.01,jitter-ms:4,seed:7``; keys not given are 0 (spike-n 150).

    Attributes:
        nan_rate (``nan``): the wrist F/T reading is NaN (a driver handing up a bad packet; the
            admittance controller then holds the robot for the rest of the episode).
        spike_rate (``spike``): ``spike_n`` is added to one random force axis with a random
            sign, for that one reading (below the controller's 300 N limit, so it acts on it).
        spike_n (``spike-n``): spike size [N].
        dropout_rate (``dropout``): the reading is the previous one again (a dropped packet).
        jitter_ms (``jitter-ms``): each command's latency grows by a uniform draw from
            ``[0, jitter_ms]`` ms, whole control periods (commands never overtake each other).
        seed (``seed``): seeds the draws, together with the episode's seed.
    """

    nan_rate: float = 0.0
    spike_rate: float = 0.0
    spike_n: float = 150.0
    dropout_rate: float = 0.0
    jitter_ms: float = 0.0
    seed: int = 0

    _KEYS = {
        "nan": "nan_rate",
        "spike": "spike_rate",
        "spike-n": "spike_n",
        "dropout": "dropout_rate",
        "jitter-ms": "jitter_ms",
        "seed": "seed",
    }

    def __post_init__(self):
        for key, name in self._KEYS.items():
            v = getattr(self, name)
            if name.endswith("_rate") and not (0.0 <= v <= 1.0):
                raise ValueError(f"{key} must be in [0, 1] (a probability per step), got {v}")
        if not (math.isfinite(self.spike_n) and self.spike_n > 0):
            raise ValueError(f"spike-n must be > 0 N, got {self.spike_n}")
        if not (math.isfinite(self.jitter_ms) and 0 <= self.jitter_ms <= 1000):
            raise ValueError(f"jitter-ms must be in [0, 1000], got {self.jitter_ms}")

    @classmethod
    def parse(cls, spec: str) -> FaultInjection:
        """From ``"nan:0.01,spike:0.02,..."`` (raises ``ValueError`` naming the bad part)."""
        if not spec.strip():
            raise ValueError("the fault spec is empty; e.g. nan:0.01,spike:0.02,jitter-ms:4")
        kw: dict[str, float | int] = {}
        for part in spec.split(","):
            key, sep, value = part.strip().partition(":")
            if not sep:
                raise ValueError(f"{part!r} is not KEY:VALUE (keys: {', '.join(cls._KEYS)})")
            if key not in cls._KEYS:
                raise ValueError(f"unknown fault {key!r}; keys: {', '.join(cls._KEYS)}")
            name = cls._KEYS[key]
            if name in kw:
                raise ValueError(f"{key!r} is given twice")
            try:
                kw[name] = int(value) if key == "seed" else float(value)
            except ValueError:
                raise ValueError(f"{key}: {value!r} is not a number") from None
        return cls(**kw)  # type: ignore[arg-type]

    def to_spec(self) -> str:
        """The non-default settings as a spec (``parse(to_spec())`` gives this back)."""
        default = FaultInjection()
        parts = []
        for key, name in self._KEYS.items():
            v = getattr(self, name)
            if v != getattr(default, name):
                parts.append(f"{key}:{v:g}" if isinstance(v, float) else f"{key}:{v}")
        return ",".join(parts) or "none"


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
        self._ff = (m.actuator_biasprm[self._act, 2] / -m.actuator_biasprm[self._act, 1]).tolist()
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
        self._q_target = [0.0] * 6
        self._queue: deque[np.ndarray] = deque()
        self._delay_steps = int(round(self.servo.latency_s / self.dt_s))
        self._servo_T = T_w_tcp.copy()
        self._last_cmd = T_w_tcp.copy()
        self._human_world = np.zeros(6)
        self._vel6 = np.zeros(6)
        self._steps = 0
        self._last_release = 0
        self.set_faults(None)

    def set_faults(self, faults: FaultInjection | None, seed: int = 0) -> None:
        """Inject ``faults`` from now on (``None``: none), drawn from ``(faults.seed, seed)``.
        ``fault_counts`` counts what was injected (ground truth, for the episode metadata)."""
        self.faults = faults
        self._fault_rng = np.random.default_rng([faults.seed, seed]) if faults else None
        self._jitter_steps = (
            int(round(faults.jitter_ms / 1000.0 / self.dt_s)) if faults is not None else 0
        )
        self._wrist_at = -1
        self._wrist_last = np.zeros(6)
        self.fault_counts = {"nan": 0, "spike": 0, "dropout": 0, "jittered": 0}

    # -- frames --------------------------------------------------------------------------
    def _body_pose(self, bid: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[bid].reshape(3, 3)
        T[:3, 3] = self.data.xpos[bid]
        return T

    def _site_pose(self, sid: int) -> np.ndarray:
        T = _EYE4.copy()  # a copy of a constant is faster than np.eye (read every tick)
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
    def _joint_targets(self, T_world_tcp: np.ndarray, q_prev) -> list[float]:
        """Joint values placing the TCP at ``T_world_tcp``: flange position and Ry·Rx·Rz angles
        (closed form), each angle unwrapped to the branch nearest ``q_prev``."""
        T = (T_world_tcp @ self._T_tcp_flange).tolist()
        a = math.atan2(T[0][2], T[2][2])
        b = math.asin(min(1.0, max(-1.0, -T[1][2])))
        c = math.atan2(T[1][0], T[1][1])
        # Plain floats: the operations of numpy's ``p + (q - p + pi) % 2pi - pi`` (Python's
        # float % is numpy's remainder), so the same bits without numpy's per-call overhead.
        p3, p4, p5 = q_prev[3], q_prev[4], q_prev[5]
        pi, two_pi = math.pi, 2.0 * math.pi
        return [
            T[0][3],
            T[1][3],
            T[2][3],
            p3 + (a - p3 + pi) % two_pi - pi,
            p4 + (b - p4 + pi) % two_pi - pi,
            p5 + (c - p5 + pi) % two_pi - pi,
        ]

    def reset(self, T_world_tcp: np.ndarray) -> None:
        """Place the arm at a TCP pose at rest and clear the command queue."""
        T_world_tcp = np.asarray(T_world_tcp, dtype=float)
        q = self._joint_targets(T_world_tcp, [0.0] * 6)
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = 0.0
        self.data.ctrl[self._act] = q
        self._q_target = q
        self._queue.clear()
        self._steps = self._last_release = 0
        self._servo_T = T_world_tcp.copy()
        self._last_cmd = T_world_tcp.copy()
        self._human_world[:] = 0.0
        self.data.xfrc_applied[self._handle] = 0.0
        self._mj.mj_forward(self.model, self.data)

    def command(self, T_world_tcp: np.ndarray) -> None:
        """Send the TCP pose command for the coming control period (copied)."""
        self._last_cmd = np.array(T_world_tcp, dtype=float)

    def apply_human_wrench(
        self, wrench_world: np.ndarray, about_world: np.ndarray | None = None
    ) -> None:
        """The human's push on the handle: ``(6,)`` [N, N·m] in world axes, about the point
        ``about_world`` (default: the handle's centre of mass). It stays applied until changed.
        ``about_world = robot.tcp_pose()[:3, 3]`` applies a pure wrench at the TCP."""
        w = np.array(wrench_world, dtype=float)
        if w.shape != (6,) or not np.isfinite(w).all():
            raise ValueError(f"human wrench must be 6 finite values, got {wrench_world!r}")
        if about_world is not None:
            # xfrc_applied acts at the body's centre of mass: move the torque there.
            w[3:] += np.cross(np.asarray(about_world) - self.data.xipos[self._handle], w[:3])
        self._human_world[:] = w
        self.data.xfrc_applied[self._handle] = w

    def step(self) -> None:
        """One control period: latency FIFO, first-order lag, then physics substeps."""
        # Each command is released `latency` periods after it was sent (plus injected jitter,
        # never before an earlier command); the servo acts on the newest one released.
        release = self._steps + self._delay_steps
        if self._jitter_steps:
            extra = int(self._fault_rng.integers(0, self._jitter_steps + 1))
            self.fault_counts["jittered"] += extra > 0
            release = max(release + extra, self._last_release)
        self._last_release = release
        self._queue.append((release, self._last_cmd))
        target = None
        while self._queue and self._queue[0][0] <= self._steps:
            target = self._queue.popleft()[1]
        self._steps += 1
        if target is not None:
            lag = self.servo.lag_s
            a = 1.0 if lag <= 0 else self.dt_s / (lag + self.dt_s)
            S = self._servo_T
            # Plain floats where numpy would work on 3 or 6 values (the same operations in the
            # same order, so the same bits); the matrix products stay numpy's.
            s, g = S[:3, 3].tolist(), target[:3, 3].tolist()
            S[:3, 3] = [
                s[0] + a * (g[0] - s[0]),
                s[1] + a * (g[1] - s[1]),
                s[2] + a * (g[2] - s[2]),
            ]
            w = log_so3(S[:3, :3].T @ target[:3, :3]).tolist()
            S[:3, :3] = S[:3, :3] @ exp_so3((a * w[0], a * w[1], a * w[2]))
            q = self._joint_targets(S, self._q_target)
            qp, ff, dt = self._q_target, self._ff, self.dt_s
            self.data.ctrl[self._act] = [q[i] + ff[i] * (q[i] - qp[i]) / dt for i in range(6)]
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
        return self._vel6[_TWIST_ORDER]

    def _external(
        self, f_adr: int, t_adr: int, site: int, body: int, mass: float, W: np.ndarray
    ) -> np.ndarray:
        d = self.data
        R = d.site_xmat[site].reshape(3, 3)
        mg = (R.T @ self._g).tolist()  # the subtree's weight in the site frame, times m below
        mg = [mass * mg[0], mass * mg[1], mass * mg[2]]
        c = (R.T @ (d.subtree_com[body] - d.site_xpos[site])).tolist()
        f0, f1, f2 = d.sensordata[f_adr : f_adr + 3].tolist()
        t0, t1, t2 = d.sensordata[t_adr : t_adr + 3].tolist()
        # The sensor reads what the parent exerts on the subtree: -(m g) - F_ext at rest.
        # Plain floats, the cross product by hand (np.cross costs ~15 µs, a tenth of the whole
        # control step); the same operations as numpy's, so the same bits.
        w = np.array(
            [
                -f0 - mg[0],
                -f1 - mg[1],
                -f2 - mg[2],
                -t0 - (c[1] * mg[2] - c[2] * mg[1]),
                -t1 - (c[2] * mg[0] - c[0] * mg[2]),
                -t2 - (c[0] * mg[1] - c[1] * mg[0]),
            ]
        )
        return W @ w

    def wrist_wrench(self) -> np.ndarray:
        """External wrench on the tool (contact + human) ``(6,)``, TCP frame, about the TCP."""
        w = self._external(
            self._wf, self._wt, self._wrist_site, self._tool, self._m_wrist, self._W_tcp_wrist
        )
        return w if self.faults is None else self._faulty(w)

    def _faulty(self, w: np.ndarray) -> np.ndarray:
        # One draw per control period: every reader within a period sees the same reading.
        if self._wrist_at == self._steps:
            return self._wrist_last.copy()
        f, rng, counts = self.faults, self._fault_rng, self.fault_counts
        u = rng.random(3)
        if u[0] < f.dropout_rate and self._wrist_at >= 0:
            counts["dropout"] += 1
            w = self._wrist_last.copy()
        elif u[1] < f.nan_rate:
            counts["nan"] += 1
            w = np.full(6, np.nan)
        elif u[2] < f.spike_rate:
            counts["spike"] += 1
            w = w.copy()
            w[int(rng.integers(3))] += f.spike_n * (1.0 if rng.random() < 0.5 else -1.0)
        self._wrist_at = self._steps
        self._wrist_last = w.copy()
        return w

    def handle_wrench(self) -> np.ndarray:
        """The human's wrench alone ``(6,)``, TCP frame, about the TCP (the handle sensor)."""
        return self._external(
            self._hf, self._ht, self._handle_site, self._handle, self._m_handle, self._W_tcp_handle
        )

    def applied_human_wrench(self) -> np.ndarray:
        """Ground truth of the human's push ``(6,)``, TCP frame, about the TCP (for analysis;
        the interface itself only has the handle sensor, :meth:`handle_wrench`)."""
        d = self.data
        R = d.site_xmat[self._tcp].reshape(3, 3)
        f, tau = self._human_world[:3], self._human_world[3:]
        r = (d.xipos[self._handle] - d.site_xpos[self._tcp]).tolist()
        fx, fy, fz = f.tolist()
        # (cross product by hand, as in _external: np.cross is ~15 µs)
        rxf = np.array([r[1] * fz - r[2] * fy, r[2] * fx - r[0] * fz, r[0] * fy - r[1] * fx])
        out = np.empty(6)
        out[:3] = R.T @ f
        out[3:] = R.T @ (tau + rxf)
        return out

    def contact_wrench(self) -> np.ndarray:
        """Contact wrench = wrist - handle ``(6,)``, TCP frame: the residual's force input."""
        return self.wrist_wrench() - self.handle_wrench()
