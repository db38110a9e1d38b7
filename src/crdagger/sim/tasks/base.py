"""The task interface (dm_control-like split: the task builds the scene and reads physics; the
runtime owns the loop).

A :class:`Task` defines, for one of the paper's manipulation problems:

- the MuJoCo scene for a :class:`Case` (``scene_spec``; ``make_physics`` compiles it and wraps it
  with a :class:`~crdagger.sim.robot.SimRobot` in a :class:`TaskPhysics`);
- ``stages``: ordered stage names; ``update_history`` latches per-stage predicates computed from
  physics while the episode runs (not from any script's progress); ``stage_results`` turns the
  latched history plus the final physics state into ordered ``{stage: reached}`` (a stage counts
  only if every earlier stage did);
- ``test_cases()``: a fixed seeded list of evaluation cases (the same for every method; pass
  ``case_seed`` to draw fresh cases from the same test distribution),
  ``sample_training_case(rng)``: the separate distribution demos are collected on, and
  ``deployment_cases(n, rng)``: fresh cases from the test distribution — the conditions the
  policy is deployed and corrected in (paper §5: corrections "target failure modes observed
  during policy deployment"), never the fixed evaluation list itself;
- ``observe``: the low-dimensional, *noisy* observation a camera-based policy would have (per-episode
  bias drawn at ``reset`` + per-frame noise; never privileged truth);
- ``privileged``: true poses and contact state for the expert and the simulated human;
- ``expert(case, rng)``: a scripted :class:`Policy` that returns ``(T_ref (4, 4), wrench_ref (6,))``
  every control tick, run through the admittance controller;
- ``why_position_only_fails``: the paper's failure modes this task makes reachable.

Frames and units: world frame z up, metres, radians; wrenches ``[N, N·m]`` in the TCP frame.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from crdagger.control import AdmittanceConfig
from crdagger.sim.camera import WristCameraConfig
from crdagger.sim.robot import ServoConfig, SimRobot
from crdagger.sim.scene import SceneSpec, build_model

Split = Literal["test", "train", "deploy"]
EstimateSource = Literal["privileged", "observed"]


@dataclass(frozen=True)
class Case:
    """One initial configuration. Task modules subclass it with their own fields.

    Attributes:
        index: position in the fixed test list (``-1`` for training or freshly drawn cases).
        seed: seed of everything random inside the episode that the case fixes (perception bias,
            expert variation), so a test case replays identically for every method.
        split: ``"test"`` (the fixed list or a fresh draw of it), ``"train"`` (demo cases) or
            ``"deploy"`` (drawn from the test distribution for collecting corrections).
        family: the test-case family (e.g. ``"one-book-far"``), ``""`` if none.
    """

    index: int
    seed: int
    split: Split
    family: str = ""

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict of every field (for episode metadata)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                v = [list(x) if isinstance(x, tuple) else x for x in v]
            out[f.name] = v
        return out


@dataclass
class TaskPhysics:
    """A compiled scene for one case: MuJoCo model/data, the robot, ids resolved once, and the
    per-episode state drawn at reset (``episode``: perception biases etc.)."""

    model: Any
    data: Any
    robot: SimRobot
    case: Case
    ids: dict[str, int] = field(default_factory=dict)
    episode: dict[str, Any] = field(default_factory=dict)

    def body_pose(self, name: str) -> np.ndarray:
        """``T_world_body`` ``(4, 4)`` of a body resolved in ``ids``."""
        b = self.ids[name]
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T


class Policy(ABC):
    """Base class of anything the runtime asks for references every control tick.

    ``act`` returns ``(T_ref, wrench_ref)``: the reference TCP pose ``(4, 4)`` in world and the
    target wrench ``(6,)`` [N, N·m] in the TCP frame (the wrench the tool should feel). ``done``
    turns true when the policy has finished (the runtime then lets physics settle and stops).

    The other hooks are optional: the runtime calls them on every policy, and the defaults do
    nothing (a scripted expert has no command buffer and records no streams of its own).
    """

    done: bool = False

    def reset(self, physics: TaskPhysics) -> None:  # noqa: B027 (an optional hook: a no-op by default)
        """Start of an episode."""

    @abstractmethod
    def act(
        self, t_s: float, physics: TaskPhysics, obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]: ...

    def clear_commands(self) -> None:  # noqa: B027 (an optional hook: a no-op by default)
        """Take-over: the human pressed the button; drop the planned commands."""

    def resume(self, t_s: float) -> None:  # noqa: B027 (an optional hook: a no-op by default)
        """Take-over: the human let go at ``t_s`` [s]; continue from the current state."""

    def streams(self) -> dict[str, dict[str, np.ndarray]]:
        """Streams the policy recorded during the episode (e.g. base plans), to be stored."""
        return {}


@dataclass
class TaskConfig:
    """Settings shared by every task.

    Attributes:
        duration_s: episode timeout [s] (simulated time).
        settle_s: how long the runtime keeps simulating after the policy reports ``done`` [s]
            (stage predicates such as "standing on its own" need the scene at rest).
        obs_rate_hz: policy observation rate [Hz].
        n_test_cases: how many fixed test cases the task defines.
        test_seed: seed of the fixed test list.
        camera: the wrist camera (intrinsics, mount, visual noise) rendered with ``--obs image``.
    """

    duration_s: float = 10.0
    settle_s: float = 0.5
    obs_rate_hz: float = 10.0
    n_test_cases: int = 20
    test_seed: int = 20250101
    camera: WristCameraConfig = field(default_factory=WristCameraConfig)

    def __post_init__(self):
        for name in ("duration_s", "obs_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"settle_s must be >= 0, got {self.settle_s}")
        if self.n_test_cases < 1:
            raise ValueError(f"n_test_cases must be >= 1, got {self.n_test_cases}")
        if not isinstance(self.camera, WristCameraConfig):
            raise ValueError(
                f"camera must be a WristCameraConfig, got {type(self.camera).__name__}"
            )


@dataclass
class PerceptionNoise:
    """The policies' perception model, std devs [m, rad]: a per-episode bias of the estimated
    object pose (``bias_*``: the error a position-only policy cannot see), per-frame noise
    (``frame_*``) and the tool pose's own noise. Each task subclasses it with its defaults (and
    any fields of its own); every field must be finite and >= 0."""

    bias_xy_m: float = 0.001
    bias_z_m: float = 0.0005
    frame_m: float = 0.0005
    tool_pos_m: float = 0.0001
    tool_rot_rad: float = 0.001

    def __post_init__(self):
        for k, v in vars(self).items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be >= 0, got {v}")


@dataclass(frozen=True)
class TrainingDefaults:
    """The sizes a task's policies are trained with unless a spec or a flag says otherwise
    (``crdagger pipeline``, ``crdagger train``, the studies): what was measured for the task on the reference machine (2 cores,
    docs/training.md). A task without measurements of its own keeps these.

    Attributes:
        demos: expert demos for the base policy.
        base_epochs: epochs of the diffusion base (about 4k fit steps at 150 demos; a task with
            longer episodes has more samples per epoch, so fewer epochs).
        base_lr: the base's learning rate (1e-3 landed the base in the paper's regime; the fit
            loop's 3e-4 was still falling steeply when the schedule ended).
        corrections: on-policy delta-correction episodes (the paper's 50).
        residual_epochs: epochs of the compliant residual.
    """

    demos: int = 150
    base_epochs: int = 100
    base_lr: float = 1e-3
    corrections: int = 50
    residual_epochs: int = 60


class StageHistory:
    """Per-stage flags latched while an episode runs (``reached[stage]``) plus free-form task
    scratch values (``values``, e.g. the largest book angle seen)."""

    def __init__(self, stages: tuple[str, ...]):
        self.reached: dict[str, bool] = {s: False for s in stages}
        self.values: dict[str, float] = {}

    def latch(self, stage: str, ok: bool) -> None:
        if ok:
            self.reached[stage] = True

    def peak(self, key: str, value: float) -> None:
        v = self.values.get(key)
        if v is None or value > v:
            self.values[key] = float(value)


class Task(ABC):
    """Base class of every task (see the module docstring)."""

    name: ClassVar[str]
    description: ClassVar[str]
    stages: ClassVar[tuple[str, ...]]
    why_position_only_fails: ClassVar[str]
    obs_fields: ClassVar[tuple[tuple[str, int], ...]]
    """``(field name, width)`` in order; ``obs_dim`` is the sum."""
    case_type: ClassVar[type[Case]] = Case
    """The task's :class:`Case` subclass (``case_from_json`` rebuilds one from metadata)."""
    camera: ClassVar[dict[str, Any]] = {}
    """Free-camera settings for renders (see :class:`crdagger.sim.render.CameraSpec`)."""
    training: ClassVar[TrainingDefaults] = TrainingDefaults()
    """The task's measured training sizes (:class:`TrainingDefaults`)."""
    measured_speed: ClassVar[str] = ""
    """How fast the task simulated on the reference machine (physics steps/s, wall time per
    episode; the module docstring has the conditions), shown by ``crdagger tasks show``;
    ``crdagger tasks speed`` measures it on any machine."""

    def __init__(self, config: TaskConfig | None = None):
        self.config = config or self.default_config()
        self._test_cases: list[Case] | None = None

    @classmethod
    def default_config(cls) -> TaskConfig:
        return TaskConfig()

    @property
    def obs_dim(self) -> int:
        return sum(w for _, w in self.obs_fields)

    # -- cases -------------------------------------------------------------------------------
    def test_cases(self, case_seed: int | None = None) -> list[Case]:
        """The fixed, seeded evaluation list (cached); ``case_seed`` draws a fresh list of the
        same length from the same test distribution."""
        if case_seed is None:
            if self._test_cases is None:
                self._test_cases = self._make_test_cases(
                    np.random.default_rng(self.config.test_seed)
                )
            return list(self._test_cases)
        return self._make_test_cases(np.random.default_rng(case_seed))

    def deployment_cases(self, n: int, rng: np.random.Generator) -> list[Case]:
        """``n`` fresh cases from the test distribution (its families in their proportions,
        new placements, perception biases and start poses), shuffled, ``split="deploy"``.
        Drawn from ``rng``, never from the fixed list's seed, so corrections collected on them
        do not replay an evaluation case."""
        pool: list[Case] = []
        while len(pool) < n:
            pool += self._make_test_cases(rng)
        return [
            dataclasses.replace(pool[i], index=-1, split="deploy")
            for i in rng.permutation(len(pool))[:n]
        ]

    def test_case(self, index: int) -> Case:
        cases = self.test_cases()
        if not (0 <= index < len(cases)):
            raise IndexError(f"case index {index} out of range; valid: 0..{len(cases) - 1}")
        return cases[index]

    def case_from_json(self, d: dict[str, Any]) -> Case:
        """Inverse of :meth:`Case.to_json` (lists back to tuples)."""
        names = {f.name for f in dataclasses.fields(self.case_type)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown case fields for {self.name}: {unknown}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return self.case_type(**kw)

    @abstractmethod
    def _make_test_cases(self, rng: np.random.Generator) -> list[Case]: ...

    @abstractmethod
    def sample_training_case(self, rng: np.random.Generator) -> Case: ...

    # -- physics -----------------------------------------------------------------------------
    @abstractmethod
    def scene_spec(self, case: Case) -> SceneSpec: ...

    def make_physics(self, case: Case, servo: ServoConfig | None = None) -> TaskPhysics:
        """Compile the case's scene (a few ms) and wrap it with the simulated robot."""
        model = build_model(self.scene_spec(case))
        robot = SimRobot(model, servo=servo)
        physics = TaskPhysics(model=model, data=robot.data, robot=robot, case=case)
        self._resolve_ids(physics)
        return physics

    @abstractmethod
    def _resolve_ids(self, physics: TaskPhysics) -> None: ...

    @abstractmethod
    def reset(self, physics: TaskPhysics, rng: np.random.Generator) -> None:
        """Put objects and the robot at the case's initial state and draw the per-episode
        perception bias into ``physics.episode``."""

    # -- observations --------------------------------------------------------------------------
    @abstractmethod
    def observe(self, physics: TaskPhysics, rng: np.random.Generator) -> np.ndarray:
        """Noisy observation ``(obs_dim,)`` float (fields: ``obs_fields``)."""

    @abstractmethod
    def privileged(self, physics: TaskPhysics) -> dict[str, Any]:
        """True state for the expert and the simulated human (never a policy input)."""

    # -- stages --------------------------------------------------------------------------------
    def new_history(self) -> StageHistory:
        return StageHistory(self.stages)

    @abstractmethod
    def update_history(self, physics: TaskPhysics, history: StageHistory) -> None:
        """Latch stage predicates from the current physics state (called at ~50 Hz)."""

    def admittance(self, config: AdmittanceConfig) -> AdmittanceConfig:
        """The controller gains this task's episodes run with: the runtime's ``config`` unless
        the task has its own (the belt's 25 N·m/rad orientation stiffness, the authors'
        value for that task)."""
        return config

    @abstractmethod
    def final_stage_reached(self, physics: TaskPhysics) -> bool:
        """Whether the end state meets the last stage (judged once, when the episode ends)."""

    def stage_results(self, physics: TaskPhysics, history: StageHistory) -> dict[str, bool]:
        """Ordered ``{stage: reached}`` at the end of an episode: the stages latched while it ran,
        the last one judged on the end state; stage k requires stage k-1."""
        raw = dict(history.reached)
        raw[self.stages[-1]] = self.final_stage_reached(physics)
        return self._ordered(self.stages, raw)

    def success(self, results: dict[str, bool]) -> bool:
        return bool(results[self.stages[-1]])

    def failure_mode(self, physics: TaskPhysics, history: StageHistory) -> str | None:
        """How a failed episode failed, for a task that names its failure modes (the belt's,
        from the paper's §5.2), judged once at the end; None: the task names none. The runtime
        stores it in a failed episode's metadata (``failure_mode``) and ``crdagger eval``
        counts them per arm."""
        return None

    @staticmethod
    def _ordered(stages: tuple[str, ...], raw: dict[str, bool]) -> dict[str, bool]:
        out, ok = {}, True
        for s in stages:
            ok = ok and bool(raw[s])
            out[s] = ok
        return out

    # -- expert --------------------------------------------------------------------------------
    @abstractmethod
    def expert(
        self,
        case: Case,
        rng: np.random.Generator,
        source: EstimateSource = "privileged",
        use_force: bool = True,
    ) -> Policy:
        """The scripted expert. ``source="observed", use_force=False`` is the *degraded expert*:
        the same script fed the noisy observations (time-averaged) instead of privileged state
        and without its force rules — a stand-in for a position-only policy."""

    def camera_spec(self, physics: TaskPhysics) -> dict[str, Any]:
        """Free-camera settings for renders of this physics (``camera`` by default)."""
        return dict(self.camera)

    def physics_health(self, physics: TaskPhysics) -> dict[str, float]:
        """Sanity numbers: deepest contact penetration [m] and MuJoCo warning counts."""
        d = physics.data
        pen = 0.0
        for i in range(d.ncon):
            pen = max(pen, -float(d.contact[i].dist))
        warnings = int(sum(int(w.number) for w in d.warning))
        return {"max_penetration_m": pen, "warnings": float(warnings)}
