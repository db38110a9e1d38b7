"""Hand-built episodes with known ground truth, for tests and for trying the tools without a
simulator.

The model is the interface's, reduced to closed form: the policy's reference moves along a
straight line at constant velocity with a fixed orientation; while the button is held the human
displaces the admittance output by a constant offset (in the reference's tool frame); the robot
tracks the command with a pure delay ``latency_s``::

    T_cmd(t)  = T_ref(t) @ Offset(t)          Offset = identity outside the correction
    T_meas(t) = T_cmd(t - latency_s)

so ``inv(T_ref(t - L)) @ T_meas(t) = Offset(t - L)`` exactly: a decomposition with look-ahead
``Δt = L`` recovers the offset; with ``Δt = 0`` it sees ``inv(T_ref(t)) T_ref(t - L) Offset``,
the tracking error mixed into the correction (the paper's intention misinterpretation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from crdagger import geometry
from crdagger.data.episode import Episode
from crdagger.data.schema import EpisodeMeta

__all__ = ["SyntheticEpisodeConfig", "synthetic_episode"]


@dataclass(frozen=True)
class SyntheticEpisodeConfig:
    """Parameters of :func:`synthetic_episode` (validated on construction).

    Attributes:
        duration_s: episode length [s].
        rate_hz: robot stream rate [Hz].
        start_m: reference start position (world) [m].
        velocity_m_s: reference velocity (world) [m/s].
        orientation_rotvec: fixed reference orientation as a rotation vector [rad].
        latency_s: pure delay from command to measured pose [s].
        correction_s: ``(t_down, t_up)`` of the one button press [s], or ``None``.
        offset_m: the human's constant displacement during the press, tool frame [m].
        offset_rotvec: the human's constant rotation during the press, tool frame [rad].
        contact_force_n: contact force during the press, tool frame [N].
        human_force_n: the human's handle force during the press, tool frame [N].
        noise_m: std of white noise on the measured position [m].
        obs_width: width of a 10 Hz ``obs`` stream, or ``None`` for none.
        with_residual: add a 50 Hz ``residual`` stream of zero actions.
        with_human_wrench, with_base_commands: add those streams (on by default).
        task, correction_mode, whole_episode_correction, success, seed: metadata.
    """

    duration_s: float = 2.0
    rate_hz: float = 500.0
    start_m: tuple[float, float, float] = (0.4, 0.0, 0.3)
    velocity_m_s: tuple[float, float, float] = (0.05, 0.0, 0.0)
    orientation_rotvec: tuple[float, float, float] = (np.pi, 0.0, 0.0)
    latency_s: float = 0.0
    correction_s: tuple[float, float] | None = (0.8, 1.6)
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    contact_force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    human_force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_m: float = 0.0
    obs_width: int | None = None
    with_residual: bool = False
    with_human_wrench: bool = True
    with_base_commands: bool = True
    task: str = "synthetic"
    correction_mode: str = "delta"
    whole_episode_correction: bool | None = None
    success: bool = True
    seed: int = 0
    stage_results: dict[str, bool] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.duration_s <= 0 or self.rate_hz <= 0:
            raise ValueError("duration_s and rate_hz must be > 0")
        if self.latency_s < 0 or self.noise_m < 0:
            raise ValueError("latency_s and noise_m must be >= 0")
        if self.correction_s is not None:
            a, b = self.correction_s
            if not 0 <= a < b:
                raise ValueError(f"correction_s must be 0 <= down < up, got {self.correction_s}")
        if self.obs_width is not None and self.obs_width < 1:
            raise ValueError("obs_width must be >= 1")


def _offset_active(cfg: SyntheticEpisodeConfig, t: np.ndarray) -> np.ndarray:
    if cfg.correction_s is None:
        return np.zeros(t.shape, dtype=bool)
    a, b = cfg.correction_s
    return (t >= a) & (t < b)


def _reference(cfg: SyntheticEpisodeConfig, t: np.ndarray) -> np.ndarray:
    """``T_ref(t)`` ``(n, 4, 4)``; times before 0 hold the start pose (the robot waits)."""
    tc = np.maximum(t, 0.0)
    p = np.asarray(cfg.start_m) + tc[:, None] * np.asarray(cfg.velocity_m_s)
    R = Rotation.from_rotvec(cfg.orientation_rotvec).as_matrix()
    return geometry.make_pose(p, np.broadcast_to(R, (len(t), 3, 3)))


def _command(cfg: SyntheticEpisodeConfig, t: np.ndarray) -> np.ndarray:
    T = _reference(cfg, t)
    on = _offset_active(cfg, t)
    off = geometry.make_pose(
        np.asarray(cfg.offset_m), Rotation.from_rotvec(cfg.offset_rotvec).as_matrix()
    )
    T[on] = T[on] @ off
    return T


def synthetic_episode(cfg: SyntheticEpisodeConfig | None = None, **overrides: object) -> Episode:
    """Build an :class:`Episode` from ``cfg`` (fields may also be given as keyword overrides)."""
    if cfg is None:
        cfg = SyntheticEpisodeConfig(**overrides)  # type: ignore[arg-type]
    elif overrides:
        raise TypeError("pass either a config or keyword overrides, not both")
    rng = np.random.default_rng(cfg.seed)
    n = int(round(cfg.duration_s * cfg.rate_hz)) + 1
    t = np.arange(n) / cfg.rate_hz
    T_ref = _reference(cfg, t)
    T_cmd = _command(cfg, t)
    T_meas = _command(cfg, t - cfg.latency_s)
    T_meas[:, :3, 3] += rng.normal(0.0, cfg.noise_m, size=(n, 3)) if cfg.noise_m else 0.0
    on = _offset_active(cfg, t)
    contact = np.zeros((n, 6))
    contact[on, :3] = cfg.contact_force_n
    human = np.zeros((n, 6))
    human[on, :3] = cfg.human_force_n
    R = T_meas[:, :3, :3]
    twist = np.zeros((n, 6))
    twist[:, :3] = np.einsum("nji,j->ni", R, np.asarray(cfg.velocity_m_s))  # tool frame
    streams: dict[str, dict[str, np.ndarray]] = {
        "robot": {
            "t": t,
            "pose_meas": geometry.matrix_to_pose7(T_meas),
            "twist_meas": twist,
            "pose_cmd": geometry.matrix_to_pose7(T_cmd),
            "pose_ref": geometry.matrix_to_pose7(T_ref),
            "wrench_wrist": contact + human,
            "wrench_contact": contact,
        },
    }
    if cfg.with_human_wrench:
        streams["human_wrench"] = {"t": t.copy(), "wrench": human}
    if cfg.correction_s is None:
        streams["buttons"] = {"t": np.zeros(0), "state": np.zeros(0, dtype=np.int8)}
    else:
        a, b = cfg.correction_s
        ev_t = np.array([a, b] if b <= cfg.duration_s else [a])
        streams["buttons"] = {"t": ev_t, "state": np.array([1, 0][: len(ev_t)], dtype=np.int8)}
    # Base re-plans every 1.2 s: 32 poses 0.1 s apart along the reference.
    plan_t = np.arange(0.0, cfg.duration_s, 1.2)
    pose_t = plan_t[:, None] + 0.1 * np.arange(32)[None, :]
    poses = geometry.matrix_to_pose7(_reference(cfg, pose_t.ravel())).reshape(len(plan_t), 32, 7)
    if cfg.with_base_commands:
        streams["base_commands"] = {"t": plan_t, "poses": poses, "pose_t": pose_t}
    if cfg.with_residual:
        rt = np.arange(0.0, cfg.duration_s, 0.02)
        act = np.zeros((len(rt), 5, 15), dtype=np.float32)
        act[:, :, 3], act[:, :, 7] = 1.0, 1.0  # identity rotation rows in pose9
        streams["residual"] = {"t": rt, "action": act}
    if cfg.obs_width is not None:
        ot = np.arange(0.0, cfg.duration_s, 0.1)
        streams["obs"] = {
            "t": ot,
            "obs": rng.normal(size=(len(ot), cfg.obs_width)).astype(np.float32),
        }
    stages = cfg.stage_results or {"reach": True, "finish": cfg.success}
    meta = EpisodeMeta(
        task=cfg.task,
        correction_mode=cfg.correction_mode,
        success=cfg.success,
        seed=cfg.seed,
        policy="synthetic",
        stage_results=stages,
        wall_time_s=0.0,
        whole_episode_correction=cfg.whole_episode_correction,
    )
    return Episode(meta=meta, streams=streams)
