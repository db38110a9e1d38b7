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

from crdagger import geometry, native
from crdagger.control.admittance import _mm, _mm4, _mtm
from crdagger.control.so3 import exp_so3, log_so3
from crdagger.sim.scene import SERVO_JOINTS

_TWIST_ORDER = np.array([3, 4, 5, 0, 1, 2])  # MuJoCo's [rot, lin] -> our [lin, rot]

# The servo's state, one float64 array shared by both implementations of its period (the
# compiled one in src/crdagger/_native.c and :func:`_servo_python`): offsets of the servo pose
# (4x4), joint targets, feed-forward gains, actuator ids, lag step, control period and the
# flange in the TCP frame (4x4).
SV_S, SV_QT, SV_FF, SV_ACT, SV_A, SV_DT, SV_F, SV_SIZE = 0, 16, 22, 28, 34, 35, 36, 52
# A F/T sensor's readout parameters (:func:`_wrench_python`): offsets.
SN_FADR, SN_TADR, SN_SITE, SN_BODY, SN_MASS, SN_G, SN_W, SN_SIZE = 0, 1, 2, 3, 4, 5, 8, 44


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
    """MuJoCo implementation of :class:`Robot` on a scene from :mod:`crdagger.sim.scene`.

    The servo settings are read once, when it is built. The servo period, the F/T readout and
    the TCP pose run compiled (``crdagger._native``) where that was built, else as their
    Python references below; both give the same bits (tests/control/test_native.py)."""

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
        sv = self._sv = np.zeros(SV_SIZE)
        lag = self.servo.lag_s
        sv[SV_FF : SV_FF + 6] = self._ff
        sv[SV_ACT : SV_ACT + 6] = self._act
        sv[SV_A] = 1.0 if lag <= 0 else self.dt_s / (lag + self.dt_s)
        sv[SV_DT] = self.dt_s
        sv[SV_F : SV_F + 16] = self._T_tcp_flange.ravel()
        self._servo_T = sv[SV_S : SV_S + 16].reshape(4, 4)  # views into the state
        self._q_target = sv[SV_QT : SV_QT + 6]
        self._servo_T[:] = T_w_tcp
        self._sn_wrist = self._sensor_params(
            self._wf, self._wt, self._wrist_site, self._tool, self._m_wrist, self._W_tcp_wrist
        )
        self._sn_handle = self._sensor_params(
            self._hf, self._ht, self._handle_site, self._handle, self._m_handle, self._W_tcp_handle
        )
        # The kernels, and views of the arrays they read (mjData's buffers never move).
        self._servo_period = native.pick("servo_step", _servo_python)
        self._sensor_wrench = native.pick("sensor_wrench", _wrench_python)
        self._frame_pose = native.pick("frame_pose", _pose_python)
        d = self.data
        self._ctrl, self._sensordata = d.ctrl, d.sensordata
        self._site_xmat, self._site_xpos = d.site_xmat, d.site_xpos
        self._subtree_com = d.subtree_com
        self._queue: deque[np.ndarray] = deque()
        self._delay_steps = int(round(self.servo.latency_s / self.dt_s))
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
        T = np.empty((4, 4))
        _pose_python(self.data.site_xmat, self.data.site_xpos, sid, T)
        return T

    def _wrench_map(self, site: int, T_w_tcp: np.ndarray) -> np.ndarray:
        """6x6 ``W`` with ``wrench_tcp = W @ wrench_site`` (both rigid on the tool)."""
        T_tcp_site = geometry.relative(T_w_tcp, self._site_pose(site))
        return geometry.adjoint(geometry.invert(T_tcp_site)).T

    def _sensor_params(self, f_adr, t_adr, site, body, mass, W) -> np.ndarray:
        P = np.zeros(SN_SIZE)
        P[[SN_FADR, SN_TADR, SN_SITE, SN_BODY, SN_MASS]] = f_adr, t_adr, site, body, mass
        P[SN_G : SN_G + 3] = self._g
        P[SN_W : SN_W + 36] = W.ravel()
        return P

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    # -- commands ------------------------------------------------------------------------
    def _joint_targets(self, T_world_tcp: np.ndarray, q_prev) -> list[float]:
        """Joint values placing the TCP at ``T_world_tcp``: flange position and Ry·Rx·Rz angles
        (closed form), each angle unwrapped to the branch nearest ``q_prev``."""
        T = _mm4(np.asarray(T_world_tcp, dtype=float).tolist(), self._T_tcp_flange.tolist())
        return _angles(T, q_prev)

    def reset(self, T_world_tcp: np.ndarray) -> None:
        """Place the arm at a TCP pose at rest and clear the command queue."""
        T_world_tcp = np.asarray(T_world_tcp, dtype=float)
        q = self._joint_targets(T_world_tcp, [0.0] * 6)
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = 0.0
        self.data.ctrl[self._act] = q
        self._q_target[:] = q
        self._queue.clear()
        self._steps = self._last_release = 0
        self._servo_T[:] = T_world_tcp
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
            self._servo_period(self._sv, target, self._ctrl)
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
        T = np.empty((4, 4))
        self._frame_pose(self._site_xmat, self._site_xpos, self._tcp, T)
        return T

    def servo_pose(self) -> np.ndarray:
        """Where the servo is currently driving the TCP (after latency and lag)."""
        return self._servo_T.copy()

    def tcp_twist(self) -> np.ndarray:
        """Measured TCP twist ``(6,)`` [m/s, rad/s] in the TCP frame."""
        self._mj.mj_objectVelocity(
            self.model, self.data, self._mj.mjtObj.mjOBJ_SITE, self._tcp, self._vel6, 1
        )
        return self._vel6[_TWIST_ORDER]

    def _external(self, params: np.ndarray) -> np.ndarray:
        out = np.empty(6)
        self._sensor_wrench(
            params, self._sensordata, self._site_xmat, self._site_xpos, self._subtree_com, out
        )
        return out

    def wrist_wrench(self) -> np.ndarray:
        """External wrench on the tool (contact + human) ``(6,)``, TCP frame, about the TCP."""
        w = self._external(self._sn_wrist)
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
        return self._external(self._sn_handle)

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


