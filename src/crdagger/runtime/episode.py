"""One episode of the 500 Hz loop, recorded stream by stream.

Per control tick (2 ms)::

    obs      = task.observe(...)            every 1/obs_rate_hz (10 Hz): the policy's input
    T_ref, w_ref = policy.act(t, physics, obs)   (the expert: every tick; a policy stack: the
                                             base re-plans at ~1 Hz into a command buffer, the
                                             residual adds deltas at 50 Hz; runtime/stack.py)
    human    = human.act(t, physics)        optional wrench on the handle (world frame)
    w        = robot.wrist_wrench()         contact + human, TCP frame
    T_cmd    = controller.step(T_ref, w, w_ref)
    robot.command(T_cmd); robot.step()

Streams (names match :mod:`crdagger.data.schema`, so a recording converts to a stored episode
field for field): ``robot`` at 500 Hz — ``t`` [s], ``pose_meas``/``pose_cmd``/``pose_ref``
pose7 ``[x, y, z, qw, qx, qy, qz]`` in world, ``twist_meas`` (6,) [m/s, rad/s] TCP frame,
``wrench_wrist`` / ``wrench_contact`` (6,) [N, N·m] TCP frame; ``human_wrench`` at 500 Hz
(``wrench`` (6,) TCP frame, zeros without a human); ``obs`` at the policy rate; ``buttons``
events (``state`` int8; empty without a human); with ``RuntimeConfig(obs="image")`` also
``image`` at the observation rate (``rgb`` (H, W, 3) uint8 from the wrist camera,
:mod:`crdagger.sim.camera`, rendered on the same ticks as ``obs``).

Why the loop is hand-written and lean: Python overhead, not physics, dominates a 500 Hz step
(DESIGN.md §8), so arrays are preallocated and rotations are stored as matrices and converted
to quaternions once at the end.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from crdagger import geometry
from crdagger.control import AdmittanceConfig, AdmittanceController
from crdagger.data.faults import failure_mode, fault_reason
from crdagger.sim.robot import FaultInjection, ServoConfig
from crdagger.sim.tasks.base import Case, Policy, Task, TaskPhysics

OBS_KINDS = ("lowdim", "image")
"""What an episode records as the policy's view: ``lowdim`` (the task's noisy pose estimates)
or ``image`` (those plus wrist-camera frames)."""


class Human(Protocol):
    """A (simulated) human at the handle: returns the wrench ``(6,)`` [N, N·m] in world axes to
    apply this tick and whether the correction button is held.

    ``mode`` is the correction mode (``delta``, ``takeover``, ``whole-episode``);
    ``observe_reference`` tells the human where the policy wants the robot each tick;
    ``corrections`` lists the corrections made in the episode (for the metadata)."""

    mode: str
    corrections: list[dict]

    def reset(self, physics: TaskPhysics) -> None: ...

    def observe_reference(self, T_ref: np.ndarray) -> None: ...

    def act(self, t_s: float, physics: TaskPhysics) -> tuple[np.ndarray, bool]: ...


@dataclass
class RuntimeConfig:
    """Loop settings.

    Attributes:
        obs_rate_hz: observation (policy input) rate [Hz]; None = the task's.
        duration_s: timeout [s]; None = the task's.
        stage_rate_hz: how often stage predicates are latched [Hz].
        stop_when_done: end ``task.config.settle_s`` after the policy reports done.
        servo: the simulated arm's latency/lag.
        admittance: controller gains (paper defaults).
        check_health: record the deepest penetration (sampled at the stage rate).
        faults: faults the simulated arm injects (F/T NaN, spikes, dropouts, latency jitter),
            for testing what collection does with them; ``None`` (the default) injects none.
        obs: ``lowdim`` (default) or ``image`` (also render the wrist camera at the
            observation rate into an ``image`` stream; needs an offscreen GL context).
    """

    obs_rate_hz: float | None = None
    duration_s: float | None = None
    stage_rate_hz: float = 50.0
    stop_when_done: bool = True
    servo: ServoConfig = field(default_factory=ServoConfig)
    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)
    check_health: bool = True
    faults: FaultInjection | None = None
    obs: str = "lowdim"

    def __post_init__(self):
        if self.obs not in OBS_KINDS:
            raise ValueError(f"obs must be one of {', '.join(OBS_KINDS)}, got {self.obs!r}")
        for name in ("obs_rate_hz", "duration_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0 or None, got {v}")
        if not (math.isfinite(self.stage_rate_hz) and self.stage_rate_hz > 0):
            raise ValueError(f"stage_rate_hz must be > 0, got {self.stage_rate_hz}")
        if abs(self.servo.control_dt_s - self.admittance.dt_s) > 1e-12:
            raise ValueError("servo.control_dt_s and admittance.dt_s must be equal")


@dataclass
class EpisodeRecording:
    """Everything one episode produced: ``streams[name][field]`` numpy arrays and ``meta``.

    ``meta`` keys: task, case (the case's fields), case_index, seed, mode, stage_results,
    success, wall_time_s, sim_time_s, fault (controller fault or None), health, obs_fields,
    servo (latency/lag the arm ran with), and with fault injection inject_faults (the spec)
    and injected_faults (what was injected).

    ``streams`` are as measured: a faulty sensor's NaN stays NaN here; :meth:`to_episode`
    masks it for the store and flags the episode.
    """

    streams: dict[str, dict[str, np.ndarray]]
    meta: dict[str, Any]

    @property
    def success(self) -> bool:
        return bool(self.meta["success"])

    @property
    def stage_results(self) -> dict[str, bool]:
        return dict(self.meta["stage_results"])

    def to_dict(self) -> dict[str, Any]:
        """``{"meta": ..., "streams": ...}`` (arrays kept as numpy)."""
        return {"meta": self.meta, "streams": self.streams}

    def save_npz(self, path) -> None:
        """Save as one ``.npz`` (``stream/field`` keys + ``meta`` as JSON)."""
        import json

        flat = {f"{s}/{k}": v for s, fields in self.streams.items() for k, v in fields.items()}
        np.savez_compressed(path, __meta__=np.array(json.dumps(self.meta, default=_json)), **flat)

    @classmethod
    def load_npz(cls, path) -> EpisodeRecording:
        import json

        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["__meta__"]))
            streams: dict[str, dict[str, np.ndarray]] = {}
            for key in z.files:
                if key == "__meta__":
                    continue
                s, f = key.split("/", 1)
                streams.setdefault(s, {})[f] = z[key]
        return cls(streams=streams, meta=meta)

    def to_episode(self, policy: str = ""):
        """Convert to the episode store's :class:`crdagger.data.episode.Episode`.

        Non-finite sensor samples are masked (last finite value held) and counted, F/T spikes
        found, and the episode's ``fault`` says why (with a controller fault, if any), so a
        faulty reading is stored as a flagged episode rather than ending the collection
        (:mod:`crdagger.data.faults` says why stored, not dropped)."""
        from crdagger.data.episode import Episode
        from crdagger.data.faults import clean_streams
        from crdagger.data.schema import EpisodeMeta

        m = self.meta
        streams, found = clean_streams(self.streams)
        extra = {
            k: m[k]
            for k in (
                "case",
                "sim_time_s",
                "fault",
                "health",
                "obs_fields",
                "servo",
                "corrections",
                "inject_faults",
                "injected_faults",
                "camera",
                "failure_mode",
            )
            if k in m
        }
        if found["nonfinite"] or found["spikes"]:
            extra["sensor_faults"] = found
        meta = EpisodeMeta(
            task=m["task"],
            correction_mode=m["mode"],
            success=bool(m["success"]),
            case_index=m["case_index"]
            if m["case_index"] is not None and m["case_index"] >= 0
            else None,
            seed=m["seed"],
            policy=policy or m.get("policy", ""),
            stage_results=m["stage_results"],
            wall_time_s=m["wall_time_s"],
            whole_episode_correction=m.get("whole_episode_correction"),
            fault=fault_reason(found, m.get("fault")),
            extra=extra,
        )
        return Episode(meta=meta, streams=streams)


def _json(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(type(x).__name__)


@dataclass
class Rollout:
    """One episode to run: ``case`` and ``policy`` (its own, fresh state), the ``seed`` of its
    observation noise, an optional ``human``, the correction ``mode`` recorded in the metadata
    and optionally a compiled ``physics`` of ``case`` to reuse."""

    case: Case
    policy: Policy
    seed: int
    human: Human | None = None
    mode: str = "expert"
    physics: TaskPhysics | None = None


def run_episode(
    task: Task,
    case: Case,
    policy: Policy,
    seed: int,
    human: Human | None = None,
    config: RuntimeConfig | None = None,
    mode: str = "expert",
    physics: TaskPhysics | None = None,
) -> EpisodeRecording:
    """Run one episode and return its recording.

    Args:
        task, case: what to run (``physics`` may be passed to reuse a compiled model of ``case``).
        policy: gives ``(T_ref (4, 4), wrench_ref (6,))`` every tick (see :class:`Policy`).
        seed: seeds the observation noise of this episode (the perception *bias* is the case's).
        human: optional simulated human on the handle.
        mode: the correction mode recorded in the metadata (``expert``, ``none``, ``delta``...).
    """
    return run_lockstep(task, [Rollout(case, policy, seed, human, mode, physics)], config)[0]


def run_lockstep(
    task: Task, rollouts: list[Rollout], config: RuntimeConfig | None = None
) -> list[EpisodeRecording]:
    """Run several episodes of ``task`` in lockstep, one control tick of each in turn, and
    return their recordings in order.

    Why: each episode's physics and controller stay its own, but the policies are asked for
    their references together every tick, so policy stacks sharing one base (and residual)
    batch their network calls (:func:`crdagger.runtime.stack.step_stacks`); inference at
    batch one is latency-bound, and a batch of 16 costs about as much as 5 single calls.
    A single episode is a lockstep of one: the same code, bit for bit. An episode that ends
    leaves the batch; the others go on. ``wall_time_s`` of an episode is its start to its
    end, shared with the batch it ran in; ``policy_s`` in its meta is its share of the time
    spent asking the policies (a batched call split evenly over the episodes in it), so a
    batch's simulation time is its wall time less the sum of ``policy_s``.
    """
    from crdagger.runtime.stack import PolicyStack, step_stacks

    cfg = config or RuntimeConfig()
    runs = [_episode_ticks(task, r, cfg) for r in rollouts]
    pending = {i: next(run) for i, run in enumerate(runs)}  # (t, physics, obs) of the next tick
    out: list[EpisodeRecording | None] = [None] * len(runs)
    policies = [r.policy for r in rollouts]
    policy_s = [0.0] * len(runs)
    clock = time.perf_counter
    while pending:
        live = list(pending)
        stacks = [i for i in live if isinstance(policies[i], PolicyStack)]
        refs = {}
        if stacks:
            t = pending[stacks[0]][0]  # every live episode is at the same tick
            t0 = clock()
            got = step_stacks(
                [policies[i] for i in stacks],
                t,
                [pending[i][1] for i in stacks],
                [pending[i][2] for i in stacks],
            )
            share = (clock() - t0) / len(stacks)
            for i in stacks:
                policy_s[i] += share
            refs = dict(zip(stacks, got, strict=True))
        for i in live:
            ref = refs.get(i)
            if ref is None:
                t, physics, obs = pending[i]
                t0 = clock()
                ref = policies[i].act(t, physics, obs)
                policy_s[i] += clock() - t0
            try:
                pending[i] = runs[i].send(ref)
            except StopIteration as done:
                out[i] = done.value
                out[i].meta["policy_s"] = policy_s[i]
                del pending[i]
    return out  # type: ignore[return-value]


def _episode_ticks(task: Task, rollout: Rollout, cfg: RuntimeConfig):
    """The episode as a generator: yields ``(t, physics, obs)`` before each control tick,
    receives the policy's ``(T_ref, wrench_ref)`` for it, returns the recording."""
    import mujoco

    r = rollout
    case, policy, seed, human, mode, physics = r.case, r.policy, r.seed, r.human, r.mode, r.physics
    wall0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    if physics is None or physics.case != case:
        physics = task.make_physics(case, servo=cfg.servo)
    physics.episode.pop("image", None)  # a reused physics: no frame of the last episode
    task.reset(physics, rng)
    robot = physics.robot
    robot.set_faults(cfg.faults, seed)
    dt = robot.dt_s
    duration = cfg.duration_s or task.config.duration_s
    obs_rate = cfg.obs_rate_hz or task.config.obs_rate_hz
    n_max = int(round(duration / dt))
    obs_every = max(1, int(round(1.0 / (obs_rate * dt))))
    stage_every = max(1, int(round(1.0 / (cfg.stage_rate_hz * dt))))
    settle_steps = int(round(task.config.settle_s / dt))

    ctrl = AdmittanceController(task.admittance(cfg.admittance))
    T0 = robot.tcp_pose()
    ctrl.reset(T0)
    camera = None
    if cfg.obs == "image":
        # Its noise has its own seeded generator: the low-dim streams stay bit-identical.
        from crdagger.sim.camera import WristCamera

        camera = WristCamera(physics, task.config.camera, seed)
    policy.reset(physics)
    if human is not None:
        human.reset(physics)
    history = task.new_history()

    # Preallocated streams, one row assignment per stream and tick: poses as matrices
    # (converted to pose7 once at the end), times from the tick index at the end.
    p_meas, R_meas = np.empty((n_max, 3)), np.empty((n_max, 9))
    T_cmd_rec, T_ref_rec = np.empty((n_max, 4, 4)), np.empty((n_max, 4, 4))
    twist = np.empty((n_max, 6))
    w_wrist, w_contact, w_human = np.empty((n_max, 6)), np.empty((n_max, 6)), np.zeros((n_max, 6))
    n_obs_max = n_max // obs_every + 1
    obs_t, obs_arr = np.empty(n_obs_max), np.empty((n_obs_max, task.obs_dim), dtype=np.float32)
    if camera is not None:
        frames = np.empty((n_obs_max, *camera.config.frame_shape), dtype=np.uint8)
    btn_t: list[float] = []
    btn_s: list[int] = []
    button = False

    takeover = human is not None and human.mode == "takeover"
    data, model = physics.data, physics.model
    tcp = physics.robot._tcp
    max_pen = 0.0
    unstable: str | None = None
    W = mujoco.mjtWarning
    bad_state = (int(W.mjWARN_BADQPOS), int(W.mjWARN_BADQVEL), int(W.mjWARN_BADQACC))
    obs = task.observe(physics, rng)
    k_obs = 0
    done_at: int | None = None
    zero6 = np.zeros(6)
    n = 0
    for k in range(n_max):
        t = k * dt
        if k % obs_every == 0:
            obs = task.observe(physics, rng)
            obs_t[k_obs] = t
            obs_arr[k_obs] = obs
            if camera is not None:
                frames[k_obs] = physics.episode["image"] = camera.render()
            k_obs += 1
        T_ref, w_ref = yield t, physics, obs
        if human is not None:
            human.observe_reference(T_ref)
            wh, pressed = human.act(t, physics)
            robot.apply_human_wrench(wh)
            if pressed != button:
                button = pressed
                btn_t.append(t)
                btn_s.append(int(pressed))
                if takeover:
                    # HG-DAgger as the paper implemented it: clear the policy's command buffer
                    # and zero the stiffness while the button is held; resume on release.
                    ctrl.set_jogging(pressed)
                    if pressed:
                        policy.clear_commands()
                    else:
                        policy.resume(t)
        w = robot.wrist_wrench()
        T_cmd = ctrl.step(T_ref, w, w_ref if w_ref is not None else zero6)
        # Record the state the policy saw with what it asked for and what was commanded.
        p_meas[k] = data.site_xpos[tcp]
        R_meas[k] = data.site_xmat[tcp]
        twist[k] = robot.tcp_twist()
        w_wrist[k] = w
        if human is not None:
            w_human[k] = robot.applied_human_wrench()  # ground truth, never a policy input
        # What the two sensors give, as the policy stack reads it (robot.contact_wrench):
        # with nobody on the handle the handle sensor still reads its own inertia.
        w_contact[k] = w - robot.handle_wrench()
        T_ref_rec[k] = T_ref
        T_cmd_rec[k] = T_cmd
        robot.command(T_cmd)
        robot.step()
        n = k + 1
        if k % stage_every == 0:
            # A state gone non-finite (MuJoCo warns and silently resets it to qpos0) ends the
            # episode, flagged: what follows is not the task's physics.
            if any(data.warning[i].number for i in bad_state) or not np.isfinite(data.qpos).all():
                unstable = f"physics unstable: non-finite state at t={t:.3f} s, episode ended"
                break
            task.update_history(physics, history)
            if cfg.check_health and data.ncon:
                # Vectorised over contacts; at the stage rate, a penetration bound needs no more.
                d = -float(data.contact.dist.min())
                if d > max_pen:
                    max_pen = d
        if cfg.stop_when_done and done_at is None and policy.done:
            done_at = k
        if done_at is not None and k - done_at >= settle_steps:
            break
    task.update_history(physics, history)
    stages = task.stage_results(physics, history)
    ok = task.success(stages)

    T_meas = np.zeros((n, 4, 4))
    T_meas[:, :3, :3] = R_meas[:n].reshape(n, 3, 3)
    T_meas[:, :3, 3] = p_meas[:n]
    T_meas[:, 3, 3] = 1.0
    t_arr = np.arange(n) * dt  # = k * dt of the loop, bit for bit
    streams: dict[str, dict[str, np.ndarray]] = {
        "robot": {
            "t": t_arr,
            "pose_meas": geometry.matrix_to_pose7(T_meas),
            "twist_meas": twist[:n].copy(),
            "pose_cmd": geometry.matrix_to_pose7(T_cmd_rec[:n]),
            "pose_ref": geometry.matrix_to_pose7(T_ref_rec[:n]),
            "wrench_wrist": w_wrist[:n].copy(),
            "wrench_contact": w_contact[:n].copy(),
        },
        "human_wrench": {"t": t_arr.copy(), "wrench": w_human[:n].copy()},
        "obs": {"t": obs_t[:k_obs].copy(), "obs": obs_arr[:k_obs].copy()},
        "buttons": {"t": np.asarray(btn_t, dtype=float), "state": np.asarray(btn_s, dtype=np.int8)},
    }
    if camera is not None:
        streams["image"] = {"t": obs_t[:k_obs].copy(), "rgb": frames[:k_obs]}
    streams.update(policy.streams())  # the policy stack's base plans and residual outputs
    warnings = {
        str(mujoco.mjtWarning(i).name): int(data.warning[i].number)
        for i in range(len(data.warning))
        if int(data.warning[i].number) > 0
    }
    meta = {
        "task": task.name,
        "case": case.to_json(),
        "case_index": case.index,
        "seed": int(seed),
        "mode": mode,
        "stage_results": stages,
        "success": ok,
        "wall_time_s": time.perf_counter() - wall0,
        "sim_time_s": n * dt,
        "fault": unstable or ctrl.fault,
        "health": {
            "max_penetration_m": float(max_pen),
            "warnings": warnings,
            "finite": bool(np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()),
        },
        "obs_fields": [list(f) for f in task.obs_fields],
        # Replay re-simulates from pose_cmd: it needs the servo model the episode ran with.
        "servo": {"latency_s": cfg.servo.latency_s, "lag_s": cfg.servo.lag_s},
        "whole_episode_correction": bool(human is not None and human.mode == "whole-episode"),
        "corrections": list(human.corrections) if human is not None else [],
    }
    failure = failure_mode(
        ok,
        None if ctrl.fault is None else fault_reason({}, ctrl.fault),
        None if ok else task.failure_mode(physics, history),
    )
    if failure is not None:  # a held robot, or a task that names its failure modes (the belt)
        meta["failure_mode"] = failure
    if camera is not None:
        meta["camera"] = {**camera.config.to_json(), "noise": camera.noise.to_json()}
    if cfg.faults is not None:
        meta["inject_faults"] = cfg.faults.to_spec()
        meta["injected_faults"] = dict(robot.fault_counts)
    del model
    return EpisodeRecording(streams=streams, meta=meta)