# -- the Python references of the compiled kernels (crdagger._native) -------------------------
# Plain floats where numpy would work on 3 to 36 values: the compiled port does the same
# operations in the same order, so both give the same bits (tests/control/test_native.py).
def _angles(T, q_prev) -> list[float]:
    """Flange position and Ry·Rx·Rz angles of the flange pose ``T`` (nested lists), each angle
    unwrapped to the branch nearest ``q_prev``."""
    a = math.atan2(T[0][2], T[2][2])
    b = math.asin(min(1.0, max(-1.0, -T[1][2])))
    c = math.atan2(T[1][0], T[1][1])
    # Plain floats: the operations of numpy's ``p + (q - p + pi) % 2pi - pi`` (Python's
    # float % is numpy's remainder).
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


def _servo_python(sv: np.ndarray, target: np.ndarray, ctrl: np.ndarray) -> None:
    """One period of the servo on its state ``sv`` (``SV_*``): the first-order lag towards
    ``target``, then the joint targets with velocity feed-forward written into ``ctrl``."""
    s = sv.tolist()
    a, dt = s[SV_A], s[SV_DT]
    S = [s[0:4], s[4:8], s[8:12], s[12:16]]
    g = np.asarray(target, dtype=float).tolist()
    for i in range(3):
        S[i][3] = S[i][3] + a * (g[i][3] - S[i][3])
    S3 = [S[0][:3], S[1][:3], S[2][:3]]
    w = log_so3(np.array(_mtm(S3, [g[0][:3], g[1][:3], g[2][:3]]))).tolist()
    R = _mm(S3, exp_so3((a * w[0], a * w[1], a * w[2])).tolist())
    for i in range(3):
        S[i][:3] = R[i]
    F = s[SV_F : SV_F + 16]
    q_prev = s[SV_QT : SV_QT + 6]
    q = _angles(_mm4(S, [F[0:4], F[4:8], F[8:12], F[12:16]]), q_prev)
    ff = s[SV_FF : SV_FF + 6]
    for i, act in enumerate(s[SV_ACT : SV_ACT + 6]):
        ctrl[int(act)] = q[i] + ff[i] * (q[i] - q_prev[i]) / dt
    sv[SV_S : SV_S + 16] = S[0] + S[1] + S[2] + S[3]
    sv[SV_QT : SV_QT + 6] = q


def _pose_python(xmat, xpos, i: int, out) -> None:
    """The 4x4 pose of frame ``i`` (rows of ``xmat`` (n, 9) and ``xpos`` (n, 3)) into ``out``."""
    out[:3, :3] = xmat[i].reshape(3, 3)
    out[:3, 3] = xpos[i]
    out[3] = (0.0, 0.0, 0.0, 1.0)


def _wrench_python(P, sensordata, site_xmat, site_xpos, subtree_com, out) -> None:
    """The external wrench on the subtree below a F/T site into ``out`` ``(6,)``: the reading,
    gravity compensated, mapped to the TCP by ``W`` (parameters ``P``, offsets ``SN_*``)."""
    p = P.tolist()
    fa, ta, site, body = int(p[SN_FADR]), int(p[SN_TADR]), int(p[SN_SITE]), int(p[SN_BODY])
    mass, g = p[SN_MASS], p[SN_G : SN_G + 3]
    R = site_xmat[site].reshape(3, 3).tolist()
    mg = [R[0][i] * g[0] + R[1][i] * g[1] + R[2][i] * g[2] for i in range(3)]
    mg = [mass * mg[0], mass * mg[1], mass * mg[2]]  # the subtree's weight in the site frame
    d = (subtree_com[body] - site_xpos[site]).tolist()
    c = [R[0][i] * d[0] + R[1][i] * d[1] + R[2][i] * d[2] for i in range(3)]
    f0, f1, f2 = sensordata[fa : fa + 3].tolist()
    t0, t1, t2 = sensordata[ta : ta + 3].tolist()
    # The sensor reads what the parent exerts on the subtree: -(m g) - F_ext at rest.
    w = [
        -f0 - mg[0],
        -f1 - mg[1],
        -f2 - mg[2],
        -t0 - (c[1] * mg[2] - c[2] * mg[1]),
        -t1 - (c[2] * mg[0] - c[0] * mg[2]),
        -t2 - (c[0] * mg[1] - c[1] * mg[0]),
    ]
    W = p[SN_W : SN_W + 36]
    out[:] = [
        W[6 * i] * w[0]
        + W[6 * i + 1] * w[1]
        + W[6 * i + 2] * w[2]
        + W[6 * i + 3] * w[3]
        + W[6 * i + 4] * w[4]
        + W[6 * i + 5] * w[5]
        for i in range(6)
    ]
